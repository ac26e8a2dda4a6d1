"""``--backend ray``: evaluation and collection through a real local Ray cluster (loopback only).

Not collected by pytest directly: ``tests/test_ray.py`` runs this file in a network namespace
of its own (``unshare -n``) whose only interface is the loopback, because Ray 2.61's GCS and
raylet bind every interface of the host whatever node IP they are given.

One cluster (two CPUs, no dashboard, bound to 127.0.0.1) serves the whole module; the results
must equal the local backend's with the same seeds, and a worker killed mid-episode costs
only that episode, which is rerun under its id.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import ray
from helpers import TINY_MBPO, TINY_TRAIN, train_args
from typer.testing import CliRunner

from dlotk.cli.main import app
from dlotk.eval.evaluate import EvalConfig, evaluate
from dlotk.logs.dataset import Dataset
from dlotk.sim.collect import CollectConfig, collect

FIELDS = ("t", "X", "r", "goal", "error", "dr", "reward", "terminated", "truncated")


def die_once_hook(flag: str) -> Callable[[], None]:
    """A Ray worker setup hook: the first worker to find ``flag`` removes it and exits at once.

    It dies as a kill would, where a real death costs most: in collection past half an
    episode (its fifth command of an 8-step episode, four steps written), in the curriculum's
    imagined evaluation as a task starts its rollouts. The hook patches the worker's own copy
    of the two modules, so production code carries no test hook.
    """

    def hook() -> None:
        import os

        import dlotk.rl.curriculum as curriculum
        import dlotk.sim.collect as collect

        def die_if_flagged() -> None:
            try:
                os.remove(flag)  # only one worker wins the file
            except OSError:
                return
            os._exit(1)

        class DyingExplorer(collect.Explorer):  # type: ignore[misc,valid-type]
            calls = 0

            def act(self, obs: Any) -> Any:
                self.calls += 1
                if self.calls == 5:
                    die_if_flagged()
                return super().act(obs)

        evaluation = curriculum.imagined_evaluation

        def dying_evaluation(*args: Any, **kwargs: Any) -> Any:
            die_if_flagged()
            return evaluation(*args, **kwargs)

        collect.Explorer = DyingExplorer  # type: ignore[misc]
        curriculum.imagined_evaluation = dying_evaluation  # type: ignore[assignment]

    return hook


@pytest.fixture(scope="module")
def die_flag(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A local Ray cluster for the module; the returned path, once created, kills one worker."""
    flag = tmp_path_factory.mktemp("ray") / "die-once"
    ray.init(
        address="local",
        num_cpus=2,
        include_dashboard=False,
        _node_ip_address="127.0.0.1",
        log_to_driver=False,
        runtime_env={"worker_process_setup_hook": die_once_hook(str(flag))},
    )
    yield flag
    ray.shutdown()


def _listening() -> list[str]:
    """Local addresses of every listening TCP socket in this network namespace."""
    out = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            if state == "0A":  # LISTEN
                out.append(local.split(":")[0])
    return out


def test_the_cluster_is_reachable_only_through_the_loopback(die_flag: Path) -> None:
    import socket

    assert [name for _, name in socket.if_nameindex()] == ["lo"]  # this network namespace's interfaces
    loopback = {"0100007F", "00000000000000000000000001000000", "0000000000000000FFFF00000100007F"}
    addresses = _listening()
    assert addresses and set(addresses) <= loopback, addresses


def _same_episodes(a: Path, b: Path) -> None:
    da, db = Dataset.open(a), Dataset.open(b)
    assert da.episode_ids() == db.episode_ids()
    for eid in da.episode_ids():
        ea, eb = da.read(eid), db.read(eid)
        for name in FIELDS:
            assert np.array_equal(getattr(ea, name), getattr(eb, name)), (eid, name)
        assert list(ea.stage) == list(eb.stage) and ea.end_reason == eb.end_reason


