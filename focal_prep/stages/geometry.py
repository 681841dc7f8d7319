"""geometry: Eq. 1 targets of one episode for the three scopes, from one teacher pass per frame.

The teacher sees all geometry views of a frame jointly, in the configured order. Coverage of
each scope's relevance mask is computed on the teacher's own grid (same resize/crop/pad).
Writes raw float32 targets, validity, per-view validity and mask mass, and per-episode
moments for the stats stage. Dense features are kept only for audit rows.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..atomic import write_npz_atomic
from ..config import RunConfig
from ..engine import Stage, UnitContext
from ..math.coverage import patch_coverage
from ..math.pooling import geometry_target
from ..math.stats import Moments
from ..teachers import make_geometry_teacher
from .common import SCOPES, check_finite, read_annotation, read_masks, relevance_masks

OUTPUT = "geometry.npz"


class GeometryStage(Stage):
    name = "geometry"
    version = "1"

    def params(self, config: RunConfig) -> dict[str, Any]:
        p = config.stages.geometry
        return {
            "teacher": make_geometry_teacher(p.teacher).identity(),
            "views": list(config.views.geometry),
            "audit_rows": [list(r) for r in p.audit.rows],
        }

    def run(self, ctx: UnitContext) -> dict[str, Any]:
        ep = ctx.episode
        assert ep is not None
        p = ctx.config.stages.geometry
        teacher = make_geometry_teacher(p.teacher)
        views = ctx.params["views"]
        ann = read_annotation(ctx.upstream["annotate"])
        masks = read_masks(ctx.upstream["masks"])
        frames = [ctx.source.frames(ep, v) for v in views]  # V x [T,H,W,3]
        T, V = ep.length, len(views)
        per_view = []
        for v in views:
            h, w = masks.shapes[v]
            gm = teacher.grid_map(h, w)
            mats = gm.matrices()
            rel = relevance_masks(ann, masks, v)
            per_view.append({s: patch_coverage(rel[s], gm, mats).reshape(T, -1) for s in SCOPES})
        cover = {s: np.stack([pv[s] for pv in per_view], axis=1) for s in SCOPES}  # [T,V,P]
        out: dict[str, dict[str, list[np.ndarray]]] = {s: {"target": [], "valid": [], "view_valid": [], "view_mass": []} for s in SCOPES}
        audit_frames = {f for e, f in ctx.params["audit_rows"] if e == ep.episode_index}
        audit: dict[str, np.ndarray] = {}
        B = p.teacher.batch_frames
        for b0 in range(0, T, B):
            idx = np.arange(b0, min(T, b0 + B))
            batch = np.stack([np.stack([frames[v][t] for v in range(V)]) for t in idx])
            feats = teacher.features(batch)  # [B,V,P,D]
            check_finite(feats, "geometry teacher features", ep.episode_index, idx)
            for s in SCOPES:  # all scopes from the same forward pass
                r = geometry_target(feats, cover[s][idx])
                for k in out[s]:
                    out[s][k].append(r[k])
            for j, t in enumerate(idx):
                if int(t) in audit_frames:
                    audit[f"features|{int(t)}"] = feats[j]
                    for s in SCOPES:
                        audit[f"coverage|{int(t)}|{s}"] = cover[s][t].astype(np.float32)
        arrays: dict[str, np.ndarray] = {}
        summary: dict[str, Any] = {}
        for s in SCOPES:
            cat = {k: np.concatenate(v) for k, v in out[s].items()}
            for k, a in cat.items():
                arrays[f"{k}|{s}"] = a
            mom = Moments.of(cat["target"][cat["valid"]])
            for k, a in mom.to_arrays().items():
                arrays[f"moments|{s}|{k}"] = a
            summary[f"valid_{s}"] = int(cat["valid"].sum())
        write_npz_atomic(ctx.out_dir / OUTPUT, arrays, compress=False)
        if audit:
            write_npz_atomic(ctx.out_dir / "audit.npz", audit, compress=True)
        return summary
