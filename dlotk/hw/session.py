"""``dlotk run``: build the rig (hardware or twin), run a controller towards targets, report.

Everything goes into one output folder, laid out like ``dlotk eval``'s:

* ``episodes/``: one MCAP file per target (see :mod:`dlotk.hw.run` for what it holds);
* ``results.md`` / ``results.csv`` / ``results.jsonl``: Table I's columns over the tracked
  error (what the controller saw); in the twin also a row over the simulator's true error;
* ``curves/<case>.png``: the error curve of each target;
* ``replay.rrd``: the rerun recording;
* ``run.json``: the configuration, the rig, tracking accuracy (twin) and the loop's latency
  budget (capture, tracking, controller, command) against the camera period.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from dlotk.errors import DlotkError
from dlotk.eval.evaluate import check_controller_file, protocol_label
from dlotk.eval.metrics import CaseResult
from dlotk.eval.report import plot_case, table_rows, write_tables
from dlotk.eval.runner import ControllerSpec
from dlotk.eval.suites import EvalSuite, resolve_suite
from dlotk.hw.calibration import Calibration
from dlotk.hw.cameras import make_camera
from dlotk.hw.config import (
    SIM_TWIN,
    ArmSpec,
    CameraConfig,
    LoopConfig,
    RigConfig,
    RigRunConfig,
    TrackerConfig,
    TwinFaults,
    load_rig_config,
)
from dlotk.hw.rig import Rig
from dlotk.hw.run import RigEpisode, calibration_bytes, run_episode, twin_result
from dlotk.hw.sim_camera import SimCamera, SimCameraConfig
from dlotk.hw.tracker import MarkerTracker
from dlotk.hw.twin import ArmFaults, SimArm, TwinWorld
from dlotk.hw.ur import URArm
from dlotk.logs import schema
from dlotk.outputs import claim_folder
from dlotk.progress import ProgressFn
from dlotk.provenance import provenance
from dlotk.sim.config import EnvConfig
from dlotk.sim.env import make_observation

if TYPE_CHECKING:
    from dlotk.viz.live import LiveView

TWIN_MAX_SPEED = 0.075
"""The twin's arms' planar speed limit (m/s): a step of the simulator may move a gripper 10 mm
in x and in y at once, 14 mm in 0.2 s, which this admits, so the twin does not slow the
controllers down against plain simulation."""


def sim_twin_config(faults: TwinFaults | None = None, base: EnvConfig | None = None) -> RigConfig:
    """The twin's rig configuration: the simulator's boxes, a 640x480 camera at 30 Hz."""
    faults = faults or TwinFaults()
    env = base or EnvConfig()
    arms = tuple(ArmSpec("sim", box, max_speed=TWIN_MAX_SPEED) for box in env.boxes)
    camera = SimCameraConfig(
        fps=30.0,
        drop_prob=faults.drop_prob,
        occlude=faults.occlude,
        occlude_from=faults.occlude_from,
        occlude_until=faults.occlude_until,
        noise_std=faults.noise_std,
    )
    return RigConfig(
        name=SIM_TWIN,
        arms=(arms[0], arms[1]),
        camera_kind="sim",
        camera=camera,
        tracker=TrackerConfig(),
        loop=LoopConfig(decision_period=env.control_period, frame_period=1.0 / camera.fps),
        dlo_length=env.material.length,
        stretch_limit=env.stretch_limit,
    )


def twin_arms(
    rig_cfg: RigConfig,
    world: TwinWorld,
    faults: TwinFaults | None = None,
    bases: npt.ArrayLike | None = None,
    touch_noise: float = 0.0,
    seed: int = 0,
) -> tuple[SimArm, SimArm]:
    """The twin's two arms on ``world`` (not yet connected).

    Args:
        rig_cfg: The twin's rig (its boxes, limits and frame period).
        world: The simulation they move.
        faults: Injected faults (the left arm's refused commands).
        bases: ``(2, 3)`` where the simulated robots' bases stand in the table frame; zeros
            (the twin's arms report in the table frame) by default.
        touch_noise: Standard deviation (m) of each arm's base-frame tool readings.
        seed: Seed of that noise (the right arm's stream is the next seed).
    """
    period = rig_cfg.loop.frame_period
    where = np.zeros((2, 3)) if bases is None else np.asarray(bases, dtype=np.float64).reshape(2, 3)
    refuse = ArmFaults((faults or TwinFaults()).refuse_at)
    left, right = rig_cfg.arms
    return (
        SimArm("left", 0, world, left.limits, period, refuse, where[0], touch_noise, seed),
        SimArm("right", 1, world, right.limits, period, None, where[1], touch_noise, seed + 1),
    )


def ur_arms(
    rig_cfg: RigConfig, bases: npt.ArrayLike | None = None, watchdog: bool = True
) -> tuple[URArm, URArm]:
    """A hardware rig's two UR arms (not yet connected), built from its rig file.

    Args:
        rig_cfg: The rig.
        bases: ``(2, 3)`` the base poses to use (a calibration's); the rig file's
            ``base_pose`` by default.
        watchdog: Keep the rig file's ``watchdog_hz``. ``False`` for work that streams no
            commands (free-drive, status reads), which the watchdog would stop.

    Raises:
        DlotkError: An arm whose driver is not ``"ur"``.
    """
    period = rig_cfg.loop.frame_period
    arms = []
    for i, (name, spec) in enumerate(zip(("left", "right"), rig_cfg.arms, strict=True)):
        if spec.driver != "ur" or spec.ur is None:
            raise DlotkError(f"{rig_cfg.source}: arms.{name}.driver = 'sim' needs rig=sim-twin")
        ur_cfg = spec.ur if watchdog else replace(spec.ur, watchdog_hz=None)
        if bases is not None:
            x, y, yaw = (float(v) for v in np.asarray(bases, dtype=np.float64).reshape(2, 3)[i])
            ur_cfg = replace(ur_cfg, base_pose=(x, y, yaw))
        arms.append(URArm(name, ur_cfg, spec.limits, period))
    return arms[0], arms[1]


def open_rig(
    rig_cfg: RigConfig,
    faults: TwinFaults | None = None,
    dry_run: bool = False,
    echo: Callable[[str], Any] = print,
) -> tuple[Rig, TwinWorld | None, Any]:
    """Build the rig's devices (not yet connected): ``(rig, twin world or None, calibration)``.

    Raises:
        DlotkError: A missing calibration, a missing vendor SDK (the ``hardware`` extra).
    """
    env = rig_cfg.env()
    period = rig_cfg.loop.frame_period
    if rig_cfg.is_twin:
        world = TwinWorld(env, period)
        assert isinstance(rig_cfg.camera, SimCameraConfig)  # the twin's rig is built with one
        camera = SimCamera(world.model, world.render_data, rig_cfg.camera, name="twin_overhead")
        calibration = camera.calibration()
        arms = twin_arms(rig_cfg, world, faults)
        tracker = MarkerTracker(rig_cfg.tracker, calibration, rig_cfg.dlo_length)
        return Rig(arms, camera, tracker, env, dry_run, echo), world, calibration

    assert rig_cfg.calibration is not None
    calibration = Calibration.load(rig_cfg.calibration)
    assert isinstance(rig_cfg.camera, CameraConfig)  # a hardware rig file's [camera] table
    hw_camera = make_camera(rig_cfg.camera_kind, "overhead", rig_cfg.camera)  # type: ignore[arg-type]
    # The calibration, not the rig file, says where each base is: it is what was measured.
    ur = ur_arms(rig_cfg, calibration.arm_bases)
    tracker = MarkerTracker(rig_cfg.tracker, calibration, rig_cfg.dlo_length)
    return Rig(ur, hw_camera, tracker, env, dry_run, echo), None, calibration


@dataclass
class RunReport:
    """What ``dlotk run`` produced."""

    out: Path
    episodes: list[RigEpisode]
    markdown: str
    summary: dict[str, Any]


def _latency(episodes: list[RigEpisode], frame_period: float) -> dict[str, Any]:
    times = np.concatenate([e.frame_times for e in episodes]) if episodes else np.zeros((0, 4))
    out: dict[str, Any] = {"frame_period_ms": round(frame_period * 1e3, 2), "frames": len(times)}
    if not len(times):
        return out
    names = ("capture", "track", "control", "send")
    for k, name in enumerate(names):
        col = times[:, k] * 1e3
        col = col[col > 0] if name == "control" else col
        if len(col):
            out[f"{name}_p50_ms"] = round(float(np.percentile(col, 50)), 3)
            out[f"{name}_p99_ms"] = round(float(np.percentile(col, 99)), 3)
    # The work of one frame (the camera's wait is not work): tracking + sending, plus the
    # controller on decision frames.
    work = (times[:, 1] + times[:, 2] + times[:, 3]) * 1e3
    out["work_p50_ms"] = round(float(np.percentile(work, 50)), 3)
    out["work_p99_ms"] = round(float(np.percentile(work, 99)), 3)
    out["work_p99_fraction_of_period"] = round(float(np.percentile(work, 99)) / (frame_period * 1e3), 3)
    return out


def run_rig(
    config: RigRunConfig, status: ProgressFn | None = None, echo: Callable[[str], Any] = print
) -> RunReport:
    """Run ``config`` (see :class:`RigRunConfig`); every target is one logged episode.

    With ``config.live`` the live view (:mod:`dlotk.viz.live`) opens once the inputs are
    checked, before any device is touched or anything written, and gets every frame and
    decision besides the episode files; it is closed at the end (the viewer stays open).

    Raises:
        DlotkError: Bad input (rig file, targets, policy, output folder), checked before any
            device is touched; a live view that cannot open.
    """
    rig_cfg = sim_twin_config(config.faults) if config.is_twin else load_rig_config(config.rig)
    env = rig_cfg.env()
    suite: EvalSuite = resolve_suite(config.target, env).subset(config.cases)
    spec = ControllerSpec(config.controller, config.policy, config.eps, config.stall_steps).resolved(
        suite.init
    )
    check_controller_file(spec, "--policy")
    claim_folder(config.out, "dlotk run", own="refuse")
    loop = replace(
        rig_cfg.loop,
        max_steps=config.max_steps,
        stop_on_success=config.stop_on_success,
        image_every=config.image_every,
    )
    controller = spec.build(env)
    # One decision before the arms are connected: torch's first call through a network takes
    # tens of milliseconds more than the rest, which would otherwise land on the first frame.
    first = suite.cases[0]
    controller.reset(first.goal)
    controller.act(make_observation(first.init_X, first.init_r, first.goal))
    rig, world, calibration = open_rig(rig_cfg, config.faults, config.dry_run, echo)
    from dlotk.viz.live import open_live  # rerun: loaded only once the view opens

    # Opened before anything is written, like the rig: a viewer that cannot be reached fails
    # the command with nothing left behind.
    live = open_live(
        config.live,
        config.live_url,
        config.live_any_host,
        camera=True,
        recording_name=config.command,
        echo=echo,
    )
    try:
        # Connected before anything is written: a camera or arm that cannot be reached fails the
        # command with nothing left behind, so the same --out works once the hardware is there.
        rig.connect()
        try:
            return _run_connected(
                config,
                rig_cfg,
                env,
                suite,
                spec,
                controller,
                rig,
                world,
                calibration,
                loop,
                status,
                echo,
                live,
            )
        finally:
            rig.disconnect()
    finally:
        if live is not None:
            live.close()


def _run_connected(
    config: RigRunConfig,
    rig_cfg: RigConfig,
    env: EnvConfig,
    suite: EvalSuite,
    spec: Any,
    controller: Any,
    rig: Rig,
    world: TwinWorld | None,
    calibration: Any,
    loop: LoopConfig,
    status: ProgressFn | None,
    echo: Callable[[str], Any],
    live: LiveView | None = None,
) -> RunReport:
    """The part of :func:`run_rig` that runs on a connected rig."""
    from dlotk.logs.dataset import Dataset  # pyarrow (and rerun below): loaded only when a run starts

    config.out.mkdir(parents=True, exist_ok=True)
    ds = Dataset.create(
        config.out / "episodes", meta={"created_by": "dlotk run", "rig": rig_cfg.name}, exist_ok=True
    )
    meta = {"command": config.command, **provenance()}
    record: dict[str, Any] = {
        "config": config.record(),
        "rig": rig_cfg.to_json(),
        "suite": {"name": suite.name, "init": suite.init, "cases": len(suite), "source": suite.source},
        "policy": str(spec.policy) if spec.policy else None,
        **meta,
    }
    (config.out / "run.json").write_text(json.dumps(record, indent=1, default=str) + "\n")
    episodes: list[RigEpisode] = []
    t_start = time.perf_counter()
    calib_json = calibration_bytes(calibration)
    rig_json = json.dumps(rig_cfg.to_json(), indent=1, default=str).encode()
    for case, eid in zip(suite.cases, ds.allocate_ids(len(suite)), strict=True):
        ep_meta = {
            **meta,
            "controller": spec.name,
            "policy": str(spec.policy) if spec.policy else None,
            "case_id": case.case_id,
            "tags": list(case.tags),
            "rig": rig_cfg.name,
            "twin": world is not None,
            "dry_run": config.dry_run,
            "env": env.to_dict(),
        }
        writer = ds.writer(eid, ep_meta, visuals=True)
        writer.attach(schema.CALIBRATION_ATTACHMENT, "application/json", calib_json)
        writer.attach("rig.json", "application/json", rig_json)
        shown = None
        if live is not None:
            corners = [[(a.box.x[0], a.box.y[0]), (a.box.x[1], a.box.y[1])] for a in rig_cfg.arms]
            bounds = [case.goal, np.asarray(corners)] + ([case.init_X] if world is not None else [])
            shown = live.episode(eid, bounds)
        episodes.append(
            run_episode(rig, controller, case, env, loop, writer, world, status, spec.name, shown)
        )
        stop = episodes[-1].end_reason in ("safety_stop", "hardware_error")
        if stop and world is None:
            # On hardware a safety stop ends the run: the next target would set the arms
            # moving again before anyone has looked at why they stopped. (The twin resets
            # the scene for every case, so its run goes on.)
            echo(f"{case.case_id}: {episodes[-1].message}; the run stops here (arms stopped)")
            break
    wall = time.perf_counter() - t_start
    results = [e.result for e in episodes]
    # The rig's drivers apply the safety layer to every command: the toolkit's protocol, or
    # its shield with another stall handover.
    protocol = protocol_label(True, config.stall_steps)
    groups: list[tuple[str, str, float, str, list[CaseResult], float]] = [
        (suite.name, f"{spec.name} on {rig_cfg.name} (tracked)", 1.0, protocol, results, wall)
    ]
    if world is not None:
        truth = [
            replace(twin_result(e), controller=f"{spec.name} on {rig_cfg.name} (true shape)")
            for e in episodes
        ]
        groups.append((suite.name, truth[0].controller, 1.0, protocol, truth, wall))
    rows = table_rows(groups)
    md, _ = write_tables(rows, config.out)
    with (config.out / "results.jsonl").open("w") as jl:
        for e in episodes:
            line = {**e.result.to_json(), "end_reason": e.end_reason, "message": e.message}
            if len(e.true_errors):
                line["true_min_error_mm"] = round(float(np.min(e.true_errors)) * 1e3, 3)
                line["tracking_rms_mm"] = round(float(np.sqrt(np.mean(e.tracking_rms**2))) * 1e3, 3)
            jl.write(json.dumps(line) + "\n")
    summary: dict[str, Any] = {
        "targets": len(episodes),
        "successes": sum(e.result.success for e in episodes),
        "ends": {
            r: sum(e.end_reason == r for e in episodes) for r in sorted({e.end_reason for e in episodes})
        },
        "wall_s": round(wall, 1),
        "latency": _latency(episodes, loop.frame_period),
    }
    if world is not None:
        rms = np.concatenate([e.tracking_rms for e in episodes])
        summary["tracking_rms_mm"] = round(float(np.sqrt(np.mean(rms**2))) * 1e3, 3) if len(rms) else None
        summary["tracking_max_mm"] = round(float(np.max(rms)) * 1e3, 3) if len(rms) else None
        summary["true_successes"] = sum(twin_result(e).success for e in episodes)
    record["summary"] = summary
    (config.out / "run.json").write_text(json.dumps(record, indent=1, default=str) + "\n")
    if config.plots:
        for e in episodes:
            per = [e.result] + (
                [replace(twin_result(e), controller="true shape")] if world is not None else []
            )
            plot_case(e.result.case_id, per, config.out / "curves" / f"{e.result.case_id}.png", config.eps)
    if config.replay:
        from dlotk.viz.replay import episodes_to_recording

        logged = Dataset.open(ds.root)
        episodes_to_recording(
            [logged.read(i) for i in logged.episode_ids()],
            out=config.out / "replay.rrd",
            recording_name=config.command,
        )
    return RunReport(config.out, episodes, md.read_text(), summary)