def test_eval_on_ray_equals_local(tmp_path: Path, die_flag: Path) -> None:
    kw = dict(
        controllers=("two-stage", "servo"),
        suites=("diverse",),
        cases=2,
        max_steps=6,
        plots=False,
        replay=False,
    )
    local = evaluate(EvalConfig(out=tmp_path / "local", workers=1, **kw))  # type: ignore[arg-type]
    remote = evaluate(EvalConfig(out=tmp_path / "ray", workers=2, backend="ray", **kw))  # type: ignore[arg-type]
    assert remote.retried == []
    assert [r[:10] for r in local.rows] == [r[:10] for r in remote.rows]  # the rest are decision times
    for key, res in local.results.items():
        for a, b in zip(res, remote.results[key], strict=True):
            assert (a.case_id, a.episode_id, a.end_reason, a.stages) == (
                b.case_id,
                b.episode_id,
                b.end_reason,
                b.stages,
            )
            assert np.array_equal(a.errors, b.errors)
    assert Dataset.open(tmp_path / "ray" / "episodes").check().ok
    _same_episodes(tmp_path / "local" / "episodes", tmp_path / "ray" / "episodes")


def test_collect_on_ray_equals_local(tmp_path: Path, die_flag: Path) -> None:
    kw = dict(episodes=3, steps=6, seed=5, visuals=False)
    local = collect(CollectConfig(out=tmp_path / "local", workers=1, **kw))  # type: ignore[arg-type]
    remote = collect(CollectConfig(out=tmp_path / "ray", workers=2, backend="ray", **kw))  # type: ignore[arg-type]
    assert remote.retried == [] and remote.steps == local.steps and remote.end_reasons == local.end_reasons
    _same_episodes(tmp_path / "local", tmp_path / "ray")


def test_a_worker_killed_mid_episode_loses_only_that_episode(tmp_path: Path, die_flag: Path) -> None:
    kw = dict(episodes=4, steps=8, seed=2, visuals=False)
    local = collect(CollectConfig(out=tmp_path / "local", workers=1, **kw))  # type: ignore[arg-type]
    die_flag.touch()  # the first worker past half an episode removes it and exits at once
    out = tmp_path / "ray"
    result = CliRunner().invoke(
        app,
        [
            "collect",
            "--out",
            str(out),
            "-n",
            "4",
            "--steps",
            "8",
            "--seed",
            "2",
            "--no-visuals",
            "--backend",
            "ray",
            "-q",
        ],
    )
    assert result.exit_code == 0, result.output
    assert not die_flag.exists(), "no worker died"
    assert "retried 1 episodes whose Ray worker died: ep-00000" in result.output
    ds = Dataset.open(out)
    assert ds.check().ok and len(ds) == 4 and ds.info().unfinished == 0
    assert local.steps == 4 * 8
    _same_episodes(tmp_path / "local", out)


def test_backend_ray_without_ray_names_the_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    for args in (
        ["collect", "-n", "1", "--out", str(tmp_path / "c")],
        ["eval", "-c", "servo", "--cases", "1", "--out", str(tmp_path / "e")],
        ["train", "mbpo", "--run-dir", str(tmp_path / "t")],
    ):
        result = CliRunner().invoke(app, [*args, "--backend", "ray", "-q"])
        assert result.exit_code == 2
        assert result.output.strip() == "error: --backend ray needs Ray: pip install 'dlotk[ray]'"
    assert not any((tmp_path / d).exists() for d in "cet")


def test_backend_options_are_checked(tmp_path: Path) -> None:
    # The library names the settings; the command line writes them as its flags.
    with pytest.raises(ValueError, match="backend='dask' is not one of local, ray"):
        CollectConfig(out=tmp_path, backend="dask")
    with pytest.raises(ValueError, match=r"address='127\.0\.0\.1:6379' is only used with backend=ray"):
        EvalConfig(out=tmp_path, address="127.0.0.1:6379")
    for args, line in (
        (["collect", "--backend", "dask"], "error: --backend 'dask' is not one of local, ray"),
        (
            ["eval", "-c", "servo", "--address", "127.0.0.1:6379"],
            "error: --address '127.0.0.1:6379' is only used with --backend ray",
        ),
    ):
        result = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "o"), "-q"])
        assert (result.exit_code, result.output.strip()) == (2, line)
    assert not (tmp_path / "o").exists()


