"""Every long-running function reports progress in one shape (:class:`dlotk.progress.Progress`)."""

from __future__ import annotations

from pathlib import Path

from dlotk.eval.evaluate import EvalConfig, evaluate
from dlotk.eval.metrics import CaseResult
from dlotk.eval.suites import SuiteConfig, generate_suite
from dlotk.progress import Progress
from dlotk.sim.collect import CollectConfig, collect


def _recorder() -> tuple[list[Progress], object]:
    seen: list[Progress] = []
    return seen, seen.append


def test_collection_suites_and_evaluation_report_the_same_shape(tmp_path: Path) -> None:
    seen, record = _recorder()
    collect(CollectConfig(out=tmp_path / "c", episodes=3, steps=4, seed=1, workers=1, visuals=False), record)  # type: ignore[arg-type]
    assert [p.done for p in seen] == [1, 2, 3] and {p.total for p in seen} == {3}
    assert {p.phase for p in seen} == {"collect"} and seen[-1].live["steps"] == 12
    assert sum(seen[-1].live["ends"].values()) == 3

    seen.clear()
    generate_suite(SuiteConfig(out=tmp_path / "s", kind="diverse", cases=2, seed=5), record)  # type: ignore[arg-type]
    assert [p.done for p in seen] == [1, 2] and {p.total for p in seen} == {2}
    assert all(p.phase == "suite" and p.live["attempts"] >= p.done for p in seen)

    seen.clear()
    cfg = EvalConfig(
        out=tmp_path / "e",
        controllers=("servo",),
        suites=(str(tmp_path / "s"),),
        workers=1,
        max_steps=3,
        plots=False,
        replay=False,
        visuals=False,
    )
    evaluate(cfg, record)  # type: ignore[arg-type]
    assert [p.done for p in seen] == [1, 2] and {p.total for p in seen} == {2}
    assert all(isinstance(p.item, CaseResult) and "servo" in p.phase for p in seen)
