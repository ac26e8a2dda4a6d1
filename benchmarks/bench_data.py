"""Measured claim: MCAP logging keeps up with the sim, and training loads through the Arrow cache at
>= 1e6 steps/s and >= 0.5x the speed of ``np.load`` of the same arrays.

Builds a dataset of synthetic but realistic episodes (a smoothly bending 13-keypoint cable moved by
two grippers, 250 steps each) through ``EpisodeWriter``, then times:

* ``write_steps_per_s``: steps logged per second through ``Dataset.writer`` (all topics, fsync).
* ``cache_build_steps_per_s``: first ``transitions()`` (reads every MCAP file, writes the cache).
* ``load_steps_per_s``: warm ``transitions()`` (staleness check + memory map), best of ``--repeat``.
* ``npy_steps_per_s``: ``np.load`` of the same arrays saved as ``.npy`` files, best of ``--repeat``.
* ``*_touch_*``: the same two loads followed by one pass over every array, since a memory map
  defers reading to first use while ``np.load`` reads everything up front.

Usage:
    python benchmarks/bench_data.py                  # 800 episodes x 250 steps = 200k steps
    python benchmarks/bench_data.py --episodes 40    # quick run

The last line printed is one JSON object. Its ceiling (:mod:`ceilings`), measured in the same
run: ``efficiency`` is the bytes per second of the touched cache load over this machine's
read bandwidth (one summing pass over an array already in memory), printed with the CPU.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

import dlotk
from ceilings import efficiency, machine, read_bandwidth
from dlotk.logs.dataset import Dataset
from dlotk.logs.types import REWARD_TERMS, EpisodeData
from dlotk.logs.writer import write_episode

CABLE_LENGTH = 0.5  # m
DT = 0.05  # s per control step


def synthetic_episode(rng: np.random.Generator, episode_id: str, T: int) -> EpisodeData:
    """A cable whose curvature drifts smoothly while the grippers follow its ends."""
    n = T + 1
    s = np.linspace(0.0, 1.0, 13)
    seg = CABLE_LENGTH / 12
    # Curvature modes drift like a random walk: consecutive shapes are close, as in the sim.
    modes = np.cumsum(rng.normal(scale=0.02, size=(n, 3)), axis=0) + rng.normal(scale=0.5, size=3)
    curvature = modes[:, :1] + modes[:, 1:2] * np.cos(np.pi * s) + modes[:, 2:3] * np.cos(2 * np.pi * s)
    heading = np.cumsum(curvature * seg, axis=1) + rng.uniform(-np.pi, np.pi)
    steps = np.stack([np.cos(heading), np.sin(heading)], axis=-1) * seg
    origin = np.cumsum(rng.normal(scale=0.002, size=(n, 1, 2)), axis=0)
    X = origin + np.concatenate([np.zeros((n, 1, 2)), np.cumsum(steps[:, 1:], axis=1)], axis=1)
    yaw = np.stack([heading[:, 0], heading[:, -1]], axis=1)
    r = np.concatenate([X[:, [0, -1], :], yaw[..., None]], axis=-1)
    goal = np.repeat(X[-1:] + rng.normal(scale=0.01, size=(1, 13, 2)), n, axis=0)
    error = np.sqrt(((X - goal) ** 2).sum(-1).mean(-1))
    dr = np.diff(r, axis=0)
    reward = -error[1:]
    terms = {
        "error": -error[1:],
        "milestone": (np.diff(-error) > 0.002).astype(float),
        "success": np.zeros(T),
        "unsafe": np.zeros(T),
    }
    assert tuple(terms) == REWARD_TERMS
    return EpisodeData(
        episode_id=episode_id,
        t=np.arange(n) * DT,
        X=X,
        r=r,
        goal=goal,
        error=error,
        dr=dr,
        reward=reward,
        terms=terms,
        terminated=np.zeros(T, dtype=bool),
        truncated=np.eye(1, T, T - 1, dtype=bool)[0],
        stage=["rl"] * T,
        config={
            "seed": int(rng.integers(1 << 31)),
            "env": {"dt": DT, "max_steps": T},
            "material": {"young": float(rng.uniform(2e6, 8e6)), "damping": 0.2},
            "init": {"kind": "random_bend", "modes": modes[0].tolist()},
            "dlotk_version": dlotk.__version__,
        },
        end_reason="time_limit",
    )


def best_of(repeat: int, fn: object) -> float:
    assert callable(fn)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=800)
    ap.add_argument("--steps", type=int, default=250)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--no-visuals", action="store_true", help="log only the training record topics")
    ap.add_argument("--dir", type=Path, default=None, help="work folder (default: a temp dir)")
    args = ap.parse_args()

    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        root = Path(tmp) / "ds"
        ds = Dataset.create(root, {"purpose": "bench_data"})
        ids = ds.allocate_ids(args.episodes)
        episodes = [synthetic_episode(rng, eid, args.steps) for eid in ids]
        n_steps = args.episodes * args.steps

        t0 = time.perf_counter()
        for ep in episodes:
            write_episode(ds.writer(ep.episode_id, ep.config, visuals=not args.no_visuals), ep)
        write_s = time.perf_counter() - t0
        del episodes
        mcap_bytes = sum(p.stat().st_size for p in (root / "episodes").glob("*.mcap"))

        t0 = time.perf_counter()
        tr = ds.transitions()
        build_s = time.perf_counter() - t0
        assert len(tr) == n_steps, (len(tr), n_steps)

        npy = Path(tmp) / "npy"
        npy.mkdir()
        for name, a in tr.arrays().items():
            np.save(npy / f"{name}.npy", a)
        npy_bytes = sum(p.stat().st_size for p in npy.iterdir())
        names = list(tr.arrays())
        del tr

        def load_cache() -> object:
            return ds.transitions()

        def load_npy() -> object:
            return {k: np.load(npy / f"{k}.npy") for k in names}

        def touch(arrays: dict[str, np.ndarray]) -> float:
            return float(sum(float(a.sum()) for a in arrays.values()))

        load_npy()  # warm the page cache for both, so disk speed does not decide the ratio
        load_cache()
        load_s = best_of(args.repeat, load_cache)
        npy_s = best_of(args.repeat, load_npy)
        load_touch_s = best_of(args.repeat, lambda: touch(ds.transitions().arrays()))
        npy_touch_s = best_of(args.repeat, lambda: touch(load_npy()))  # type: ignore[arg-type]
        check_s = best_of(1, ds.check)
        read_gbs = read_bandwidth()

    result = {
        "benchmark": "bench_data",
        "episodes": args.episodes,
        "steps": n_steps,
        "visuals": not args.no_visuals,
        "mcap_bytes": mcap_bytes,
        "cache_bytes_npy_equiv": npy_bytes,
        "write_steps_per_s": round(n_steps / write_s),
        "cache_build_steps_per_s": round(n_steps / build_s),
        "load_steps_per_s": round(n_steps / load_s),
        "npy_steps_per_s": round(n_steps / npy_s),
        "load_vs_npy": round(npy_s / load_s, 3),
        "load_touch_steps_per_s": round(n_steps / load_touch_s),
        "npy_touch_steps_per_s": round(n_steps / npy_touch_s),
        "load_touch_vs_npy_touch": round(npy_touch_s / load_touch_s, 3),
        "check_steps_per_s": round(n_steps / check_s),
        "efficiency": efficiency(npy_bytes / load_touch_s / 1e9, read_gbs),
        "read_bandwidth_gbs": round(read_gbs, 2),
        **machine(),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
