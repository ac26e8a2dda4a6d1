"""Simulator speed: env step rate against raw ``mj_step`` of the same model and substeps,
and the vector env over both cores against one env on one core.

Run: ``python benchmarks/bench_sim.py [--seconds 3]``. The last line printed is a JSON
object with ``env_overhead`` (env time / raw physics time per control step, target <= 1.15)
and ``vec_speedup`` (vector-env steps/s on all threads / single-env steps/s, target >= 1.7).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import mujoco
import numpy as np

from dlotk.sim.config import EnvConfig
from dlotk.sim.env import DLOShapeEnv, VecDLOEnv, straight_pose
from dlotk.sim.physics import yaw_quat


def _actions(n: int, k: int) -> np.ndarray:
    """Safe periodic increments: each gripper follows ``A (1 - cos)`` towards the centre and
    back, so the DLO buckles and unbuckles and no episode ends."""
    t = np.arange(n + 1)[:, None, None]
    period = 40 + 4 * np.arange(k)[None, :, None]
    amp = np.array([0.04, 0.03, 0.3, -0.04, 0.03, -0.3])[None, None, :]
    pose = amp * (1 - np.cos(2 * np.pi * t / period))
    return np.diff(pose, axis=0)


def _rate(fn, seconds: float) -> float:  # type: ignore[no-untyped-def]
    """Calls per second of ``fn`` over about ``seconds`` (best of 3 rounds)."""
    best = 0.0
    for _ in range(3):
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds / 3:
            fn()
            n += 1
        best = max(best, n / (time.perf_counter() - t0))
    return best


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--seconds", type=float, default=3.0, help="time per measurement")
    p.add_argument("--n-envs", type=int, default=8, help="envs in the vector env")
    args = p.parse_args()
    cfg = EnvConfig(terminate_on_success=False, max_steps=10**6)
    nthread = os.cpu_count() or 2

    # Raw physics: the same compiled model, the same substeps, mj_step in C.
    env = DLOShapeEnv(cfg)
    env.reset(seed=0)
    m = env.sim.model
    d = mujoco.MjData(m)
    d.mocap_pos[:, :2] = straight_pose(0.5)[:, :2]
    d.mocap_quat[:] = yaw_quat(np.zeros(2))
    mujoco.mj_forward(m, d)
    raw = _rate(lambda: mujoco.mj_step(m, d, nstep=cfg.substeps), args.seconds)

    acts = _actions(40, 1)[:, 0]
    i = [0]

    def env_step() -> None:
        env.step(acts[i[0] % 40])
        i[0] += 1

    single = _rate(env_step, args.seconds)

    venv = VecDLOEnv(args.n_envs, cfg, nthread=nthread)
    for k in range(args.n_envs):
        venv.reset_one(k, seed=k)
    vacts = _actions(40, args.n_envs)
    j = [0]

    def vec_step() -> None:
        venv.step(vacts[j[0] % 40])
        j[0] += 1

    vec = _rate(vec_step, args.seconds) * args.n_envs

    result = {
        "raw_physics_steps_per_s": round(raw, 1),
        "env_steps_per_s": round(single, 1),
        "vec_env_steps_per_s": round(vec, 1),
        "env_overhead": round(raw / single, 3),
        "vec_speedup": round(vec / single, 3),
        "substeps": cfg.substeps,
        "n_envs": args.n_envs,
        "threads": nthread,
        "machine": f"{platform.processor() or platform.machine()} x{os.cpu_count()}",
        "mujoco": mujoco.__version__,
    }
    print(
        f"raw mj_step x{cfg.substeps}: {raw:.0f}/s   env.step: {single:.0f}/s   vec ({args.n_envs} envs, {nthread} threads): {vec:.0f}/s"
    )
    print(json.dumps(result))


if __name__ == "__main__":
    main()
