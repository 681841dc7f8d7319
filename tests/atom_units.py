"""One synthetic episode's masks, annotation and teacher caches, made through the real teacher
pass (``run_teacher``: atoms from the masks, coverage-weighted sums of fixed random features),
and the pool stage run on them: for ``test_pool.py`` and ``benchmarks/pool_time.py``."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np


def moving_masks(T: int, h: int, w: int, E: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    c0, v, r = rng.uniform(0.2, 0.8, (E, 2)), rng.uniform(-0.004, 0.004, (E, 2)), rng.uniform(0.08, 0.2, E) * min(h, w)
    out = np.zeros((T, E, h, w), bool)
    for t in range(T):
        for e in range(E):
            cy, cx = (c0[e] + v[e] * t) * (h, w)
            out[t, e] = ((yy - cy) ** 2 + (xx - cx) ** 2 < r[e] ** 2) if e % 2 else ((abs(yy - cy) < r[e]) & (abs(xx - cx) < 0.7 * r[e]))
    return out


def synthetic_units(tmp: Path, T: int, h: int, w: int) -> dict[str, Path]:
    """masks, annotate, geometry and motion unit folders of one synthetic episode."""
    from focal_prep.annotators.base import AnnotationRecord, Subtask
    from focal_prep.atomic import write_json_atomic
    from focal_prep.masks import EpisodeMasks
    from focal_prep.math.coverage import track4world_grid_map, vggt_grid_map
    from focal_prep.math.schedule import clip_complete
    from focal_prep.stages import teacher_pass

    ents = [f"e{i}" for i in range(6)]
    views = ["image", "wrist_image"]
    m = EpisodeMasks(T, {v: (h, w) for v in views}, entities=ents)
    for vi, v in enumerate(views):
        planes = moving_masks(T, h, w, len(ents), vi)
        for i, e in enumerate(ents):
            m.masks[(v, e)] = planes[:, i]
    dirs = {s: tmp / s for s in ("masks", "annotate", "geometry", "motion")}
    for d in dirs.values():
        d.mkdir(parents=True)
    m.save(dirs["masks"] / "masks.npz")
    m = EpisodeMasks.load(dirs["masks"] / "masks.npz")
    half = T // 2
    ann = AnnotationRecord(0, "task", T, [Subtask(0, "pick up e0", 0, half - 1, ["e0"]), Subtask(1, "put e0 on e1", half, T - 1, ["e0", "e1"])],
                           {"kind": "manual", "model": None, "prompt_version": None})
    write_json_atomic(dirs["annotate"] / "annotation.json", ann.to_json())
    rng = np.random.default_rng(0)
    for stage, vs, gm, D in (("geometry", views, vggt_grid_map(h, w, "crop"), 2048), ("motion", views[:1], track4world_grid_map(h, w), 256)):
        P = gm.grid[0] * gm.grid[1]
        feats = rng.standard_normal((8, len(vs), P, D)).astype(np.float32)
        atoms = [teacher_pass.EpisodeAtoms(m, v, gm) for v in vs]
        batches = [np.arange(b, min(T, b + 8)) for b in range(0, T, 8)]
        res = teacher_pass.run_teacher(batches, prepare=lambda idx: idx, forward=lambda idx: feats[: len(idx)], atoms=atoms, n_patches=P,
                                       entities=ents, episode=0, what=f"{stage} features")
        if stage == "motion":
            res.clip_complete = clip_complete(T, 10, 10)
            res.sums[~res.clip_complete[res.frame]] = 0
        if hasattr(res, "seal"):  # the cache format of issue 28: what the atoms were made from, and their checksums
            res = res.seal(dirs["masks"] / "masks.npz", T, len(vs))
        res.save(dirs[stage] / "atoms.npz")
    return dirs


def time_pool(dirs: dict[str, Path], T: int, views: list[str], motion_view: str, tmp: Path, repeat: int) -> float:
    from focal_prep.engine.stage import UnitContext
    from focal_prep.sources import CameraInfo, EpisodeInfo
    from focal_prep.stages.pool import PoolStage

    cams = {v: CameraInfo(v, 1, 1, "video") for v in views}
    ep = EpisodeInfo(0, T, 10.0, "task", 0, cams, "0" * 64, "x")
    params = {"geometry_views": views, "motion_view": motion_view, "horizon": 10, "clip_frames": 10}
    best = np.inf
    for r in range(repeat):
        out = tmp / f"pool-{r}"
        out.mkdir()
        ctx = UnitContext(stage="pool", config=None, out_dir=out, params=params, episode=ep, upstream=dirs)  # type: ignore[arg-type]
        t0 = time.process_time()  # CPU seconds of this process: a shared machine stretches wall time, much less this
        PoolStage().run(ctx)
        best = min(best, time.process_time() - t0)
    return best


