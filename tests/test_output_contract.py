"""The output contract (dlotk/outputs.py): every command that writes refuses, in one line and
before anything is written or simulated, an output that is a file, a folder of something else,
an incompatible dataset to append to, and a bad policy, model or dataset argument.

Each case compares a listing of the whole test folder (paths, sizes, mtimes) before and after.
The inputs are tiny and most are fakes: every refusal must come before any heavy work.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from dlotk.errors import DlotkError
from dlotk.logs.dataset import Dataset
from dlotk.outputs import claim_file, claim_folder, claim_stem, describe
from tests.helpers import invoke, one_line_error

TINY_RUN = ["--epochs", "1", "--epoch-steps", "10", "--random-steps", "10", "--device", "cpu", "--quiet"]


def _fake_run(root: Path, algo: str) -> Path:
    """A folder that reads as a finished ``dlotk train ALGO`` run to everything before training."""
    run = {
        "algo": algo,
        "init": "straight",
        "epochs": 1,
        "seed": 0,
        "threads": 1,
        "device": "cpu",
        "run_dir": str(root),
    }
    (root / "checkpoints").mkdir(parents=True)
    (root / "config.json").write_text(json.dumps({"command": f"dlotk train {algo}", "run": run}))
    (root / "checkpoints" / "agent.pt").write_bytes(b"not read before the output is checked")
    return root


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Inputs and outputs of every kind, made once (a few seconds)."""
    w = tmp_path_factory.mktemp("contract")
    common = ["--steps", "4", "--workers", "1", "--quiet"]
    assert invoke("collect", "--episodes", "2", *common, "--out", str(w / "ds")).exit_code == 0
    assert invoke("collect", "--episodes", "1", *common, "--out", str(w / "ds2")).exit_code == 0
    r = invoke("dataset", "export", str(w / "ds"), "--out", str(w / "lerobot"), "--quiet")
    assert r.exit_code == 0, r.output
    # A dataset with a truncated episode file.
    shutil.copytree(w / "ds", w / "truncated")
    ep = sorted((w / "truncated" / "episodes").glob("*.mcap"))[0]
    ep.write_bytes(ep.read_bytes()[: ep.stat().st_size // 2])
    (w / "file").write_text("a regular file\n")
    (w / "junk").mkdir()
    (w / "junk" / "notes.txt").write_text("someone else's folder\n")
    # Outputs of other commands, as their markers say (what the contract reads).
    (w / "evaluation").mkdir()
    (w / "evaluation" / "eval.json").write_text(json.dumps({"command": "dlotk eval"}))
    shutil.copytree(w / "ds", w / "evaluation" / "episodes")
    marker = w / "evaluation" / "episodes" / "dataset.json"
    marker.write_text(json.dumps({**json.loads(marker.read_text()), "meta": {"created_by": "dlotk eval"}}))
    (w / "demo").mkdir()
    (w / "demo" / "eval.json").write_text(json.dumps({"command": "dlotk demo"}))
    (w / "rigrun").mkdir()
    (w / "rigrun" / "run.json").write_text(json.dumps({"command": "dlotk run --rig sim-twin --out x"}))
    _fake_run(w / "sacrun", "sac")
    _fake_run(w / "mbporun", "mbpo")
    (w / "model").mkdir()
    (w / "model" / "report.json").write_text(json.dumps({"created_by": "dlotk train model"}))
    np.save(w / "good.npy", np.zeros((13, 2)))
    np.save(w / "badgoals.npy", np.zeros(3))
    (w / "fake.mcap").write_bytes(b"\x89MCAP0\r\n not really")
    (w / "fake.pt").write_bytes(b"not a torch file")
    (w / "notrerun.rrd").write_text("not a recording\n")
    return w


def _listing(root: Path) -> dict[str, tuple[int, int]]:
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            st = p.lstat()
            out[str(p.relative_to(root))] = (st.st_size if p.is_file() else 0, st.st_mtime_ns)
    return out


EVAL = ["-c", "servo", "--cases", "1", "--max-steps", "2", "--workers", "1", "--quiet"]
RUN = ["--controller", "servo", "--target", "straight", "--cases", "1", "--max-steps", "2", "--quiet"]
COLLECT = ["--episodes", "1", "--steps", "4", "--workers", "1", "--quiet"]

# (case id, arguments with {w} for the folder, text the one error line holds)
# fmt: off
CASES = [
    # The output is an existing regular file.
    ("collect-file", ["collect", *COLLECT, "--out", "{w}/file"], "is a file"),
    ("collect-inside-file", ["collect", *COLLECT, "--out", "{w}/file/ds"], "is a file"),
    ("eval-file", ["eval", *EVAL, "--out", "{w}/file"], "is a file"),
    ("demo-file", ["demo", "--cases", "1", "--workers", "1", "-q", "--out", "{w}/file"], "is a file"),
    ("run-file", ["run", *RUN, "--out", "{w}/file"], "is a file"),
    ("mbpo-file", ["train", "mbpo", *TINY_RUN, "--run-dir", "{w}/file"], "is a file"),
    ("sac-file", ["train", "sac", *TINY_RUN, "--run-dir", "{w}/file"], "is a file"),
    ("model-file", ["train", "model", "{w}/ds", "-q", "--out", "{w}/file"], "is a file"),
    ("export-file", ["train", "export", "{w}/sacrun", "--out", "{w}/file"], "not written by"),
    ("export-folder", ["train", "export", "{w}/sacrun", "--out", "{w}/junk"], "is a folder"),
    ("plot-curves-file", ["plot", "curves", "{w}/sacrun", "--out", "{w}/file"], "is a file"),
    ("plot-curriculum-file", ["plot", "curriculum", "{w}/mbporun", "--out", "{w}/file"], "is a file"),
    ("replay-file", ["replay", "{w}/ds", "--out", "{w}/notrerun.rrd"], "not written by"),
    ("replay-inside-file", ["replay", "{w}/ds", "--out", "{w}/file/r.rrd"], "is a file"),
    ("merge-file", ["dataset", "merge", "{w}/ds", "{w}/ds2", "--out", "{w}/file"], "is a file"),
    ("split-file", ["dataset", "split", "{w}/ds", "-r", "1,1", "-o", "{w}/a", "-o", "{w}/file"], "is a file"),
    ("filter-file", ["dataset", "filter", "{w}/ds", "--where", "init=straight", "--out", "{w}/file"], "is a file"),
    ("export-lerobot-file", ["dataset", "export", "{w}/ds", "-q", "--out", "{w}/file"], "is a file"),
    ("import-file", ["dataset", "import", "{w}/lerobot", "-q", "--out", "{w}/file"], "is a file"),
    ("suite-file", ["dataset", "suite", "--cases", "1", "-q", "--out", "{w}/file"], "is a file"),
    ("merge-inside-file", ["dataset", "merge", "{w}/ds", "{w}/ds2", "--out", "{w}/file/m"], "is a file"),
    ("split-inside-file", ["dataset", "split", "{w}/ds", "-r", "1,1", "-o", "{w}/a", "-o", "{w}/file/b"], "is a file"),
    ("filter-inside-file", ["dataset", "filter", "{w}/ds", "--where", "init=straight", "--out", "{w}/file/f"],
     "is a file"),
    ("export-lerobot-inside-file", ["dataset", "export", "{w}/ds", "-q", "--out", "{w}/file/l"], "is a file"),
    ("import-inside-file", ["dataset", "import", "{w}/lerobot", "-q", "--out", "{w}/file/i"], "is a file"),
    ("suite-inside-file", ["dataset", "suite", "--cases", "1", "-q", "--out", "{w}/file/s"], "is a file"),
    # The output is a non-empty folder of something else.
    ("collect-junk", ["collect", *COLLECT, "--out", "{w}/junk"], "not made by dlotk"),
    ("collect-evaluation", ["collect", *COLLECT, "--out", "{w}/evaluation"], "holds an evaluation of dlotk eval"),
    ("collect-eval-episodes", ["collect", *COLLECT, "--out", "{w}/evaluation/episodes"], "a dataset of dlotk"),
    ("eval-junk", ["eval", *EVAL, "--out", "{w}/junk"], "not made by dlotk"),
    ("eval-dataset", ["eval", *EVAL, "--out", "{w}/ds"], "holds a dataset of dlotk collect"),
    ("eval-demo", ["eval", *EVAL, "--out", "{w}/demo"], "holds an evaluation of dlotk demo"),
    ("eval-again", ["eval", *EVAL, "--out", "{w}/evaluation"], "already holds an evaluation"),
    ("demo-run", ["demo", "--cases", "1", "--workers", "1", "-q", "--out", "{w}/rigrun"], "a rig run of dlotk run"),
    ("demo-eval", ["demo", "--cases", "1", "--workers", "1", "-q", "--out", "{w}/evaluation"], "of dlotk eval"),
    ("run-demo", ["run", *RUN, "--out", "{w}/demo"], "holds an evaluation of dlotk demo"),
    ("run-again", ["run", *RUN, "--out", "{w}/rigrun"], "already holds a rig run"),
    ("mbpo-evaluation", ["train", "mbpo", *TINY_RUN, "--run-dir", "{w}/evaluation"], "holds an evaluation"),
    ("mbpo-dataset", ["train", "mbpo", *TINY_RUN, "--run-dir", "{w}/ds"], "holds a dataset"),
    ("mbpo-sac-run", ["train", "mbpo", *TINY_RUN, "--run-dir", "{w}/sacrun"], "training run of dlotk train sac"),
    ("sac-junk", ["train", "sac", *TINY_RUN, "--run-dir", "{w}/junk"], "not made by dlotk"),
    ("model-dataset", ["train", "model", "{w}/ds", "-q", "--out", "{w}/ds2"], "holds a dataset"),
    ("model-run", ["train", "model", "{w}/ds", "-q", "--out", "{w}/sacrun"], "holds a training run"),
    ("merge-junk", ["dataset", "merge", "{w}/ds", "{w}/ds2", "--out", "{w}/junk"], "not made by dlotk"),
    ("filter-junk", ["dataset", "filter", "{w}/ds", "--where", "init=straight", "--out", "{w}/junk"], "not made by dlotk"),
    ("export-lerobot-junk", ["dataset", "export", "{w}/ds", "-q", "--out", "{w}/junk"], "not made by dlotk"),
    ("import-junk", ["dataset", "import", "{w}/lerobot", "-q", "--out", "{w}/junk"], "not made by dlotk"),
    ("split-junk", ["dataset", "split", "{w}/ds", "-r", "1,1", "-o", "{w}/a", "-o", "{w}/junk"], "not made by dlotk"),
    ("suite-dataset", ["dataset", "suite", "--cases", "1", "-q", "--out", "{w}/ds"], "holds a dataset of dlotk collect"),
    ("replay-folder", ["replay", "{w}/ds", "--out", "{w}/junk"], "is a folder"),
    # An incompatible dataset to append to.
    ("collect-stiffer", ["collect", *COLLECT, "--stiffness-scale", "10", "--out", "{w}/ds"], "stiffness_scale"),
    ("collect-diverse", ["collect", *COLLECT, "--init", "diverse", "--out", "{w}/ds"], "init is"),
    # A bad policy, model or dataset argument.
    ("eval-npy-policy", ["eval", *EVAL[2:], "--policy", "{w}/good.npy", "--out", "{w}/new"], "not a dlotk policy"),
    ("eval-mcap-policy", ["eval", *EVAL[2:], "--policy", "{w}/fake.mcap", "--out", "{w}/new"], "not a dlotk policy"),
    ("eval-mcap-model", ["eval", *EVAL[2:], "-c", "mpc", "--model", "{w}/fake.mcap", "--out", "{w}/new"], "--model"),
    ("eval-missing-policy", ["eval", *EVAL[2:], "--policy", "{w}/nope.pt", "--out", "{w}/new"], "does not exist"),
    ("run-npy-policy", ["run", *RUN[2:], "--policy", "{w}/good.npy", "--out", "{w}/new"], "not a dlotk policy"),
    ("mbpo-no-init-dataset", ["train", "mbpo", *TINY_RUN, "--init-dataset", "/nope", "--run-dir", "{w}/new"], "/nope"),
    ("mbpo-truncated-init", ["train", "mbpo", *TINY_RUN, "--init-dataset", "{w}/truncated", "--run-dir", "{w}/new"],
     "--init-dataset"),
    ("model-mcap-dataset", ["train", "model", "{w}/fake.mcap", "-q", "--out", "{w}/new"], "is a file"),
    ("model-truncated", ["train", "model", "{w}/truncated", "-q", "--out", "{w}/new"], "truncated"),
    ("model-missing", ["train", "model", "{w}/nope", "-q", "--out", "{w}/new"], "does not exist"),
    ("export-not-a-run", ["train", "export", "{w}/ds", "--out", "{w}/p.pt"], "not a training run"),
    ("collect-bad-goals", ["collect", *COLLECT, "--goals", "{w}/badgoals.npy", "--out", "{w}/new"], "goal"),
]
# fmt: on


@pytest.mark.parametrize(("args", "needle"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_every_writing_command_refuses_in_one_line_and_writes_nothing(
    world: Path, args: list[str], needle: str
) -> None:
    before = _listing(world)
    result = invoke(*[a.format(w=world) for a in args])
    one_line_error(result, needle, alone=True)
    assert _listing(world) == before


def test_demo_replaces_only_its_own_folder(world: Path, tmp_path: Path) -> None:
    assert claim_folder(world / "demo", "dlotk demo", own="reuse")
    with pytest.raises(DlotkError, match="already holds an evaluation of dlotk eval"):
        claim_folder(world / "evaluation", "dlotk eval")
    assert not claim_folder(tmp_path / "new", "dlotk eval") and not claim_folder(tmp_path, "dlotk eval")


def test_what_a_folder_holds_is_named(world: Path) -> None:
    assert describe(world / "ds") == "a dataset of dlotk collect"
    assert describe(world / "mbporun") == "a training run of dlotk train mbpo"
    assert describe(world / "rigrun") == "a rig run of dlotk run"
    assert describe(world / "model") == "a dynamics model of dlotk train model"
    assert describe(world / "lerobot") == "a LeRobot dataset of dlotk dataset export"
    assert describe(world / "junk") == "1 entry not made by dlotk (notes.txt)"


def test_file_outputs_are_replaced_only_when_their_own(world: Path, tmp_path: Path) -> None:
    assert not claim_file(tmp_path / "a.rrd", "dlotk replay")
    assert claim_file(world / "file", "x", own=lambda p: True)
    with pytest.raises(DlotkError, match="not written by x"):
        claim_file(world / "file", "x", own=lambda p: False)
    # A plot's files beside its stem are replaced; the stem itself a file is refused.
    (tmp_path / "fig.png").write_bytes(b"old")
    claim_stem(tmp_path / "fig", "dlotk plot", [tmp_path / "fig.png"])
    with pytest.raises(DlotkError, match="takes a stem"):
        claim_stem(world / "file", "dlotk plot", [world / "file.png"])


def test_collect_appends_to_its_own_compatible_dataset_or_when_asked(tmp_path: Path) -> None:
    ds, common = tmp_path / "ds", ["--steps", "3", "--workers", "1", "--quiet", "--episodes", "1"]
    assert invoke("collect", *common, "--out", str(ds)).exit_code == 0
    assert invoke("collect", *common, "--seed", "1", "--out", str(ds)).exit_code == 0
    result = invoke("collect", *common, "--stiffness-scale", "10", "--allow-mixed", "--out", str(ds))
    assert result.exit_code == 0, result.output
    assert len(list((ds / "episodes").glob("*.mcap"))) == 3


def test_config_fields_are_named_as_flags() -> None:
    one_line_error(invoke("train", "model", "x", "--out", "y", "--members", "0"), "--members 0", alone=True)
    one_line_error(
        invoke("train", "model", "x", "--out", "y", "--members", "3", "--elites", "4"),
        "--elites 4 must be in [1, --members 3]",
    )
    one_line_error(invoke("train", "model", "x", "--out", "y", "--time-limit", "-5"), "--time-limit -5.0")
    one_line_error(invoke("run", "--target", "straight", "--out", "y", "--drop", "1.5"), "--drop 1.5")
    one_line_error(
        invoke("run", "--target", "straight", "--out", "y", "--image-every", "-1"), "--image-every -1"
    )


def test_replay_refuses_its_out_before_reading_any_episode(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # replay --out was checked only after every episode had been read (slow on a big dataset).
    import dlotk.cli.replay as replay_cli

    def no_reading(*args: object, **kw: object) -> None:
        raise AssertionError("episodes were read before --out was checked")

    monkeypatch.setattr(replay_cli, "load_episodes", no_reading)
    ds = Dataset.create(tmp_path / "ds")
    (tmp_path / "notes.rrd").write_text("my notes\n")
    one_line_error(
        invoke("replay", str(ds.root), "--out", str(tmp_path / "notes.rrd")), "not written by", alone=True
    )