def _small_model_and_agent() -> tuple[Any, Any]:
    """A small ensemble with fitted statistics and a small agent: the curriculum's two networks."""
    from dlotk.models.ensemble import Ensemble, EnsembleConfig
    from dlotk.rl.sac import SAC, SACConfig

    model = Ensemble(EnsembleConfig(n_members=3, n_elites=2, hidden=32, device="cpu", compile=False, seed=1))
    agent = SAC(SACConfig(hidden=(32, 32), device="cpu", seed=2))
    return model, agent


def test_imagined_evaluation_on_ray_equals_local_and_survives_a_dead_worker(die_flag: Path) -> None:
    from dlotk.rl.curriculum import evaluate_candidates
    from dlotk.sim.config import EnvConfig
    from dlotk.sim.env import straight_pose
    from dlotk.sim.shapes import straight_shape

    model, agent = _small_model_and_agent()
    env = EnvConfig()
    rng = np.random.default_rng(3)
    X0 = straight_shape(env.material.length)
    goals = X0[None] + rng.uniform(-0.05, 0.05, (13, 1, 2))
    args = (model, agent, env, goals, X0, straight_pose(env.material.length), 3, 6)
    e_loc, s_loc, _ = evaluate_candidates(*args, noise_seed=11)
    e_ray, s_ray, retries = evaluate_candidates(*args, noise_seed=11, backend="ray", candidates_per_task=4)
    assert retries == []
    np.testing.assert_allclose(e_ray, e_loc, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(s_ray, s_loc, rtol=1e-5, atol=1e-15)
    die_flag.touch()  # the first task to start removes it and exits at once
    e_die, s_die, retries = evaluate_candidates(*args, noise_seed=11, backend="ray", candidates_per_task=4)
    assert not die_flag.exists() and len(retries) == 1 and retries[0].attempt == 0
    np.testing.assert_allclose(e_die, e_loc, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(s_die, s_loc, rtol=1e-5, atol=1e-15)
    e_other, _, _ = evaluate_candidates(*args, noise_seed=12, backend="ray", candidates_per_task=4)
    assert np.abs(e_other - e_loc).max() > 1e-6  # the noise is there, and seeded


def test_train_mbpo_curriculum_on_ray_chooses_the_local_goals(tmp_path: Path, die_flag: Path) -> None:
    import json

    from dlotk.logs.curriculum_record import epoch_path, read_curriculum_epoch

    tiny = {
        **TINY_TRAIN,
        **TINY_MBPO,
        "updates_per_step": 2,
        "curriculum_candidates": 40,
        "curriculum_rollouts": 2,
        "curriculum_horizon": 5,
    }
    runs = {}
    for name, extra in (("local", []), ("ray", ["--backend", "ray", "--task-candidates", "15"])):
        runs[name] = tmp_path / name
        result = CliRunner().invoke(app, [*train_args("mbpo", runs[name], **tiny), *extra])
        assert result.exit_code == 0, result.output
    loc, rem = ([read_curriculum_epoch(epoch_path(runs[n], e)) for e in (0, 1)] for n in ("local", "ray"))
    for a, b in zip(loc, rem, strict=True):
        np.testing.assert_array_equal(a.candidates, b.candidates)
        np.testing.assert_allclose(b.e_min, a.e_min, rtol=1e-6, atol=1e-9)
        np.testing.assert_array_equal(a.chosen, b.chosen)
    metrics = [json.loads(ln) for ln in (runs["ray"] / "metrics.jsonl").read_text().splitlines()]
    assert [m["goals"]["curriculum_retries"] for m in metrics if "goals" in m] == [0.0, 0.0]
