"""Peak memory of stats, release and verify for 1k and 10k episodes (issue 11): flat, i.e.
bounded by one episode or one shard, not by the dataset.

The teacher stages are not run: each episode gets the cache files the pool, annotate and
ingest stages would write (4 frames, random raw targets, their moments), then the real
``stats`` and ``release`` stage code runs on them and ``verify_release`` checks the result.
Each (size, step) runs in a fresh process; peak RSS is that process's ``ru_maxrss``.
"""

from __future__ import annotations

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
T = 4


def setup(n: int, tmp: Path) -> None:
    import numpy as np
    import yaml

    from focal_prep.annotators.base import AnnotationRecord, Subtask
    from focal_prep.atomic import write_json_atomic, write_npz_atomic
    from focal_prep.math.stats import Moments

    (tmp / "dataset/meta").mkdir(parents=True)
    feats = {k: {"dtype": "video", "shape": [64, 64, 3], "names": ["height", "width", "channel"]} for k in ("image", "wrist_image")}
    (tmp / "dataset/meta/info.json").write_text(json.dumps({"codebase_version": "v2.1", "fps": 10, "features": feats}))
    (tmp / "run.yaml").write_text(yaml.safe_dump({"dataset": {"root": "dataset"}, "views": {"geometry": ["image", "wrist_image"], "motion": "image"},
                                                  "horizon": 2, "clip_frames": 2, "output_root": "out",
                                                  "stages": {"release": {"name": "mem", "version": "1", "shard_rows": 8192}}}))
    rng = np.random.default_rng(0)
    cache = tmp / "out/cache"
    for stage in ("geometry", "motion", "annotate", "masks"):  # the release reads one record per stage for provenance
        (cache / stage / "ep_000000/x").mkdir(parents=True)
        teacher = {"model": "fake (benchmark)", "checkpoint_sha256": "0" * 64, "preprocessing": {}, "layer": "none", "dim": 2048 if stage == "geometry" else 256}
        write_json_atomic(cache / stage / "ep_000000/x/record.json", {"inputs": {"params": {"teacher": teacher, "annotator": {"kind": "none"}, "source": {"kind": "none"}}}})
    for e in range(n):
        for stage in ("ingest", "annotate", "pool"):
            (cache / stage / f"ep_{e:06d}/x").mkdir(parents=True, exist_ok=True)
        info = {"episode_index": e, "length": T, "fps": 10.0, "task": "t", "global_from": e * T, "cameras": {"image": [64, 64], "wrist_image": [64, 64]}, "fingerprint": f"{e:064x}"}
        write_json_atomic(cache / f"ingest/ep_{e:06d}/x/episode.json", info)
        rec = AnnotationRecord(e, "t", T, [Subtask(0, "t", 0, T - 1, [])], {"kind": "none", "model": None, "prompt_version": None})
        write_json_atomic(cache / f"annotate/ep_{e:06d}/x/annotation.json", rec.to_json())
        for branch, dim in (("geometry", 2048), ("motion", 256)):
            a = {}
            valid = np.array([True] * T) if branch == "geometry" else np.array([True, True, False, False])
            if branch == "motion":
                a |= {"clip_complete": valid, "crosses_boundary": np.zeros(T, bool)}
            for s in ("subtask", "task", "full"):
                v = valid if s == "full" else np.zeros(T, bool)
                x = np.where(v[:, None], rng.standard_normal((T, dim)), 0).astype(np.float32)
                a[f"target|{s}"], a[f"valid|{s}"] = x, v
                if branch == "geometry":
                    a[f"view_valid|{s}"] = np.stack([v, v], 1)
                    a[f"view_mass|{s}"] = np.stack([v, v], 1).astype(np.float32) * 10
                else:
                    a[f"mass|{s}"] = v.astype(np.float32) * 10
                for k, m in Moments.of(x[v]).to_arrays().items():
                    a[f"moments|{s}|{k}"] = m
            write_npz_atomic(cache / f"pool/ep_{e:06d}/x/{branch}.npz", a, compress=False)


def context(tmp: Path, n: int, stage: str, length: int = T, views: tuple[str, ...] = ("image", "wrist_image")):
    """The UnitContext the engine would give the dataset-level ``stage`` over ``n`` episodes."""
    from focal_prep.config import load_run_config
    from focal_prep.engine.stage import UnitContext
    from focal_prep.sources import CameraInfo, EpisodeInfo

    cfg = load_run_config(tmp / "run.yaml")
    cams = {k: CameraInfo(k, 64, 64, "video") for k in views}
    eps = [EpisodeInfo(e, length, 10.0, "t", e * length, cams, f"{e:064x}", "x") for e in range(n)]
    cache = tmp / "out/cache"
    ups = {s: {e: cache / s / f"ep_{e:06d}/x" for e in range(n)} for s in ("ingest", "annotate", "pool")}
    ups |= {s: {0: cache / s / "ep_000000/x"} for s in ("geometry", "motion", "masks")}
    out = cache / stage / "dataset/x"
    out.mkdir(parents=True, exist_ok=True)
    fps = {s: {str(e): f"{e:064x}" for e in range(n)} for s in ("ingest", "annotate", "masks", "geometry", "motion", "pool")} | {"stats": "5" * 64}
    return cfg, UnitContext(stage=stage, config=cfg, out_dir=out, params={"std_floor": 1e-6, "split": cfg.split.model_dump(mode="json"), "train_split": "train"},
                            episodes=eps, upstream={"stats": cache / "stats/dataset/x"}, upstream_all=ups, upstream_fingerprints=fps, fingerprint="0" * 64)


def child(n: int, step: str, tmp: Path) -> None:
    t0 = time.perf_counter()
    if step == "setup":
        setup(n, tmp)
    elif step == "stats":
        from focal_prep.stages.stats import StatsStage

        _, ctx = context(tmp, n, "stats")
        StatsStage().run(ctx)
    elif step == "release":
        from focal_prep.stages.release import ReleaseStage

        cfg, ctx = context(tmp, n, "release")
        ReleaseStage().run(ctx)
    elif step == "verify":
        from focal_prep.release.verify import verify_release

        rep = verify_release(tmp / "out/releases/mem/1")
        assert rep.ok, rep.describe()
    print(json.dumps({"seconds": time.perf_counter() - t0, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


def main() -> None:
    sizes = [int(x) for x in sys.argv[1:]] or [1000, 10000]
    print(f"{'episodes':>9} {'rows':>7} {'step':>8} {'seconds':>8} {'peak RSS MB':>12}")
    for n in sizes:
        tmp = Path(tempfile.mkdtemp())
        for step in ("setup", "stats", "release", "verify"):
            out = subprocess.run([sys.executable, __file__, "--child", str(n), step, str(tmp)], capture_output=True, text=True,
                                 env={**os.environ, "HF_HUB_OFFLINE": "1"})
            if out.returncode:
                print(out.stdout[-2000:], out.stderr[-3000:])
                raise SystemExit(1)
            r = json.loads(out.stdout.strip().splitlines()[-1])
            if step != "setup":
                print(f"{n:>9} {n * T:>7} {step:>8} {r['seconds']:>8.2f} {r['peak_rss_mb']:>12.0f}")
        subprocess.run(["rm", "-rf", str(tmp)])


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--child":
        child(int(sys.argv[2]), sys.argv[3], Path(sys.argv[4]))
    else:
        main()
