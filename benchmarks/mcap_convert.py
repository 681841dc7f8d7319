"""Recording conversion: throughput for one 60 s, 10 Hz, 640x480 recording with 100 Hz joint
states written as MCAP, ROS 1 bag and rosbag2 sqlite (ratios against MCAP, same run); state
error at the frames' acquisition stamps vs at the ideal grid times under camera jitter; frames
kept at the end of a 20 s recording with jitter around its last frame.

    python benchmarks/mcap_convert.py [--no-encode]
    python benchmarks/mcap_convert.py --memory [30 150 300] [--baseline-src DIR] [--vcodec h264]

``--memory``: peak RSS of ``focal-prep convert`` (one fresh process per recording, the whole
conversion: read, align, encode with lerobot) for ROS 1 bags written with rosbags of one
640x480 JPEG camera at 10 Hz + 100 Hz joint states, of the given durations (s); with
``--baseline-src`` also with another checkout's code on the same recordings.

Ground truth: joint j at true time t is sin(0.7 t + j) (up to 0.7 rad/s), sampled at 100 Hz.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

if not __import__("os").environ.get("PYTHONPATH"):  # a child measuring another checkout gets it through PYTHONPATH
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from focal_prep.config import load_mcap_config  # noqa: E402
from focal_prep.convert.mcap import align_recording, convert_mcap  # noqa: E402
from tests.bag_writers import write_ros1, write_rosbag2_sqlite  # noqa: E402
from tests.mcap_writers import FINGER, JOINTS, q, write_ros2  # noqa: E402


def _size(p: Path) -> float:
    return (sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else p.stat().st_size) / 1e6


def _cfg(d: Path, rec: Path, out: Path, **over):
    p = d / f"convert-{out.name}.yaml"
    p.write_text(yaml.safe_dump({
        "recordings": str(rec), "output": str(out), "fps": 10, "task": "t",
        "cameras": {"image": {"topic": "/camera/image/compressed", "info_topic": "/camera/camera_info"}},
        "state": {"topic": "/joint_states", "joints": JOINTS}, "gripper": {"topic": "/joint_states", "joints": [FINGER]},
    } | over))
    return load_mcap_config(p)


def throughput(d: Path, encode: bool) -> None:
    kw = {"duration": 60.0, "size": (640, 480), "latency": 0.035, "jitter": 0.005}
    writers = {"MCAP": (write_ros2, "ep.mcap"), "ROS 1 bag": (write_ros1, "ep.bag"), "rosbag2 sqlite": (write_rosbag2_sqlite, "ep_sqlite")}
    print("throughput, one 60 s recording (600 JPEG frames 640x480 + 6,000 joint states), same messages in each format")
    print("(best of 2 for read + decode + align; lerobot imported and the encoder warmed up on a 1 s recording first):")
    if encode:  # warm-up: lerobot's import and first dataset creation are not the format's cost
        warm = write_ros2(d / "warm" / "w.mcap", duration=1.0, size=(640, 480))
        convert_mcap(_cfg(d, warm, d / "out_warm"))
    base_align = base_total = None
    for name, (write, fname) in writers.items():
        rec = write(d / name.replace(" ", "_") / fname, **kw)
        cfg = _cfg(d, rec, d / f"out_{fname}")
        t_align = np.inf
        for _ in range(2):
            t0 = time.perf_counter()
            res = align_recording(rec, cfg)
            t_align = min(t_align, time.perf_counter() - t0)
        n = len(res["arrays"]["state"])
        line = f"  {name:15s} {_size(rec):5.1f} MB: read + decode + align {t_align:5.2f} s = {n / t_align:5.0f} frames/s"
        base_align = base_align or t_align
        line += f" (x{base_align / t_align:.2f} of MCAP)"
        if encode:
            t0 = time.perf_counter()
            convert_mcap(cfg)
            t_total = time.perf_counter() - t0
            base_total = base_total or t_total
            line += f"; full conversion incl. LeRobot video encode {t_total:5.1f} s = {n / t_total:4.0f} frames/s (x{base_total / t_total:.2f})"
        print(line + f"; kept {n} frames", flush=True)


def stamp_error(d: Path) -> None:
    print("state error vs the truth at each kept frame's acquisition time (header clock; cameras arrive 35 ms late, joints 2 ms;")
    print("uniform jitter +-J on camera acquisition), 20 s recording; 'grid' = sampling the state at t0 + i/fps instead:")
    for jitter in (0.0, 0.001, 0.005):
        rec = write_ros2(d / f"j{jitter}" / "ep.mcap", duration=20.0, latency=0.035, jitter=jitter, seed=1)
        r = align_recording(rec, _cfg(d, rec, d / "unused", max_staleness_s=0.06))
        a, rep = r["arrays"], r["report"]
        truth = q(a["acquisition_time"])
        err_stamp = np.abs(a["state"][:, :7] - truth)
        grid = rep["grid_t0"] + a["grid_time"]
        err_grid = np.abs(q(grid) - truth)  # what sampling at the grid time would give (exact state at the wrong instant)
        print(f"  jitter {jitter * 1e3:3.0f} ms: stamp-time |err| mean {err_stamp.mean():.2e} max {err_stamp.max():.2e} rad; "
              f"grid-time |err| mean {err_grid.mean():.2e} max {err_grid.max():.2e} rad; "
              f"report: acquisition - grid max {rep['acquisition_minus_grid_s']['max'] * 1e3:.2f} ms, "
              f"state grid-vs-stamp max {rep['state_grid_vs_stamp']['max']:.2e}; kept {rep['alignment']['kept']}/{rep['alignment']['grid_frames']}")


def grid_end(d: Path) -> None:
    print("frames kept, 200 frames over 20 s at 10 Hz, 1 ms jitter, first/last frame offset (ms):")
    for first, last in ((0.0, 0.0), (2.0, -2.0), (-2.0, 2.0), (4.0, -4.0), (0.0, -4.5)):
        rec = write_ros2(d / f"end{first}_{last}" / "ep.mcap", duration=20.0, size=(32, 24), jitter=0.001,
                         frame_offsets={0: first / 1e3, -1: last / 1e3}, seed=2)
        r = align_recording(rec, _cfg(d, rec, d / "unused", max_staleness_s=0.03))
        span = r["arrays"]["acquisition_time"][-1] - r["arrays"]["acquisition_time"][0]
        print(f"  {first:+4.1f} / {last:+4.1f}: kept {r['report']['alignment']['kept']} (grid {r['report']['alignment']['grid_frames']}); "
              f"the old floor((last - first) * fps + 1e-6) + 1 rule: {int(np.floor(span * 10 + 1e-6)) + 1}")


def memory(d: Path, durations: list[float], baseline: Path | None, vcodec: str) -> None:
    import json
    import os
    import subprocess

    from tests.bag_writers import write_ros1

    print(f"peak RSS of one `focal-prep convert` process (ROS 1 bag written with rosbags: 640x480 JPEG at 10 Hz + 100 Hz joint states; vcodec {vcodec}):")
    print(f"{'recording':>10} {'frames':>7} {'bag MB':>7} {'code':>9} {'peak RSS MB':>12} {'seconds':>8}")
    srcs = {"this": Path(__file__).resolve().parents[1]} | ({"baseline": baseline} if baseline else {})
    for dur in durations:
        rec = write_ros1(d / f"mem{dur:g}" / "ep.bag", duration=dur, size=(640, 480), latency=0.035, jitter=0.005)
        for code, src in srcs.items():
            out = d / f"mem{dur:g}-{code}"
            cfg = d / f"mem{dur:g}-{code}.yaml"
            cfg.write_text(yaml.safe_dump({
                "recordings": str(rec), "output": str(out), "fps": 10, "task": "t", "vcodec": vcodec,
                "cameras": {"image": {"topic": "/camera/image/compressed", "info_topic": "/camera/camera_info"}},
                "state": {"topic": "/joint_states", "joints": JOINTS}, "gripper": {"topic": "/joint_states", "joints": [FINGER]}}))
            r = subprocess.run([sys.executable, __file__, "--convert-child", str(cfg)], capture_output=True, text=True,
                               env={**os.environ, "PYTHONPATH": str(src), "HF_HUB_OFFLINE": "1"})
            if r.returncode:
                print(f"{dur:>9g}s conversion with {code} failed: {r.stderr[-2000:]}")
                continue
            m = json.loads(r.stdout.strip().splitlines()[-1])
            print(f"{dur:>9g}s {m['frames']:>7} {_size(rec):>7.1f} {code:>9} {m['peak_rss_mb']:>12.0f} {m['seconds']:>8.1f}", flush=True)
            subprocess.run(["rm", "-rf", str(out), str(out) + ".aligned"])


def convert_child(cfg_path: str) -> None:
    import json
    import resource

    t0 = time.perf_counter()
    cfg = load_mcap_config(cfg_path)
    res = convert_mcap(cfg)
    assert res["episodes"] == 1, res
    frames = res["recordings"][0]["report"]["alignment"]["kept"]
    print(json.dumps({"frames": frames, "seconds": time.perf_counter() - t0, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--no-encode", action="store_true", help="skip the full conversion (LeRobot video encode)")
    ap.add_argument("--memory", nargs="*", type=float, help="peak RSS of conversions of recordings of these durations (s)")
    ap.add_argument("--baseline-src", type=Path, help="--memory: also with the focal_prep of this checkout")
    ap.add_argument("--vcodec", default="libsvtav1")
    args = ap.parse_args()
    if args.memory is not None:
        with tempfile.TemporaryDirectory() as d:
            memory(Path(d), args.memory or [30, 150, 300], args.baseline_src, args.vcodec)
        return
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        stamp_error(d)
        grid_end(d)
        throughput(d, encode=not args.no_encode)


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--convert-child":
        convert_child(sys.argv[2])
    else:
        main()
