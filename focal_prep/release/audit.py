"""``focal-prep audit``: recompute audited rows from the teacher and compare with the release.

For every row listed in ``stages.<branch>.audit.rows`` the geometry/motion stage dumped the
dense teacher features and the coverage it pooled with. The audit (1) re-runs the teacher on
the same frames (or clip) and compares with the dump, (2) recomputes the coverage from the
cached masks and compares, and (3) pools the dump and compares with the release's row.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..config import load_run_config
from ..math.coverage import patch_coverage
from ..math.pooling import geometry_target, motion_target
from ..math.schedule import clip_frames
from ..stages.common import SCOPES, read_annotation, read_masks, relevance_masks
from ..teachers import make_geometry_teacher, make_motion_teacher
from .reader import ReleaseReader


def audit_release(release: Path, config: Path, rows: int | None = None, atol: float = 1e-5) -> dict[str, Any]:
    from ..engine import build_plan
    from ..sources import source_for

    cfg = load_run_config(config)
    plan = build_plan(cfg, until="motion")
    reader = ReleaseReader(release, scopes=SCOPES, raw=True)
    src = source_for(cfg)
    eps = {e.episode_index: e for e in plan.episodes}
    results: list[dict[str, Any]] = []
    for branch in ("geometry", "motion"):
        params = getattr(cfg.stages, branch)
        teacher = make_geometry_teacher(params.teacher) if branch == "geometry" else make_motion_teacher(params.teacher)
        todo = [tuple(r) for r in params.audit.rows][: rows if rows is not None else None]
        for ep_i, t in todo:
            unit = lambda s: plan.store.unit_dir(s, f"ep_{ep_i:06d}", next(u for u in plan.units[s] if u.episode == ep_i).fingerprint)  # noqa: E731
            dump_path = unit(branch) / "audit.npz"
            res: dict[str, Any] = {"branch": branch, "episode": ep_i, "frame": t}
            if not dump_path.exists():
                res |= {"ok": False, "error": f"no audit dump at {dump_path} (run the pipeline with this audit row configured)"}
                results.append(res)
                continue
            with np.load(dump_path) as z:
                if f"features|{t}" not in z.files:
                    res |= {"ok": False, "error": f"row ({ep_i}, {t}) was not dumped (for motion: its clip is incomplete)"}
                    results.append(res)
                    continue
                dumped = z[f"features|{t}"]
                cov = {s: z[f"coverage|{t}|{s}"] for s in SCOPES}
            ep = eps[ep_i]
            ann = read_annotation(unit("annotate"))
            masks = read_masks(unit("masks"))
            if branch == "geometry":
                views = list(cfg.views.geometry)
                frames = np.stack([src.frames(ep, v)[t] for v in views])[None]
                fresh = teacher.features(frames)[0]
                cov_now = {s: np.stack([patch_coverage(relevance_masks(ann, masks, v)[s][t], teacher.grid_map(*masks.shapes[v])).reshape(-1) for v in views]) for s in SCOPES}
                pooled = {s: geometry_target(dumped[None], cov[s][None])["target"][0] for s in SCOPES}
            else:
                v = cfg.views.motion
                fresh = teacher.features(src.frames(ep, v)[clip_frames(t, cfg.horizon, cfg.clip_frames)])
                cov_now = {s: patch_coverage(relevance_masks(ann, masks, v)[s][t], teacher.grid_map(*masks.shapes[v])).reshape(-1) for s in SCOPES}
                pooled = {s: motion_target(dumped[None], cov[s][None], np.ones(1, bool))["target"][0] for s in SCOPES}
            stored = reader.get(ep_i, t)
            res["teacher_max_abs_diff"] = float(np.abs(fresh - dumped).max())
            res["coverage_max_abs_diff"] = float(max(np.abs(cov_now[s] - cov[s]).max() for s in SCOPES))
            res["target_max_abs_diff"] = float(max(np.abs(pooled[s] - stored[f"{branch}_{s}"]).max() for s in SCOPES))
            res["ok"] = res["teacher_max_abs_diff"] <= atol and res["coverage_max_abs_diff"] <= 1e-6 and res["target_max_abs_diff"] <= atol
            results.append(res)
    ok = bool(results) and all(r["ok"] for r in results)
    lines = [f"audit {release}: {'OK' if ok else 'FAILED'} ({sum(r['ok'] for r in results)}/{len(results)} rows)"]
    for r in results:
        if "error" in r:
            lines.append(f"  [FAIL] {r['branch']} episode {r['episode']} frame {r['frame']}: {r['error']}")
        else:
            lines.append(f"  [{'ok' if r['ok'] else 'FAIL'}] {r['branch']} episode {r['episode']} frame {r['frame']}: teacher {r['teacher_max_abs_diff']:.2g}, "
                         f"coverage {r['coverage_max_abs_diff']:.2g}, target {r['target_max_abs_diff']:.2g} (max abs diff)")
    if not results:
        lines.append("  no audit rows configured: set stages.geometry.audit.rows / stages.motion.audit.rows and rerun")
    return {"ok": ok, "rows": results, "text": "\n".join(lines)}
