"""MCAP conversion: throughput for a 60 s, 10 Hz, 640x480 recording with 100 Hz joint states,
and alignment error on a synthetic recording with known clock offsets and jitter."""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from focal_prep.config import load_mcap_config  # noqa: E402
from focal_prep.convert.mcap import align_recording, convert_mcap  # noqa: E402
from tests.mcap_writers import FINGER, JOINTS, q, write_ros2  # noqa: E402


def main() -> None:
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        t0 = time.perf_counter()
        rec = write_ros2(d / "rec" / "ep.mcap", duration=60.0, size=(640, 480), latency=0.035, jitter=0.005)
        print(f"wrote a 60 s recording (600 JPEG frames 640x480 + 6,000 joint states, {rec.stat().st_size / 1e6:.1f} MB) in {time.perf_counter() - t0:.1f} s")
        cfg_path = d / "convert.yaml"
        cfg_path.write_text(yaml.safe_dump({
            "recordings": str(rec.parent), "output": str(d / "lerobot"), "fps": 10, "task": "t",
            "cameras": {"image": {"topic": "/camera/image/compressed", "info_topic": "/camera/camera_info"}},
            "state": {"topic": "/joint_states", "joints": JOINTS}, "gripper": {"topic": "/joint_states", "joints": [FINGER]},
        }))
        cfg = load_mcap_config(cfg_path)
        t0 = time.perf_counter()
        res = align_recording(rec, cfg)
        t_align = time.perf_counter() - t0
        n = len(res["arrays"]["state"])
        t0 = time.perf_counter()
        convert_mcap(cfg)
        t_total = time.perf_counter() - t0
        print(f"read + decode + align: {t_align:.2f} s ({n / t_align:.0f} frames/s); full conversion incl. LeRobot video encode: {t_total:.2f} s ({n / t_total:.0f} frames/s)")

        print("alignment error vs the joint state at each frame's true acquisition time (cameras arrive 35 ms after acquisition,")
        print("joints at 100 Hz arrive 2 ms late; jitter on camera acquisition times):")
        for jitter in (0.0, 0.005, 0.02):
            rec = write_ros2(d / f"j{jitter}" / "ep.mcap", duration=20.0, latency=0.035, jitter=jitter, seed=1)
            for clock in ("header", "log"):
                c = cfg.model_copy(update={"clock": clock, "max_staleness_s": 0.06})
                r = align_recording(rec, c)
                grid = r["report"]["grid_t0"] + r["arrays"]["grid_time"]
                truth = q(grid - (0.035 if clock == "log" else 0.0))  # log time = stamp + latency
                err = np.abs(r["arrays"]["state"][:, :7] - truth)
                cam = r["report"]["camera_time_error_s"]["image"]
                print(f"  jitter {jitter * 1e3:4.0f} ms, clock {clock:6s}: state |err| mean {err.mean():.2e} max {err.max():.2e} rad; "
                      f"camera |t_frame - t_grid| mean {cam['mean'] * 1e3:.2f} ms max {cam['max'] * 1e3:.2f} ms; "
                      f"kept {r['report']['alignment']['kept']}/{r['report']['alignment']['grid_frames']}")


if __name__ == "__main__":
    main()
