"""motion: Eq. 3 targets of one episode, one teacher pass per clip.

Clip for anchor t: frames t, tau_1..tau_K with tau_k = t + round(k*H/K) (ignoring subtask
boundaries). Pooled at time index 0 over the coverage of the current agent-view relevance
mask on the teacher's 45x45 grid. Rows whose clip runs past the episode are invalid zeros and
cost no teacher call.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..atomic import write_npz_atomic
from ..config import RunConfig
from ..engine import Stage, UnitContext
from ..math.coverage import patch_coverage
from ..math.pooling import motion_target
from ..math.schedule import clip_complete, clip_frames, subtask_of_frames
from ..math.stats import Moments
from ..teachers import make_motion_teacher
from .common import SCOPES, check_finite, read_annotation, read_masks, relevance_masks

OUTPUT = "motion.npz"


class MotionStage(Stage):
    name = "motion"
    version = "1"

    def params(self, config: RunConfig) -> dict[str, Any]:
        p = config.stages.motion
        return {
            "teacher": make_motion_teacher(p.teacher).identity(),
            "view": config.views.motion,
            "horizon": config.horizon,
            "clip_frames": config.clip_frames,
            "audit_rows": [list(r) for r in p.audit.rows],
        }

    def run(self, ctx: UnitContext) -> dict[str, Any]:
        ep = ctx.episode
        assert ep is not None
        p = ctx.config.stages.motion
        teacher = make_motion_teacher(p.teacher)
        view, H, K = ctx.params["view"], ctx.params["horizon"], ctx.params["clip_frames"]
        ann = read_annotation(ctx.upstream["annotate"])
        masks = read_masks(ctx.upstream["masks"])
        frames = ctx.source.frames(ep, view)
        T = ep.length
        gm = teacher.grid_map(*masks.shapes[view])
        mats = gm.matrices()
        rel = relevance_masks(ann, masks, view)
        cover = {s: patch_coverage(rel[s], gm, mats).reshape(T, -1) for s in SCOPES}
        complete = clip_complete(T, H, K)
        sub = subtask_of_frames(ann.starts, T)
        crosses = np.array([bool(complete[t] and sub[clip_frames(t, H, K)[-1]] != sub[t]) for t in range(T)])
        res = {s: {"target": np.zeros((T, teacher.dim), np.float32), "valid": np.zeros(T, bool), "mass": cover[s].sum(axis=1).astype(np.float32)} for s in SCOPES}
        audit_frames = {f for e, f in ctx.params["audit_rows"] if e == ep.episode_index}
        audit: dict[str, np.ndarray] = {}
        for t in np.nonzero(complete)[0]:
            f = teacher.features(frames[clip_frames(int(t), H, K)])  # [P, D], time index 0
            check_finite(f[None], "motion teacher features", ep.episode_index, [int(t)])
            for s in SCOPES:  # all scopes from the same forward pass
                r = motion_target(f[None], cover[s][t][None], np.ones(1, bool))
                res[s]["target"][t], res[s]["valid"][t] = r["target"][0], r["valid"][0]
            if int(t) in audit_frames:
                audit[f"features|{int(t)}"] = f
                for s in SCOPES:
                    audit[f"coverage|{int(t)}|{s}"] = cover[s][t].astype(np.float32)
        arrays: dict[str, np.ndarray] = {"clip_complete": complete, "crosses_boundary": crosses}
        summary: dict[str, Any] = {"clips": int(complete.sum())}
        for s in SCOPES:
            for k, a in res[s].items():
                arrays[f"{k}|{s}"] = a
            for k, a in Moments.of(res[s]["target"][res[s]["valid"]]).to_arrays().items():
                arrays[f"moments|{s}|{k}"] = a
            summary[f"valid_{s}"] = int(res[s]["valid"].sum())
        write_npz_atomic(ctx.out_dir / OUTPUT, arrays, compress=False)
        if audit:
            write_npz_atomic(ctx.out_dir / "audit.npz", audit, compress=True)
        return summary
