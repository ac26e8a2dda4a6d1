"""Episodes a user opens in rerun or Foxglove draw the scene: eval and demo log the Foxglove topics.

`rerun runs/demo/episodes/episodes/ep-000000.mcap` drew nothing (issue 18): evaluation
episodes held only /dlotk/step and /dlotk/episode_end. They carry the viewer topics unless
`--no-visuals`.
"""

from __future__ import annotations

from pathlib import Path

from helpers import invoke

from dlotk.logs import schema
from dlotk.logs.dataset import Dataset
from dlotk.logs.reader import episode_info

VIEWER_TOPICS = (
    schema.TOPIC_SHAPE,
    schema.TOPIC_TARGET,
    schema.TOPIC_GRIPPERS,
    schema.TOPIC_TF,
    schema.TOPIC_SCENE,
)
EVAL = [
    "eval",
    "-c",
    "servo",
    "--suite",
    "straight",
    "--cases",
    "1",
    "--max-steps",
    "3",
    "--workers",
    "1",
    "--no-plots",
    "--no-replay",
    "-q",
]


def _topics(out: Path) -> dict[str, int]:
    ds = Dataset.find(out)
    (eid,) = ds.episode_ids()
    return episode_info(ds.episode_path(eid)).messages


def test_an_eval_episode_carries_the_foxglove_topics(tmp_path: Path) -> None:
    res = invoke(*EVAL, "--out", str(tmp_path / "e"))
    assert res.exit_code == 0, res.output
    topics = _topics(tmp_path / "e")
    n_obs = topics[schema.TOPIC_STEP]
    for topic in VIEWER_TOPICS:
        assert topics.get(topic, 0) > 0, (topic, topics)
    assert topics[schema.TOPIC_SHAPE] == n_obs  # the cable at every observation


def test_no_visuals_logs_only_the_training_record(tmp_path: Path) -> None:
    res = invoke(*EVAL, "--no-visuals", "--out", str(tmp_path / "e"))
    assert res.exit_code == 0, res.output
    assert set(_topics(tmp_path / "e")) == {schema.TOPIC_STEP, schema.TOPIC_END}


def test_training_episodes_carry_the_foxglove_topics_and_a_resume_may_drop_them(tmp_path: Path) -> None:
    # Training and its periodic evaluation logged only the training record (visuals=False).
    run = tmp_path / "sac"
    tiny = [
        "train",
        "sac",
        "--run-dir",
        str(run),
        "--epochs",
        "1",
        "--epoch-steps",
        "10",
        "--random-steps",
        "10",
        "--max-episode-steps",
        "10",
        "--eval-every",
        "1",
        "--device",
        "cpu",
        "-q",
    ]
    res = invoke(*tiny)
    assert res.exit_code == 0, res.output
    for folder in (run / "episodes", run / "eval"):
        ds = Dataset.find(folder)
        assert len(ds) > 0, folder
        for eid in ds.episode_ids():
            topics = episode_info(ds.episode_path(eid)).messages
            assert all(topics.get(t, 0) > 0 for t in VIEWER_TOPICS), (folder, eid, topics)
    # Visuals do not change what is learned: a resumed run may turn them off.
    res = invoke(*tiny[:4], "--epochs", "2", *tiny[6:], "--no-visuals")
    assert res.exit_code == 0, res.output
    ds = Dataset.find(run / "episodes")
    last = episode_info(ds.episode_path(ds.episode_ids()[-1])).messages
    assert set(last) == {schema.TOPIC_STEP, schema.TOPIC_END}
