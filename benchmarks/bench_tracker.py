"""The perception chain on the twin: render and tracking latency per 640x480 frame, and accuracy.

Run: ``MUJOCO_GL=egl python benchmarks/bench_tracker.py [--cases 8] [--frames 5] [--rounds 5]``.

Frames: the first ``--cases`` cases of the shipped diverse suite, each from its initial state
and then ``--frames - 1`` random gripper moves (a quarter of the step bounds), rendered by
:class:`~dlotk.hw.sim_camera.SimCamera` (``read()``: the state copy, kinematics, MuJoCo's
offscreen render and the copy to BGR; software OpenGL on a machine without a GPU). The frames
are kept and the tracker then runs over them ``--rounds`` times, each case in order from a
fresh tracker, as the rig's loop would (``track(frame, ends)`` with the grippers' grasp
points), so every per-frame time is one real call. OpenCV and Mesa's llvmpipe get one thread
(``--threads``), as on a rig beside the control loop.

Accuracy: every tracked marker against the simulator's keypoint, over all frames (RMS and max,
mm); a frame with a marker missing or swapped would show as an error of 40 mm.

The tracker labels connected components only in the bounding box of the marker pixels; the
baseline for that choice, labelling the whole frame, is timed on the same masks in the same
run (``label_full_ms`` against ``label_crop_ms``). The last line printed is a JSON object with
``track_p50_ms``, ``track_p99_ms``, ``render_p50_ms``, ``render_p99_ms`` and ``rms_mm``.

Its ceiling (:mod:`ceilings`), in the same run: the one pass over every pixel that any colour
tracker makes, OpenCV's BGR to HSV conversion and the marker colour test (``inRange``) on the
same frames and thread count; ``efficiency`` is that pass's median time over the tracker's, so
it says how much of a frame's time goes to anything else (labelling, ordering, fitting). The
CPU model and features are printed with it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

from ceilings import efficiency, machine


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases", type=int, default=8, help="cases of the diverse suite")
    p.add_argument("--frames", type=int, default=5, help="frames per case")
    p.add_argument("--rounds", type=int, default=5, help="passes of the tracker over the frames")
    p.add_argument("--threads", type=int, default=1, help="OpenCV and llvmpipe threads")
    p.add_argument("--noise", type=float, default=0.0, help="camera noise std (grey levels)")
    args = p.parse_args()
    # Before OpenGL and OpenCV load: Mesa's software rasteriser reads its thread count once.
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ["LP_NUM_THREADS"] = str(args.threads)

    import cv2
    import mujoco
    import numpy as np

    from dlotk.eval.suites import resolve_suite
    from dlotk.hw.sim_camera import SimCamera, SimCameraConfig
    from dlotk.hw.tracker import MarkerTracker, TrackerConfig
    from dlotk.sim.config import EnvConfig
    from dlotk.sim.env import DLOShapeEnv

    cv2.setNumThreads(args.threads)
    env = DLOShapeEnv(EnvConfig(terminate_on_success=False, max_steps=10**6))
    data = mujoco.MjData(env.sim.model)

    def state() -> mujoco.MjData:
        env.sim.load(0, data)
        return data

    camera = SimCamera(env.sim.model, state, SimCameraConfig(noise_std=args.noise))
    rng = np.random.default_rng(0)
    cases = []  # per case: [(frame, ends, true X)]
    render_s: list[float] = []
    with camera:
        camera.read()  # the first render compiles shaders and fills caches
        for case in resolve_suite("diverse").cases[: args.cases]:
            env.reset(seed=0, options={"state": (case.init_X, case.init_r)})
            frames = []
            for k in range(args.frames):
                t0 = time.perf_counter()
                frame = camera.read()
                render_s.append(time.perf_counter() - t0)
                frames.append((frame, env.r[:, :2].copy(), env.X.copy()))
                if k < args.frames - 1:
                    env.step(rng.uniform(-0.25, 0.25, 6) * env.config.step_bounds().reshape(-1))
            cases.append(frames)
        calibration = camera.calibration()
    length = env.config.material.length

    track_s: list[float] = []
    errors = []
    n_lost = 0
    for r in range(args.rounds):
        for frames in cases:
            tracker = MarkerTracker(TrackerConfig(), calibration, length)
            for frame, ends, X in frames:
                t0 = time.perf_counter()
                result = tracker.track(frame, ends)
                track_s.append(time.perf_counter() - t0)
                if r == 0:
                    errors.append(np.linalg.norm(result.X - X, axis=1))
                    n_lost += int(result.lost)

    # The labelling baseline on the same masks: whole frame against the marker pixels' box.
    tracker = MarkerTracker(TrackerConfig(), calibration, length)
    cfg = tracker.config
    pixel_s: list[float] = []
    for _ in range(args.rounds):
        masks = []
        for frames in cases:
            for frame, _, _ in frames:
                t0 = time.perf_counter()
                hsv = cv2.cvtColor(frame.image, cv2.COLOR_BGR2HSV)
                mask = cv2.inRange(
                    hsv, np.array(cfg.hsv_ranges[0][0], np.uint8), np.array(cfg.hsv_ranges[0][1], np.uint8)
                )
                for lo, hi in cfg.hsv_ranges[1:]:
                    mask = cv2.bitwise_or(
                        mask, cv2.inRange(hsv, np.array(lo, np.uint8), np.array(hi, np.uint8))
                    )
                pixel_s.append(time.perf_counter() - t0)
                masks.append(mask)
    full_s, crop_s = [], []
    for _ in range(args.rounds):
        for mask in masks:
            t0 = time.perf_counter()
            cv2.connectedComponentsWithStats(mask, connectivity=8)
            t1 = time.perf_counter()
            x0, y0, w, h = cv2.boundingRect(mask)
            cv2.connectedComponentsWithStats(mask[y0 : y0 + h, x0 : x0 + w], connectivity=8)
            t2 = time.perf_counter()
            full_s.append(t1 - t0)
            crop_s.append(t2 - t1)

    err_mm = np.concatenate(errors) * 1e3

    def ms(xs: list[float], q: float) -> float:
        return round(float(np.percentile(xs, q)) * 1e3, 3)

    summary = {
        "track_p50_ms": ms(track_s, 50),
        "track_p99_ms": ms(track_s, 99),
        "render_p50_ms": ms(render_s, 50),
        "render_p99_ms": ms(render_s, 99),
        "rms_mm": round(float(np.sqrt(np.mean(err_mm**2))), 4),
        "max_err_mm": round(float(err_mm.max()), 4),
        "lost_frames": n_lost,
        "label_full_ms": ms(full_s, 50),
        "label_crop_ms": ms(crop_s, 50),
        "pixel_pass_p50_ms": ms(pixel_s, 50),
        "efficiency": efficiency(float(np.median(pixel_s)), float(np.median(track_s))),
        "frames": len(render_s),
        "track_calls": len(track_s),
        "noise_std": args.noise,
        "threads": args.threads,
        "size": [camera.config.width, camera.config.height],
        "machine": f"{platform.machine()} x{os.cpu_count()}",
        "load_avg_1min": round(os.getloadavg()[0], 2),
        "mujoco": mujoco.__version__,
        "opencv": cv2.__version__,
        **machine(),
    }
    print(
        f"{len(render_s)} frames: render p50 {summary['render_p50_ms']} ms, track p50 {summary['track_p50_ms']} / "
        f"p99 {summary['track_p99_ms']} ms, RMS {summary['rms_mm']} mm (max {summary['max_err_mm']} mm), "
        f"labelling whole frame {summary['label_full_ms']} ms vs marker box {summary['label_crop_ms']} ms"
    )
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
