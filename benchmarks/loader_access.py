"""Loader random access (issue 28): rows/s of ``ReleaseReader[i]`` (NumPy) and of the PyTorch
dataset, and the per-call time of ``by_index`` and ``get(episode, frame)``, on a real release
(the robosuite demo's) and on a 1M-row synthetic one, against the ``np.load`` baseline in the
same run (the whole shard loaded per row, as ``pipeline.py`` measures it; at 1M rows also the
floor of plain NumPy: one memory-mapped row per branch, standardized).

    python benchmarks/loader_access.py                       # runs the robosuite demo first (minutes)
    python benchmarks/loader_access.py --release out/demo/releases/robosuite-demo/1 --rows 1000000 10000000
    python benchmarks/loader_access.py --release R --baseline-src /tmp/main-checkout   # also the code of another checkout, same releases

The synthetic release has the real target widths in sparse shards (``fake_release.py``): it
measures the reader's per-row cost, not the disk. One process, one core: rows are read one
at a time, as a DataLoader worker does; rates are per CPU second of that process (a shared
machine stretches wall time) and setup is wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def measure(release: Path, n_rows: int, baseline_rows: int) -> dict:
    import numpy as np

    from focal_prep.release import ReleaseReader
    from focal_prep.release.reader import torch_dataset

    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    reader = ReleaseReader(release)
    reader[0]  # the per-process setup (tables, arrays) is paid once, not per row
    setup = time.perf_counter() - t0
    n = len(reader)
    idx = rng.integers(0, n, n_rows)

    def rate(fn, ids) -> float:  # per CPU second of this process: one core's rate, whatever else the machine runs
        t = time.process_time()
        for i in ids:
            fn(int(i))
        return len(ids) / (time.process_time() - t)

    cold = rate(reader.__getitem__, idx)  # first touch of each row's pages (the page cache fills)
    np_rate = rate(reader.__getitem__, idx)
    tds = torch_dataset(release)
    tds[0]
    torch_rate = rate(tds.__getitem__, idx)
    batch_rate = None
    if hasattr(reader, "batch"):  # batches of 256 random rows in one read (a DataLoader's __getitems__, numpy_batches)
        batches = idx[: len(idx) // 256 * 256].reshape(-1, 256)
        t = time.process_time()
        for b in batches:
            reader.batch(b)
        batch_rate = batches.size / (time.process_time() - t)
    keys = [reader[int(i)] for i in idx[:200]]
    calls = min(len(keys), 200 if n < 2_000_000 else 40)
    t = time.process_time()
    for r in keys[:calls]:
        reader.by_index(r["index"])
    by_index_us = (time.process_time() - t) / calls * 1e6
    t = time.process_time()
    for r in keys[:calls]:
        reader.get(r["episode_index"], r["frame_index"])
    get_us = (time.process_time() - t) / calls * 1e6
    man = reader.manifest
    shards = {(s["branch"], s["scope"]): s for s in man["shards"] if s["scope"] == "subtask" and s["row_start"] == 0}  # the first shard
    mean = {b: reader.stats[f"{b}|subtask|mean"] for b in ("geometry", "motion")}
    std = {b: reader.stats[f"{b}|subtask|std"] for b in ("geometry", "motion")}
    # baseline as pipeline.py has it: np.load of the whole (first) shard per row
    first = release / shards[("geometry", "subtask")]["path"]
    rows0 = shards[("geometry", "subtask")]["row_stop"]  # its row count (it starts at row 0)
    t = time.process_time()
    for i in rng.integers(0, rows0, baseline_rows):
        np.load(first)[int(i)]
    naive = baseline_rows / (time.process_time() - t)
    # plain NumPy floor: memory maps opened once, one row per branch, standardized
    mms = {b: [(s["row_start"], s["row_stop"], np.load(release / s["path"], mmap_mode="r")) for s in man["shards"] if s["branch"] == b and s["scope"] == "subtask"]
           for b in ("geometry", "motion")}

    def floor_row(i: int) -> None:
        for b, parts in mms.items():
            for a, z, mm in parts:
                if a <= i < z:
                    ((mm[i - a] - mean[b]) / std[b]).astype(np.float32)
                    break

    floor = rate(floor_row, idx)
    return {"rows": n, "setup_s": setup, "cold_rows_s": cold, "numpy_rows_s": np_rate, "batch_rows_s": batch_rate, "torch_rows_s": torch_rate, "by_index_us": by_index_us, "get_us": get_us,
            "np_load_rows_s": naive, "memmap_floor_rows_s": floor}


def run_child(src: Path, release: Path, n_rows: int, baseline_rows: int) -> dict:
    env = {**os.environ, "PYTHONPATH": str(src), "HF_HUB_OFFLINE": "1"}
    out = subprocess.run([sys.executable, __file__, "--measure", str(release), str(n_rows), str(baseline_rows)], env=env, capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"measurement with {src} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def demo_release(tmp: Path) -> Path:
    sys.path.insert(0, str(ROOT))
    import yaml

    from focal_prep.config import load_run_config
    from focal_prep.engine import build_plan, run_plan

    raw = yaml.safe_load((ROOT / "manifests/demo/robosuite.yaml").read_text())
    raw["output_root"] = str(tmp / "out")
    cfg_path = ROOT / "manifests/demo" / f".bench-{os.getpid()}.yaml"
    cfg_path.write_text(yaml.safe_dump(raw))
    try:
        cfg = load_run_config(cfg_path)
        rep = run_plan(build_plan(cfg), progress=False)
        assert rep.ok, rep.describe()
        return cfg.path(cfg.output_root) / "releases" / cfg.stages.release.name / cfg.stages.release.version
    finally:
        cfg_path.unlink(missing_ok=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--release", type=Path, help="a release to read (default: run the robosuite demo)")
    ap.add_argument("--rows", type=int, nargs="*", default=[1_000_000], help="rows of the synthetic releases (none: only the demo)")
    ap.add_argument("--baseline-src", type=Path, help="also measure the focal_prep of this checkout, on the same releases")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    releases = {"demo": a.release or demo_release(tmp)}
    for rows in a.rows:
        sys.path.insert(0, str(ROOT))
        from fake_release import reader_release  # noqa: E402

        t = time.perf_counter()
        releases[f"{rows // 1000}k rows"] = reader_release(tmp / f"synthetic{rows}", rows // 300, 300)
        print(f"synthetic release: {rows // 300} episodes x 300 frames, written in {time.perf_counter() - t:.1f} s")
    srcs = {"this": ROOT} | ({"baseline": a.baseline_src} if a.baseline_src else {})
    print("rates per CPU second of one process; 'cold': the first read of each row (its pages enter the page cache), then warm rows")
    print(f"{'release':>12} {'code':>9} {'rows':>9} {'setup s':>8} {'cold r/s':>9} {'numpy r/s':>10} {'batch r/s':>10} {'torch r/s':>10} {'by_index us':>12} {'get us':>8} "
          f"{'np.load r/s':>12} {'memmap r/s':>11} {'numpy/np.load':>14}")
    for name, rel in releases.items():
        for code, src in srcs.items():
            r = run_child(src, rel, 4000 if name == "demo" else 20000, 200 if name == "demo" else 10)
            print(f"{name:>12} {code:>9} {r['rows']:>9} {r['setup_s']:>8.2f} {r['cold_rows_s']:>9.0f} {r['numpy_rows_s']:>10.0f} {r['batch_rows_s'] or 0:>10.0f} {r['torch_rows_s']:>10.0f} {r['by_index_us']:>12.1f} "
                  f"{r['get_us']:>8.1f} {r['np_load_rows_s']:>12.1f} {r['memmap_floor_rows_s']:>11.0f} {r['numpy_rows_s'] / r['np_load_rows_s']:>13.1f}x")
    subprocess.run(["rm", "-rf", str(tmp)])


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--measure":
        print(json.dumps(measure(Path(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]))))
    else:
        main()
