"""The shipped demo end to end: time per stage, valid rows, annotator boundary error,
release size against dense features, loader random access, verify time."""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import yaml  # noqa: E402

from focal_prep.config import GripperEventsParams, TaskManifest, load_run_config  # noqa: E402
from focal_prep.engine import build_plan, run_plan  # noqa: E402


DEMO = sys.argv[1] if len(sys.argv) > 1 else "robosuite"  # or "synthetic"


def main() -> None:
    tmp = Path(tempfile.mkdtemp())
    raw = yaml.safe_load((ROOT / f"manifests/demo/{DEMO}.yaml").read_text())
    raw["output_root"] = str(tmp / "out")
    cfg_path = ROOT / "manifests/demo" / f".bench-{os.getpid()}.yaml"
    cfg_path.write_text(yaml.safe_dump(raw))
    try:
        cfg = load_run_config(cfg_path)
        plan = build_plan(cfg)
        n_frames = sum(e.length for e in plan.episodes)
        t0 = time.perf_counter()
        report = run_plan(plan, progress=False)
        total = time.perf_counter() - t0
        assert report.ok, report.describe()
        print(f"{DEMO} demo: {len(plan.episodes)} episodes, {n_frames} frames, 2 views of 128x128 (reference teachers, CPU, 1 process)")
        for s, secs in report.seconds_per_stage.items():
            print(f"  {s:9s} {secs:7.2f} s  {secs / n_frames * 1e3:8.2f} ms/frame")
        print(f"  {'total':9s} {total:7.2f} s")
        rel = cfg.path(cfg.output_root) / "releases" / cfg.stages.release.name / cfg.stages.release.version
        man = json.loads((rel / "manifest.json").read_text())
        print("valid rows (of %d):" % man["counts"]["rows"])
        for b in ("geometry", "motion"):
            print("  " + b + ": " + ", ".join(f"{s} {n}" for s, n in man["counts"][b].items()))

        # annotator boundary error against the scripted ground truth
        from focal_prep.annotators.gripper_events import GripperEventsAnnotator
        from focal_prep.sources import open_source

        src = open_source(cfg.path(cfg.dataset.root))
        tasks = TaskManifest.model_validate(yaml.safe_load(cfg.path(cfg.tasks).read_text()))
        gt = json.loads(cfg.path(cfg.stages.annotate.path).read_text())["episodes"]
        ann = GripperEventsAnnotator(GripperEventsParams())
        errs = []
        for ep in src.episodes():
            rec = ann.annotate(src, ep, tasks.for_task(ep.task))
            errs += [a - b for a, b in zip(rec.starts[1:], [r["start"] for r in gt[str(ep.episode_index)]][1:])]
        errs_a = np.abs(errs)
        print(f"gripper-events boundaries vs ground truth: {len(errs)} boundaries, mean |error| {errs_a.mean():.2f} frames, max {errs_a.max()}, signed {sorted(errs)}")

        # release size vs dense teacher features
        size = sum(p.stat().st_size for p in rel.rglob("*") if p.is_file())
        V = len(cfg.views.geometry)
        dense = V * 37 * 37 * 2048 * 4 + 45 * 45 * 256 * 4
        print(f"release: {size / n_frames / 1e3:.1f} kB/frame (3 scopes x 2 branches, float32) vs dense features {dense / 1e6:.1f} MB/frame: {dense / (size / n_frames):.0f}x smaller")

        # loader random access
        from focal_prep.release import ReleaseReader
        from focal_prep.release.reader import torch_dataset

        rng = np.random.default_rng(0)
        reader = ReleaseReader(rel)
        idx = rng.integers(0, len(reader), 2000)
        t0 = time.perf_counter()
        for i in idx:
            reader[int(i)]
        np_rate = len(idx) / (time.perf_counter() - t0)
        tds = torch_dataset(rel)
        t0 = time.perf_counter()
        for i in idx:
            tds[int(i)]
        torch_rate = len(idx) / (time.perf_counter() - t0)
        shard = rel / man["shards"][0]["path"]
        t0 = time.perf_counter()
        for i in idx[:200]:
            np.load(shard)[int(i)]  # naive baseline: load the whole shard per row
        naive = 200 / (time.perf_counter() - t0)
        print(f"loader random access (subtask scope, both branches, standardized): numpy {np_rate:.0f} rows/s, torch {torch_rate:.0f} rows/s; "
              f"baseline np.load of the whole shard per row {naive:.0f} rows/s ({np_rate / naive:.1f}x)")

        from focal_prep.release.verify import verify_release

        t0 = time.perf_counter()
        rep = verify_release(rel, config=cfg_path)
        print(f"verify: {'OK' if rep.ok else 'FAILED'}, {len(rep.checks)} checks in {time.perf_counter() - t0:.2f} s (with fingerprint re-plan)")
    finally:
        cfg_path.unlink(missing_ok=True)
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
