"""Geometry and motion of the robosuite demo: one stage after the other (the old stage
barrier, emulated by two runs) versus one streamed run (both stages' units in flight at
once, each starting when its masks are done), both with ``LocalProcessExecutor(2)``.

Runs ingest/annotate/masks once, then for each mode deletes the geometry and motion caches
and recomputes them. Prints wall times, their ratio, how busy the workers were (unit
seconds / (wall x workers)) and the largest number of units of different stages seen
running at the same moment. Both modes must give the same bytes (checked).

    python benchmarks/stage_overlap.py [--episodes 0-3] [--workers 2]
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import yaml  # noqa: E402

from focal_prep.cli import parse_episodes  # noqa: E402
from focal_prep.config import load_run_config  # noqa: E402
from focal_prep.engine import build_plan, run_plan  # noqa: E402
from focal_prep.engine.executors import LocalProcessExecutor  # noqa: E402

TEACHERS = ("geometry", "motion")


def digest(out: Path) -> str:
    h = hashlib.sha256()
    for stage in TEACHERS:
        for p in sorted((out / "cache" / stage).rglob("*")):
            if p.is_file() and p.name != "record.json":
                h.update(str(p.relative_to(out)).encode())
                h.update(p.read_bytes())
    return h.hexdigest()


def run(cfg, out: Path, episodes, workers: int, streamed: bool):
    for stage in TEACHERS:
        shutil.rmtree(out / "cache" / stage, ignore_errors=True)
    results = []
    t0 = time.perf_counter()
    if streamed:
        plans = [lambda: build_plan(cfg, until="motion", episodes=episodes)]
    else:  # two runs, each planned when it starts
        plans = [lambda s=s: build_plan(cfg, stage=s, episodes=episodes) for s in TEACHERS]
    for make_plan in plans:
        report = run_plan(make_plan(), LocalProcessExecutor(workers), progress=False)
        assert report.ok, report.describe()
        results += [r for r in report.results if r.stage in TEACHERS]
    wall = time.perf_counter() - t0
    spans = [(r.worker["started"], r.worker["started"] + r.seconds, r.stage) for r in results]
    both = max(sum(1 for s, e, st in spans if s <= t < e and st != stage) for t, _, stage in spans) if spans else 0
    busy = sum(r.seconds for r in results) / (wall * workers)
    return wall, busy, both, len(results)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", default=None, help="e.g. 0-3 (default: all)")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    episodes = parse_episodes(args.episodes)
    tmp = Path(tempfile.mkdtemp())
    raw = yaml.safe_load((ROOT / "manifests/demo/robosuite.yaml").read_text())
    raw["output_root"] = str(tmp / "out")
    cfg_path = ROOT / "manifests/demo" / f".bench-overlap-{os.getpid()}.yaml"
    cfg_path.write_text(yaml.safe_dump(raw))
    try:
        cfg = load_run_config(cfg_path)
        out = cfg.path(cfg.output_root)
        assert run_plan(build_plan(cfg, until="masks", episodes=episodes), progress=False).ok
        print(f"robosuite demo, geometry + motion, {args.workers} local workers; {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}")
        rows = {}
        for mode, streamed in (("one stage after the other", False), ("streamed (this runner)", True)):
            wall, busy, both, n = run(cfg, out, episodes, args.workers, streamed)
            rows[mode] = (wall, digest(out))
            print(f"  {mode:28s} {wall:7.2f} s  {n} units  workers busy {busy:5.1%}  "
                  f"max units of the other stage running beside one: {both}")
        (w0, d0), (w1, d1) = rows.values()
        print(f"  streamed / barrier wall time: {w1 / w0:.2f}   same bytes: {d0 == d1}")
        assert d0 == d1
        print(f"load average at the end {os.getloadavg()[0]:.1f}")
    finally:
        cfg_path.unlink(missing_ok=True)
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
