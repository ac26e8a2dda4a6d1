"""Per-decision latency of each controller on this CPU: p50 and p99 in milliseconds.

Run: ``python benchmarks/bench_control.py [--cases 4] [--steps 120] [--mpc-steps 20] [--threads 1]``.

Each controller (the shipped policies and model from ``datasets/policies/``) runs episodes on the
first ``--cases`` cases of the shipped straight and diverse suites in the simulator, with the
eval's safety layer, and every ``act()`` call is timed (``time.perf_counter``), which includes
everything a decision costs on the rig: splitting the observation, the Jacobian update, the
policy's forward pass or the servo's 6 x 6 solve, the stage logic. The simulation step is not
timed. MPC is timed on ``--mpc-steps`` decisions per case (each is 15 gradient steps through the
model; a full episode would take minutes). One torch thread, as on a rig next to a camera
driver. The last line printed is a JSON object with ``two_stage_p99_ms`` (target <= 2 ms, so a
30 Hz loop is never limited by the controller), ``mpc_p99_ms``, ``servo_p99_ms`` and ``rl_p99_ms``.

MPC in lockstep (``dlotk eval`` runs a worker's share of a suite that way): one decision for
``--mpc-batch`` episodes at once (``act_batch``, random states and goals from the suite) is
timed against one-episode decisions (``act``) of the same controller, interleaved in the same
run; ``mpc_batch_speedup`` is ``batch * t_one / t_batch``, the episodes' throughput gain.

Against the machine's own ceiling (:mod:`ceilings`): an MPC decision is ``iterations x
horizon`` forward and input-gradient passes of one Bi-LSTM member; those matmuls are timed
alone at the decision's shapes (one episode, and the lockstep batch) in the same run, and
``mpc_one_efficiency`` / ``mpc_batch_efficiency`` are the time they would take over the
decision's measured time. One episode's matmuls are matrix-vector products, bound by reading
the weights from cache rather than by arithmetic, which the measured rate includes. The
servo's 26 x 6 solve and the policy's 1-row forward pass have no arithmetic worth a ceiling:
their latency is Python and dispatch.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
import torch

from ceilings import bilstm_input_grad_shapes, efficiency, machine, matmul_ceiling, scaled
from dlotk.control.base import BatchController
from dlotk.eval.runner import ControllerSpec
from dlotk.eval.suites import resolve_suite
from dlotk.models.lstm import stacked_weight
from dlotk.sim.config import EnvConfig
from dlotk.sim.env import DLOShapeEnv
from dlotk.sim.safety import safe_increment


def time_controller(name: str, suite_names: list[str], cases: int, steps: int) -> list[float]:
    """Seconds per ``act()`` call over ``steps`` steps of the first ``cases`` cases of each suite."""
    env_cfg = EnvConfig(terminate_on_success=False, max_steps=steps)
    env = DLOShapeEnv(env_cfg)
    times: list[float] = []
    for sname in suite_names:
        suite = resolve_suite(sname).subset(cases)
        ctrl = ControllerSpec(name).resolved(suite.init).build(env_cfg)
        for case in suite.cases:
            obs, _ = env.reset(seed=0, options={"state": (case.init_X, case.init_r), "goal": case.goal})
            ctrl.reset(case.goal)
            for _ in range(steps):
                t0 = time.perf_counter()
                dr, _ = ctrl.act(obs)
                times.append(time.perf_counter() - t0)
                dr = safe_increment(env_cfg, env.r, dr, env.X)
                obs, _, term, trunc, info = env.step(dr.reshape(-1))
                if hasattr(ctrl, "executed"):
                    ctrl.executed(info["dr"])
                if term or trunc:
                    break
    return times


def mpc_floor(mpc: object, n: int) -> float:
    """Seconds the matmuls of one MPC decision over ``n`` episodes take at their measured rates."""
    model, cfg = mpc.model, mpc.config  # type: ignore[attr-defined]
    K = stacked_weight(model.w_ih, model.w_hh, model.bias, model.compute_dtype).shape[1]
    shapes = scaled(bilstm_input_grad_shapes(n, 2, K, model.config.hidden), cfg.iterations * cfg.horizon)
    return matmul_ceiling(shapes, model.compute_dtype, model.device, seconds=0.2)["seconds"]


def time_mpc_batch(batch: int, rounds: int) -> tuple[float, float, float, float]:
    """Median seconds of one ``act`` (one episode) and one ``act_batch`` over ``batch`` episodes, and their matmul floors."""
    suite = resolve_suite("diverse")
    env_cfg = EnvConfig()
    mpc = ControllerSpec("mpc").resolved("diverse").build(env_cfg)
    assert isinstance(mpc, BatchController)
    cases = [suite.cases[i % len(suite)] for i in range(batch)]
    obs = [np.concatenate([c.init_X.reshape(-1), c.init_r.reshape(-1), c.goal.reshape(-1)]) for c in cases]
    mpc.reset_batch([c.goal for c in cases])
    mpc.act_batch(obs, list(range(batch)))  # compiles the kernels for this batch size
    mpc.reset(cases[0].goal)
    mpc.act(obs[0])
    one, many = [], []
    for _ in range(rounds):  # interleaved, so drift on this shared machine hits both alike
        mpc.reset(cases[0].goal)
        t0 = time.perf_counter()
        mpc.act(obs[0])
        one.append(time.perf_counter() - t0)
        mpc.reset_batch([c.goal for c in cases])
        t0 = time.perf_counter()
        mpc.act_batch(obs, list(range(batch)))
        many.append(time.perf_counter() - t0)
    return float(np.median(one)), float(np.median(many)), mpc_floor(mpc, 1), mpc_floor(mpc, batch)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases", type=int, default=4, help="cases per suite")
    p.add_argument("--steps", type=int, default=120, help="decisions per case (two-stage, servo, rl)")
    p.add_argument("--mpc-steps", type=int, default=20, help="decisions per case for mpc")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--mpc-batch", type=int, default=25, help="episodes per lockstep MPC decision (0: skip)")
    p.add_argument("--mpc-rounds", type=int, default=5, help="timed lockstep decisions")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    suites = ["straight", "diverse"]
    result: dict[str, object] = {}
    for name, steps in (
        ("two-stage", args.steps),
        ("servo", args.steps),
        ("rl", args.steps),
        ("mpc", args.mpc_steps),
    ):
        key = name.replace("-", "_")
        try:
            t = np.asarray(time_controller(name, suites, args.cases, steps)) * 1e3
        except Exception as exc:  # a missing shipped file: say so, keep the others
            result[f"{key}_error"] = str(exc)
            continue
        # The first decisions warm caches (and compile MPC's kernels): dropped from the percentiles.
        t = t[min(5, len(t) - 1) :]
        result[f"{key}_p50_ms"] = round(float(np.percentile(t, 50)), 3)
        result[f"{key}_p99_ms"] = round(float(np.percentile(t, 99)), 3)
        result[f"{key}_decisions"] = len(t)
    if args.mpc_batch > 0:
        t_one, t_batch, floor_one, floor_batch = time_mpc_batch(args.mpc_batch, args.mpc_rounds)
        result["mpc_one_efficiency"] = efficiency(floor_one, t_one)
        result["mpc_batch_efficiency"] = efficiency(floor_batch, t_batch)
        result["mpc_one_ms"] = round(t_one * 1e3, 1)
        result[f"mpc_batch{args.mpc_batch}_ms"] = round(t_batch * 1e3, 1)
        result["mpc_batch_speedup"] = round(args.mpc_batch * t_one / t_batch, 2)
    result |= {
        "cases_per_suite": args.cases,
        "threads": torch.get_num_threads(),
        "load_avg_1min": round(os.getloadavg()[0], 2),
        "torch": torch.__version__,
        "python": platform.python_version(),
        **machine(),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
