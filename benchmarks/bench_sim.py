"""Simulator speed: the env against raw ``mj_step`` of the same model and substeps, and the
vector env over both cores against one env on one core.

Run: ``python benchmarks/bench_sim.py [--rounds 5] [--seconds 0.6]``.

* raw: ``mujoco.mj_step(m, d, nstep=substeps)``, one C call per control step, on the same
  compiled model, driven through the same gripper motion as the env (the mocap target is
  set once per control step, so the constraint work is the same as the env's).
* env: ``DLOShapeEnv.step`` (clipping, smooth mocap profile through ``mujoco.rollout``,
  keypoints, reward, safety, observation).
* vec: ``VecDLOEnv.step`` with ``--n-envs`` envs over all cores.

This machine's speed drifts from second to second (shared cores), so the three are measured
interleaved, round after round; the headline ratios use each one's best round, and the
medians of the ratios within each round are printed beside them. The last line printed is a
JSON object with ``env_overhead`` (env time / raw time per control step, target <= 1.15) and
``vec_speedup`` (vec-env steps/s / single-env steps/s, target >= 1.7). Its ceilings
(:mod:`ceilings`) are measured in the same run: ``efficiency`` is the env's rate over the raw
physics' (1 / ``env_overhead``), ``vec_efficiency`` the vector env's speed-up over linear
scaling across its threads; the CPU model and features are printed with them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Callable

import mujoco
import numpy as np

from ceilings import machine
from dlotk.sim.config import EnvConfig
from dlotk.sim.env import DLOShapeEnv, VecDLOEnv
from dlotk.sim.physics import yaw_quat

PERIOD = 40


def _actions(k: int) -> np.ndarray:
    """Safe periodic increments ``(PERIOD, k, 6)``: each gripper follows ``A (1 - cos)``
    towards the centre and back, so the DLO buckles and unbuckles and no episode ends."""
    # Every env gets the single env's motion, so each does the same physics work and the
    # speed-up measures parallelism alone (unequal envs would also unbalance the threads).
    t = np.arange(PERIOD + 1)[:, None, None]
    amp = np.tile([0.04, 0.03, 0.3, -0.04, 0.03, -0.3], (1, k, 1))
    return np.diff(amp * (1 - np.cos(2 * np.pi * t / PERIOD)), axis=0)


def _rate(fn: Callable[[], None], seconds: float) -> float:
    """Calls per second of ``fn`` over about ``seconds``."""
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return n / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--rounds", type=int, default=5, help="interleaved measurement rounds")
    p.add_argument("--seconds", type=float, default=0.6, help="time per measurement per round")
    p.add_argument("--n-envs", type=int, default=16, help="envs in the vector env")
    args = p.parse_args()
    cfg = EnvConfig(terminate_on_success=False, max_steps=10**6)
    nthread = os.cpu_count() or 2
    acts1 = _actions(1)[:, 0]
    actsn = _actions(args.n_envs)

    env = DLOShapeEnv(cfg)
    env.reset(seed=0)
    m = env.sim.model
    d = mujoco.MjData(m)
    env.sim.load(0, d)
    raw_pose = env.r.copy()
    venv = VecDLOEnv(args.n_envs, cfg, nthread=nthread)
    for k in range(args.n_envs):
        venv.reset_one(k, seed=k)
    counters = {"raw": 0, "env": 0, "vec": 0}

    def raw_step() -> None:
        i = counters["raw"] % PERIOD
        raw_pose[:] += acts1[i].reshape(2, 3)
        d.mocap_pos[:, :2] = raw_pose[:, :2]
        d.mocap_quat[:] = yaw_quat(raw_pose[:, 2])
        mujoco.mj_step(m, d, nstep=cfg.substeps)
        counters["raw"] += 1

    def env_step() -> None:
        env.step(acts1[counters["env"] % PERIOD])
        counters["env"] += 1

    def vec_step() -> None:
        venv.step(actsn[counters["vec"] % PERIOD])
        counters["vec"] += 1

    rounds: dict[str, list[float]] = {"raw": [], "env": [], "vec": []}
    for _ in range(args.rounds):
        for name, fn in (("raw", raw_step), ("env", env_step), ("vec", vec_step)):
            rounds[name].append(_rate(fn, args.seconds))
    best = {name: max(rates) for name, rates in rounds.items()}
    vec_steps = best["vec"] * args.n_envs
    # Ratios within one round compare measurements taken seconds apart, so they are less
    # exposed to the machine's drift than ratios of the best rounds.
    overhead_rounds = [r / e for r, e in zip(rounds["raw"], rounds["env"], strict=True)]
    speedup_rounds = [v * args.n_envs / e for v, e in zip(rounds["vec"], rounds["env"], strict=True)]
    result = {
        "raw_physics_steps_per_s": round(best["raw"], 1),
        "env_steps_per_s": round(best["env"], 1),
        "vec_env_steps_per_s": round(vec_steps, 1),
        "env_overhead": round(best["raw"] / best["env"], 3),
        # The ceilings: the physics alone for one env, linear scaling over the threads for the vec env.
        "efficiency": round(best["env"] / best["raw"], 3),
        "vec_efficiency": round(vec_steps / best["env"] / nthread, 3),
        "vec_speedup": round(vec_steps / best["env"], 3),
        "env_overhead_median_round": round(float(np.median(overhead_rounds)), 3),
        "vec_speedup_median_round": round(float(np.median(speedup_rounds)), 3),
        "substeps": cfg.substeps,
        "n_envs": args.n_envs,
        "threads": nthread,
        "rounds": args.rounds,
        "machine": f"{platform.machine()} x{os.cpu_count()}",
        "mujoco": mujoco.__version__,
        **machine(),
    }
    print(
        f"control steps/s: raw mj_step x{cfg.substeps} {best['raw']:.0f}, env.step {best['env']:.0f}, "
        f"vec ({args.n_envs} envs, {nthread} threads) {vec_steps:.0f}"
    )
    print(json.dumps(result))


if __name__ == "__main__":
    main()
