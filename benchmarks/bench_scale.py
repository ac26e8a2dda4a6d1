"""Measured claim: how collection and evaluation scale over cores, locally and through Ray.

Times the real library calls (``collect`` and ``evaluate``, every episode logged to MCAP):

* ``collect_eps_per_s``: exploration episodes per second with the local backend on one core
  (``workers=1``), on two (``workers=2``), and through Ray on this machine's two cores.
* ``eval_cases_per_s``: evaluation cases per second (the servo, the suite's first cases), alike.
* ``local2_speedup`` / ``ray2_speedup``: two cores (local, Ray) against one core, per workload.
* ``ray_task_overhead_s``: what Ray adds per task, ``(2 * t_ray - t_local1) / n`` (s): the
  two CPUs' time beyond the work itself, spread over the tasks.
* ``curriculum_candidates_per_s``: the self-curriculum's imagined evaluation (candidate goals
  per second, ``K = 5`` trajectories of 20 steps each, the paper-size ensemble and policy with
  random weights, shrunk policy outputs so that trajectories run the whole horizon, the worst
  case) in this process on one torch thread, on two, and as Ray tasks of 250 candidates on the
  two cores; ``curriculum_max_abs_diff_m``: the largest ``e_min`` difference between the Ray
  and the local result (the same goals up to float rounding).
* ``noop_tasks_per_s``: empty Ray tasks per second through the driver (its ceiling).
* ``projected_eps_per_s``: collection on N machines of 2 cores each, from the per-task cost:
  ``min(2 N / (t_episode + overhead), noop_tasks_per_s)``.

The Ray cluster (2 CPUs, 127.0.0.1, no dashboard) is started once before the timings; its
start-up is reported apart (``ray_start_s``).

Usage:
    python benchmarks/bench_scale.py           # 40 episodes x 100 steps, 12 cases x 250 steps, M = 1000
    python benchmarks/bench_scale.py --episodes 16 --steps 25 --cases 6 --eval-steps 20 --candidates 200

The last line printed is one JSON object. Its ceiling is linear scaling: ``*_efficiency`` is
each two-core speed-up over 2, printed with the CPU model and features (:mod:`ceilings`).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

from ceilings import machine
from dlotk.eval.evaluate import EvalConfig, evaluate
from dlotk.logs.dataset import flush_cards
from dlotk.sim.collect import CollectConfig, collect


def _noop() -> None:
    return None


def _in_loopback_namespace() -> None:
    """Re-run this script in a network namespace whose only interface is the loopback.

    Ray 2.61's GCS and raylet listen on every interface of the host whatever node IP they are
    given; inside the namespace nothing outside the machine can reach them. Timings are the
    same (no traffic leaves the host either way). Without ``unshare`` the script refuses to run.
    """
    import os
    import shutil
    import socket
    import sys

    if [name for _, name in socket.if_nameindex()] == ["lo"]:
        return
    unshare = shutil.which("unshare")
    if unshare is None or os.environ.get("DLOTK_NETNS") == "1":
        sys.exit("bench_scale: needs util-linux's unshare to keep the Ray cluster off the network")
    flags = ["-n"] if os.geteuid() == 0 else ["-r", "-n"]
    cmd = " ".join([sys.executable, *map(str, sys.argv)])
    env = {**os.environ, "DLOTK_NETNS": "1"}
    os.execve(
        unshare, [unshare, *flags, "sh", "-c", f"ip link set lo up 2>/dev/null || true; exec {cmd}"], env
    )


def _threads() -> int:
    import torch

    return int(torch.get_num_threads())


def _curriculum(ray: Any, candidates: int, out: dict[str, Any]) -> None:
    """Time the imagined evaluation here on 1 and 2 threads and on Ray; fills ``out``."""
    import numpy as np
    import torch

    from dlotk.models import Ensemble, EnsembleConfig
    from dlotk.rl import SAC, SACConfig
    from dlotk.rl.curriculum import evaluate_candidates
    from dlotk.sim.config import EnvConfig
    from dlotk.sim.env import straight_pose
    from dlotk.sim.shapes import straight_shape

    env = EnvConfig()
    model = Ensemble(EnsembleConfig(device="cpu"))
    agent = SAC(SACConfig(hidden=(256, 256), device="cpu", seed=0))
    with torch.no_grad():  # small, near-mean actions: no trajectory ends early (the worst case)
        for name, param in agent.actor.named_parameters():
            if name.endswith(".2"):
                param.mul_(0.02)
    rng = np.random.default_rng(0)
    X0 = straight_shape(env.material.length)
    goals = X0[None] + rng.uniform(-0.05, 0.05, (candidates, 1, 2))
    r0 = straight_pose(env.material.length)
    args = (model, agent, env, goals, X0, r0, 5, 20)
    warm = (model, agent, env, goals[:50], X0, r0, 5, 20)  # the kernels compile, the workers start
    evaluate_candidates(*warm, noise_seed=1)
    evaluate_candidates(*warm, noise_seed=1, backend="ray", candidates_per_task=25)
    times: dict[str, float] = {}
    before = torch.get_num_threads()
    for threads in (1, 2):
        torch.set_num_threads(threads)
        t0 = time.perf_counter()
        e_local, _, _ = evaluate_candidates(*args, noise_seed=7)
        times[f"local{threads}"] = time.perf_counter() - t0
    torch.set_num_threads(before)
    t0 = time.perf_counter()
    e_ray, _, _ = evaluate_candidates(*args, noise_seed=7, backend="ray")
    times["ray2"] = time.perf_counter() - t0
    out["curriculum_candidates_per_s"] = {k: round(candidates / v, 1) for k, v in times.items()}
    out["curriculum_local2_speedup"] = round(times["local1"] / times["local2"], 3)
    out["curriculum_ray2_speedup"] = round(times["local1"] / times["ray2"], 3)
    out["curriculum_max_abs_diff_m"] = float(np.abs(e_ray - e_local).max())
    out["ray_worker_torch_threads"] = ray.get(ray.remote(num_cpus=1)(_threads).remote())


def _time(fn: Any) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main() -> None:
    """Run the benchmark and print its JSON."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--cases", type=int, default=12)
    ap.add_argument("--eval-steps", type=int, default=250)
    ap.add_argument("--candidates", type=int, default=1000, help="curriculum M (0: skip that part)")
    args = ap.parse_args()
    _in_loopback_namespace()
    import ray

    t0 = time.perf_counter()
    ray.init(
        address="local",
        num_cpus=2,
        include_dashboard=False,
        _node_ip_address="127.0.0.1",
        log_to_driver=False,
    )
    ray_start = time.perf_counter() - t0
    noop = ray.remote(num_cpus=1)(_noop)
    ray.get([noop.remote() for _ in range(20)])  # warm the workers
    n_noop = 200
    noop_rate = n_noop / _time(lambda: ray.get([noop.remote() for _ in range(n_noop)]))
    out: dict[str, Any] = {"ray_start_s": round(ray_start, 2), "noop_tasks_per_s": round(noop_rate, 1)}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        k = 0

        def col(workers: int, backend: str) -> float:
            nonlocal k
            k += 1
            cfg = CollectConfig(
                out=root / f"c{k}",
                episodes=args.episodes,
                steps=args.steps,
                workers=workers,
                backend=backend,
                visuals=False,
            )
            return _time(lambda: collect(cfg))

        def ev(workers: int, backend: str) -> float:
            nonlocal k
            k += 1
            cfg = EvalConfig(
                out=root / f"e{k}",
                controllers=("servo",),
                suites=("straight",),
                cases=args.cases,
                max_steps=args.eval_steps,
                workers=workers,
                backend=backend,
                plots=False,
                replay=False,
            )
            return _time(lambda: evaluate(cfg))

        col(1, "ray")  # warm: the workers import dlotk and build their envs once
        ev(2, "ray")
        for name, run, n in (("collect", col, args.episodes), ("eval", ev, args.cases)):
            t1, t2, tr = run(1, "local"), run(2, "local"), run(2, "ray")
            unit = "eps" if name == "collect" else "cases"
            out[f"{name}_{unit}_per_s"] = {
                "local1": round(n / t1, 3),
                "local2": round(n / t2, 3),
                "ray2": round(n / tr, 3),
            }
            out[f"{name}_local2_speedup"] = round(t1 / t2, 3)
            out[f"{name}_ray2_speedup"] = round(t1 / tr, 3)
            out[f"{name}_local2_efficiency"] = round(t1 / t2 / 2, 3)
            out[f"{name}_ray2_efficiency"] = round(t1 / tr / 2, 3)
            overhead = max(0.0, (2 * tr - t1) / n)
            out[f"{name}_ray_task_overhead_s"] = round(overhead, 4)
            if name == "collect":
                t_ep = t1 / n
                out["projected_eps_per_s"] = {
                    str(m): round(min(2 * m / (t_ep + overhead), noop_rate), 1) for m in (1, 4, 16, 64)
                }
        flush_cards()  # the rate-limited card updates, while the folders still exist
    if args.candidates:
        _curriculum(ray, args.candidates, out)
    ray.shutdown()
    out["local2_speedup"] = out["collect_local2_speedup"]
    out["ray2_speedup"] = out["collect_ray2_speedup"]
    out |= machine()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
