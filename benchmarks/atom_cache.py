"""The teachers' atom cache (issue 10): bytes per frame against dense features, and what a
boundary edit costs (pool only) against what it cost before (both teachers again).

1. The robosuite demo: the whole DAG into a temporary output root; atoms per (frame, view),
   cache bytes per frame, per-stage seconds; then one boundary of one episode is moved and
   the re-run is timed (annotate + pool of that episode, stats).
2. A synthetic frame with 6 overlapping entities in each of 2 views at 256x256.
Dense features: 2 views x 1369 x 2048 + 2025 x 256 float32 = 24.5 MB per frame.
"""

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

from focal_prep.config import load_run_config  # noqa: E402
from focal_prep.engine import build_plan, run_plan  # noqa: E402
from focal_prep.math.atoms import atom_codes, frame_atom_coverage  # noqa: E402
from focal_prep.math.coverage import track4world_grid_map, vggt_grid_map  # noqa: E402

DENSE = (2 * 1369 * 2048 + 2025 * 256) * 4
ROW = 4 + 2 + 8 + 8  # frame int32, view int16, code int64, mass float64


def atom_bytes(n_atoms: int, dim: int) -> int:
    return n_atoms * (dim * 4 + ROW)


def demo() -> None:
    tmp = Path(tempfile.mkdtemp())
    raw = yaml.safe_load((ROOT / "manifests/demo/robosuite.yaml").read_text())
    raw["output_root"] = str(tmp / "out")
    gt_src = ROOT / "demo/robosuite/ground_truth.json"
    shutil.copy(gt_src, tmp / "gt.json")
    raw["stages"]["annotate"]["path"] = str(tmp / "gt.json")
    for k in ("dataset",):
        raw[k]["root"] = str((ROOT / "manifests/demo" / raw[k]["root"]).resolve())
    raw["tasks"] = str((ROOT / "manifests/demo" / raw["tasks"]).resolve())
    raw["stages"]["masks"]["sidecar"] = str((ROOT / "manifests/demo" / raw["stages"]["masks"]["sidecar"]).resolve())
    cfg_path = tmp / "run.yaml"
    cfg_path.write_text(yaml.safe_dump(raw))
    cfg = load_run_config(cfg_path)
    plan = build_plan(cfg, until="stats")
    n_frames = sum(e.length for e in plan.episodes)
    report = run_plan(plan, progress=False)
    assert report.ok, report.describe()
    cache = cfg.path(cfg.output_root) / "cache"
    print(f"robosuite demo: {len(plan.episodes)} episodes, {n_frames} frames, geometry views {cfg.views.geometry}, motion {cfg.views.motion}")
    for stage, dim, V in (("geometry", 2048, 2), ("motion", 256, 1)):
        files = list((cache / stage).rglob("atoms.npz"))
        n_atoms = sum(len(np.load(f)["code"]) for f in files)
        b = sum(f.stat().st_size for f in files)
        print(f"  {stage:8s}: {n_atoms / (n_frames * V):.2f} atoms per frame and view, {b / n_frames / 1e3:.1f} kB per frame on disk")
    total = sum(f.stat().st_size for s in ("geometry", "motion") for f in (cache / s).rglob("atoms.npz")) / n_frames
    print(f"  cache {total / 1e3:.1f} kB per frame vs dense {DENSE / 1e6:.1f} MB per frame: {DENSE / total:.0f}x smaller")
    secs = report.seconds_per_stage
    teacher = secs["geometry"] + secs["motion"]
    print(f"  first run: geometry {secs['geometry']:.1f} s, motion {secs['motion']:.1f} s, pool {secs['pool']:.2f} s, stats {secs['stats']:.2f} s")

    d = json.loads((tmp / "gt.json").read_text())
    d["episodes"]["2"][1]["start"] += 3
    (tmp / "gt.json").write_text(json.dumps(d))
    t0 = time.perf_counter()
    plan = build_plan(cfg, until="stats")
    t_plan = time.perf_counter() - t0
    todo = {s: sum(u.status == "run" for u in plan.units[s]) for s in plan.selected}
    t0 = time.perf_counter()
    rerun = run_plan(plan, progress=False)
    t_run = time.perf_counter() - t0
    assert rerun.ok
    print(f"  boundary edit of episode 2: units to run {todo}; plan {t_plan:.2f} s + run {t_run:.2f} s "
          f"(vs {teacher:.1f} s of teachers a full re-run would cost: {teacher / max(t_run, 1e-9):.0f}x)")
    shutil.rmtree(tmp, ignore_errors=True)


def synthetic(size: int = 256, entities: int = 6) -> None:
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:size, 0:size]
    print(f"synthetic frame: {entities} overlapping entities per view, 2 views of {size}x{size}")
    n_geo = 0
    for v in range(2):
        masks = []
        for i in range(entities):
            cy, cx = rng.uniform(0.2, 0.8, 2) * size
            r = rng.uniform(0.1, 0.25) * size
            masks.append((yy - cy) ** 2 + (xx - cx) ** 2 < r * r)
        codes = atom_codes(masks)
        a_geo = len(frame_atom_coverage(codes, vggt_grid_map(size, size))[0])
        n_geo += a_geo
        if v == 0:
            a_mot = len(frame_atom_coverage(codes, track4world_grid_map(size, size))[0])
        print(f"  view {v}: {a_geo} atoms (pixels covered by 2+ entities: {int((np.sum(masks, axis=0) > 1).sum())})")
    b = atom_bytes(n_geo, 2048) + atom_bytes(a_mot, 256)
    print(f"  cache {b / 1e3:.1f} kB per frame (geometry {atom_bytes(n_geo, 2048) / 1e3:.1f} kB, motion {atom_bytes(a_mot, 256) / 1e3:.1f} kB) "
          f"vs dense {DENSE / 1e6:.1f} MB: {DENSE / b:.0f}x smaller")


if __name__ == "__main__":
    synthetic()
    demo()
