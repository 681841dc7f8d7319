"""DROID scale without pixels (issue 28): every step's time and peak RSS, each in a fresh process.

1. ``metadata``: LeRobot v3.0 metadata of 90k episodes / 27M frames (info.json, tasks.parquet,
   meta/episodes/chunk-*/file-*.parquet, as lerobot writes them; no data files, no videos),
   read the way planning reads it (pyarrow, no lerobot import): ``DatasetSource._v3_episode_rows``.
2. ``plan``: the whole DAG planned over those episodes (content fingerprints synthetic: nothing
   to hash without data files), then ``dispatch``: the runner hands every unit to an executor
   that finishes it at once (``plan_scale.py``'s no-op executor): the scheduler's own cost.
3. ``release``: the real stats and release stages over cached pool outputs of 10M rows of small
   fake targets (the branch widths shrunk to 8 / 4 for this process only, so that 10M rows
   fit on a small disk: 2048 / 256 would be 276 GB), ``verify`` of that release, and the
   ``reader``: random ``reader[i]``, ``by_index`` and ``get(episode, frame)``.

    nice -n 10 python benchmarks/droid_scale.py                       # 90k episodes, 10M release rows
    nice -n 10 python benchmarks/droid_scale.py --episodes 9000 --release-rows 1000000 --steps metadata plan dispatch

Peak RSS is each child process's ``ru_maxrss`` (its imports included); CPU s is the child's own
CPU time for the step (a shared machine stretches wall time, much less CPU time).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
T = 300  # DROID: 27M frames / 90k episodes
DIMS = {"geometry": 8, "motion": 4}  # this benchmark's fake target widths (see the docstring)
VIEWS = ["exterior_1_left", "wrist_left"]


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# ----------------------------------------------------------------------------- 1. metadata
def write_metadata(root: Path, n: int) -> None:
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    feats = {k: {"dtype": "video", "shape": [180, 320, 3], "names": ["height", "width", "channel"]} for k in VIEWS}
    feats |= {"observation.state": {"dtype": "float32", "shape": [8], "names": None}, "action": {"dtype": "float32", "shape": [7], "names": None}}
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        feats[k] = {"dtype": "int64" if k != "timestamp" else "float32", "shape": [1], "names": None}
    info = {"codebase_version": "v3.0", "fps": 15, "features": feats, "total_episodes": n, "total_frames": n * T, "total_tasks": 100,
            "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 500, "splits": {"train": f"0:{n}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"}
    (root / "meta/info.json").write_text(json.dumps(info))
    pq.write_table(pa.table({"task_index": np.arange(100), "task": [f"task {i}" for i in range(100)]}), root / "meta/tasks.parquet")
    per_file = 20_000
    for f0 in range(0, n, per_file):
        e = np.arange(f0, min(n, f0 + per_file))
        cols = {"episode_index": e, "tasks": [[f"task {i % 100}"] for i in e], "length": np.full(len(e), T),
                "data/chunk_index": e // 1000, "data/file_index": (e % 1000) // 50,
                "dataset_from_index": e * T, "dataset_to_index": (e + 1) * T}
        for k in VIEWS:
            cols |= {f"videos/{k}/chunk_index": e // 1000, f"videos/{k}/file_index": (e % 1000) // 50,
                     f"videos/{k}/from_timestamp": (e % 50) * T / 15.0, f"videos/{k}/to_timestamp": (e % 50 + 1) * T / 15.0}
        cols |= {"meta/episodes/chunk_index": np.zeros(len(e), np.int64), "meta/episodes/file_index": np.full(len(e), f0 // per_file)}
        pq.write_table(pa.table(cols), root / f"meta/episodes/chunk-000/file-{f0 // per_file:03d}.parquet")


def episode_infos(root: Path):
    from focal_prep.sources import CameraInfo, EpisodeInfo
    from focal_prep.sources.lerobot_dataset import open_source

    src = open_source(root)
    rows = src._v3_episode_rows()
    cams = {k: CameraInfo(k, 180, 320, "video") for k in VIEWS}
    return [EpisodeInfo(int(r["episode_index"]), int(r["length"]), 15.0, r["tasks"][0], int(r["dataset_from_index"]), cams, f"{int(r['episode_index']):064x}",
                        str(root / src._v3_path("data_path", r, "data")),
                        {k: (str(root / src._v3_path("video_path", r, f"videos/{k}", video_key=k)), float(r[f"videos/{k}/from_timestamp"]),
                             float(r[f"videos/{k}/to_timestamp"])) for k in VIEWS}) for r in rows]


def run_config(tmp: Path, n: int) -> Path:
    import yaml

    tasks = [{"task": f"task {i}", "entities": ["marker", "cup"], "subtasks": [{"description": "pick up the marker", "entities": ["marker"]},
                                                                            {"description": "put the marker in the cup", "entities": ["marker", "cup"]}]}
             for i in range(100)]
    (tmp / "tasks.yaml").write_text(yaml.safe_dump({"tasks": tasks}))
    gt = {"format": "focal-prep/manual-annotations@1",
          "episodes": {str(e): [{"start": 0, "description": "pick up the marker"}, {"start": 100 + e % 50, "description": "put the marker in the cup"}]
                       for e in range(n)}}
    (tmp / "gt.json").write_text(json.dumps(gt))
    cfg = {"dataset": {"root": str(tmp / "dataset")}, "tasks": "tasks.yaml", "views": {"geometry": VIEWS, "motion": VIEWS[0]},
           "output_root": "out", "stages": {"annotate": {"annotator": "manual", "path": "gt.json"}, "release": {"name": "droid", "version": "1"}}}
    (tmp / "run.yaml").write_text(yaml.safe_dump(cfg))
    return tmp / "run.yaml"


# ----------------------------------------------------------------------------- 3. release
SHARED = 64  # distinct cached episodes; episode e reads those of e % SHARED (setup would otherwise dominate)


def write_pool_units(tmp: Path, n_eps: int) -> None:
    """What annotate and pool leave per episode (random raw targets, their moments), for
    ``SHARED`` episodes: every episode's unit folder is one of them (``context``), so the
    stages still read two archives and an annotation per episode, from the page cache."""
    import numpy as np
    import yaml

    from focal_prep.annotators.base import AnnotationRecord, Subtask
    from focal_prep.atomic import write_json_atomic, write_npz_atomic
    from focal_prep.math.stats import Moments

    (tmp / "dataset/meta").mkdir(parents=True)
    feats = {k: {"dtype": "video", "shape": [180, 320, 3], "names": ["height", "width", "channel"]} for k in VIEWS}
    (tmp / "dataset/meta/info.json").write_text(json.dumps({"codebase_version": "v2.1", "fps": 15, "features": feats}))
    (tmp / "run.yaml").write_text(yaml.safe_dump({"dataset": {"root": "dataset"}, "views": {"geometry": VIEWS, "motion": VIEWS[0]},
                                                  "horizon": 10, "clip_frames": 10, "output_root": "out",
                                                  "stages": {"release": {"name": "droid", "version": "1"}}}))
    rng = np.random.default_rng(0)
    cache = tmp / "out/cache"
    for stage in ("geometry", "motion", "annotate", "masks"):  # the release reads one record per stage for provenance
        (cache / stage / "ep_000000/x").mkdir(parents=True)
        teacher = {"model": "fake (benchmark)", "checkpoint_sha256": "0" * 64, "preprocessing": {}, "layer": "none", "dim": DIMS.get(stage, 1)}
        write_json_atomic(cache / stage / "ep_000000/x/record.json", {"inputs": {"params": {"teacher": teacher, "annotator": {"kind": "none"}, "source": {"kind": "none"}}}})
    half = T // 2
    valid_m = np.arange(T) < T - 10
    for e in range(min(n_eps, SHARED)):
        for stage in ("annotate", "pool"):
            (cache / stage / f"ep_{e:06d}/x").mkdir(parents=True, exist_ok=True)
        rec = AnnotationRecord(e, "t", T, [Subtask(0, "pick up the marker", 0, half - 1, ["marker"]), Subtask(1, "put the marker in the cup", half, T - 1, ["marker", "cup"])],
                               {"kind": "manual", "model": None, "prompt_version": None})
        write_json_atomic(cache / f"annotate/ep_{e:06d}/x/annotation.json", rec.to_json())
        for branch, dim in DIMS.items():
            a = {}
            valid = np.ones(T, bool) if branch == "geometry" else valid_m
            if branch == "motion":
                a |= {"clip_complete": valid_m, "crosses_boundary": np.zeros(T, bool)}
            for s in ("subtask", "task", "full"):
                x = np.where(valid[:, None], rng.standard_normal((T, dim)), 0).astype(np.float32)
                a[f"target|{s}"], a[f"valid|{s}"] = x, valid
                if branch == "geometry":
                    a[f"view_valid|{s}"] = np.stack([valid, valid], 1)
                    a[f"view_mass|{s}"] = np.full((T, 2), 12.5, np.float32)
                else:
                    a[f"mass|{s}"] = np.full(T, 40.0, np.float32)
                for k, m in Moments.of(x[valid]).to_arrays().items():
                    a[f"moments|{s}|{k}"] = m
            write_npz_atomic(cache / f"pool/ep_{e:06d}/x/{branch}.npz", a, compress=False)


def context(tmp: Path, n: int, stage: str):
    from release_memory import context as release_context  # the UnitContext the engine would give a dataset-level stage

    cfg, ctx = release_context(tmp, n, stage, T, tuple(VIEWS))
    for s in ("annotate", "pool"):
        ctx.upstream_all[s] = {e: d.parent.parent / f"ep_{e % SHARED:06d}" / d.name for e, d in ctx.upstream_all[s].items()}
    return cfg, ctx


# ----------------------------------------------------------------------------- children
def child(step: str, tmp: Path, n: int) -> dict:
    from focal_prep.release import layout

    layout.BRANCH_DIMS.update(DIMS)  # the same dict object the writer, verify and reader read
    t0 = time.perf_counter()
    c0 = time.process_time()
    out: dict = {}
    if step == "metadata":
        eps = episode_infos(tmp / "dataset")
        out = {"episodes": len(eps), "frames": sum(e.length for e in eps), "lerobot_imported": "lerobot" in sys.modules, "torch_imported": "torch" in sys.modules}
    elif step in ("plan", "dispatch"):
        from focal_prep.config import load_run_config
        from focal_prep.engine import build_plan, run_plan
        from plan_scale import _instant_executor

        eps = episode_infos(tmp / "dataset")
        t0, c0 = time.perf_counter(), time.process_time()
        plan = build_plan(load_run_config(tmp / "run.yaml"), all_episodes=eps)
        out = {"units": sum(len(v) for v in plan.units.values())}
        if step == "dispatch":
            t0, c0 = time.perf_counter(), time.process_time()
            rep = run_plan(plan, _instant_executor()(), progress=False)
            assert rep.ok and len(rep.results) == out["units"], rep.describe()[:2000]
    elif step == "setup":
        write_pool_units(tmp, n)
    elif step == "stats":
        from focal_prep.stages.stats import StatsStage

        StatsStage().run(context(tmp, n, "stats")[1])
    elif step == "release":
        from focal_prep.stages.release import ReleaseStage

        ReleaseStage().run(context(tmp, n, "release")[1])
    elif step == "verify":
        from focal_prep.release.verify import verify_release

        rep = verify_release(tmp / "out/releases/droid/1")
        assert rep.ok, rep.describe()
        out = {"checks": len(rep.checks)}
    elif step == "reader":
        import numpy as np

        from focal_prep.release import ReleaseReader

        r = ReleaseReader(tmp / "out/releases/droid/1")
        r[0]
        out["open_s"] = time.perf_counter() - t0
        rng = np.random.default_rng(0)
        idx = rng.integers(0, len(r), 20000).tolist()
        t = time.process_time()  # CPU time: what one core delivers, whatever else the machine runs
        rows = [r[i] for i in idx]
        out["rows_per_cpu_s"] = len(idx) / (time.process_time() - t)
        t = time.process_time()
        for row in rows[:5000]:
            r.by_index(row["index"])
        out["by_index_us"] = (time.process_time() - t) / 5000 * 1e6
        t = time.process_time()
        for row in rows[:5000]:
            r.get(row["episode_index"], row["frame_index"])
        out["get_us"] = (time.process_time() - t) / 5000 * 1e6
        t = time.process_time()
        b = r.batch(idx)
        out["batch_rows_per_cpu_s"] = len(idx) / (time.process_time() - t)
        assert b["index"].tolist() == [x["index"] for x in rows]
        out["rows"] = len(r)
    return {"seconds": time.perf_counter() - t0, "cpu_s": time.process_time() - c0, "peak_rss_mb": rss_mb(), **out}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=90_000, help="episodes of the metadata / plan steps (x 300 frames)")
    ap.add_argument("--release-rows", type=int, default=10_000_000, help="rows of the release steps (episodes of 300 frames)")
    ap.add_argument("--steps", nargs="*", default=["metadata", "plan", "dispatch", "release", "verify", "reader"])
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="droid-scale-"))
    n_rel = a.release_rows // T
    print(f"DROID scale: {a.episodes} episodes x {T} frames = {a.episodes * T / 1e6:.1f}M frames (metadata, plan); release {n_rel} episodes = {n_rel * T / 1e6:.1f}M rows")
    print(f"{'step':>10} {'wall s':>9} {'CPU s':>9} {'peak RSS MB':>12}  notes")

    def run(step: str, where: Path, n: int) -> dict:
        p = subprocess.run([sys.executable, __file__, "--child", step, str(where), str(n)], capture_output=True, text=True, env={**os.environ, "HF_HUB_OFFLINE": "1"})
        if p.returncode:
            print(f"{step:>10} failed:\n{p.stderr[-3000:]}")
            raise SystemExit(1)
        r = json.loads(p.stdout.strip().splitlines()[-1])
        notes = ", ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}" for k, v in r.items() if k not in ("seconds", "cpu_s", "peak_rss_mb"))
        print(f"{step:>10} {r['seconds']:>9.2f} {r['cpu_s']:>9.2f} {r['peak_rss_mb']:>12.0f}  {notes}", flush=True)
        return r

    try:
        plan_dir = tmp / "plan"
        if {"metadata", "plan", "dispatch"} & set(a.steps):
            plan_dir.mkdir()
            write_metadata(plan_dir / "dataset", a.episodes)
            run_config(plan_dir, a.episodes)
        for step in ("metadata", "plan", "dispatch"):
            if step in a.steps:
                run(step, plan_dir, a.episodes)
        rel_dir = tmp / "release"
        if {"release", "verify", "reader"} & set(a.steps):
            rel_dir.mkdir()
            t = time.perf_counter()
            run("setup", rel_dir, n_rel)
            print(f"{'':>10} (setup of {n_rel} episodes' cached units: {time.perf_counter() - t:.0f} s)")
            run("stats", rel_dir, n_rel)
            for step in ("release", "verify", "reader"):
                if step in a.steps:
                    run(step, rel_dir, n_rel)
    finally:
        subprocess.run(["rm", "-rf", str(tmp)])


if __name__ == "__main__":
    if len(sys.argv) > 4 and sys.argv[1] == "--child":
        print(json.dumps(child(sys.argv[2], Path(sys.argv[3]), int(sys.argv[4]))))
    else:
        main()
