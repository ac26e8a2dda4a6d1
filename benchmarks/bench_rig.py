"""The rig loop's latency budget on the twin: capture, tracking, controller and command per frame.

Run: ``MUJOCO_GL=egl python benchmarks/bench_rig.py [--cases 3] [--suite straight] [--max-steps 60]``.

It runs ``dlotk run --rig sim-twin`` (the two-stage controller with the shipped policy, the
real tracker on 640x480 frames rendered by MuJoCo in software OpenGL) on the first ``--cases``
cases of a shipped suite and reports, per camera frame, p50 and p99 of:

* ``capture``: waiting for the frame. In the twin this is the simulation of one frame
  period plus the render, work a real camera does on its own hardware, so it is reported but
  kept out of the loop's budget;
* ``track``: the tracker on the frame;
* ``control``: the controller's decision, on the frames that make one (every 6th);
* ``send``: the safety layer and the two arms' commands (simulated arms: the limits only);
* ``work``: track + control + send of each frame, against the 33.3 ms of a 30 Hz camera.

Nothing is compared against a baseline, so nothing here is a speed-up claim, and the bound is
the camera, not the CPU: ``work_p99_fraction_of_period`` is the loop's share of the frame period
(its ceiling is 1); the tracker's and the controller's own ceilings are in ``bench_tracker.py``
and ``bench_control.py``. The CPU model and features are printed with it. One thread for
torch and OpenCV, as on a rig PC running the loop beside the camera driver. The last line is
a JSON object with ``work_p99_ms``, ``work_p99_fraction_of_period``, ``track_p99_ms`` and
``control_p99_ms``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

from ceilings import machine


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases", type=int, default=3, help="cases of the suite")
    p.add_argument("--suite", default="straight", help="straight or diverse")
    p.add_argument("--max-steps", type=int, default=60, help="decisions per case")
    args = p.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("LP_NUM_THREADS", "1")
    import cv2
    import torch

    from dlotk.hw.session import RigRunConfig, run_rig

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = RigRunConfig(
            out=Path(tmp) / "run",
            target=args.suite,
            cases=args.cases,
            max_steps=args.max_steps,
            image_every=6,
            plots=False,
            replay=False,
            command="benchmarks/bench_rig.py",
        )
        report = run_rig(cfg, echo=lambda m: None)
    lat = report.summary["latency"]
    for k in ("capture", "track", "control", "send", "work"):
        if f"{k}_p50_ms" in lat:
            print(f"{k:>8}: p50 {lat[k + '_p50_ms']:8.3f} ms   p99 {lat[k + '_p99_ms']:8.3f} ms")
    print(
        f"frames {lat['frames']}, targets reached {report.summary['successes']}/{report.summary['targets']}, "
        f"tracking RMS {report.summary.get('tracking_rms_mm')} mm"
    )
    print(
        json.dumps(
            {
                "bench": "rig",
                "suite": args.suite,
                "cases": args.cases,
                "frames": lat["frames"],
                "frame_period_ms": lat["frame_period_ms"],
                "capture_p50_ms": lat.get("capture_p50_ms"),
                "capture_p99_ms": lat.get("capture_p99_ms"),
                "track_p50_ms": lat.get("track_p50_ms"),
                "track_p99_ms": lat.get("track_p99_ms"),
                "control_p50_ms": lat.get("control_p50_ms"),
                "control_p99_ms": lat.get("control_p99_ms"),
                "send_p99_ms": lat.get("send_p99_ms"),
                "work_p50_ms": lat.get("work_p50_ms"),
                "work_p99_ms": lat.get("work_p99_ms"),
                "work_p99_fraction_of_period": lat.get("work_p99_fraction_of_period"),
                "tracking_rms_mm": report.summary.get("tracking_rms_mm"),
                "successes": report.summary["successes"],
                "threads": 1,
                **machine(),
            }
        )
    )


if __name__ == "__main__":
    main()
