"""``focal-prep audit``: re-run the teacher on chosen rows and compare with the cache and the release.

For every row listed in ``stages.<branch>.audit.rows`` (the list enters no fingerprint: adding
a row re-runs nothing) the audit

1. re-runs the teacher on that frame (geometry: all views jointly) or clip (motion),
2. recomputes the frame's atoms and their coverage from the cached masks and compares the
   masses with the cached ones (exact geometry: 1e-9),
3. compares the fresh per-atom sums with the cached sums (teacher tolerance, below),
4. re-pools the release's row from the cached sums and the annotation (1e-6 relative), and
   pools the fresh dense features directly over each scope's union mask (teacher tolerance).

Differences are relative to the larger magnitude: ``max|a - b| / max|b|``. The teacher
tolerance follows the precision the release's teacher ran at (its identity's
``resolved_precision``, recorded in the manifest): fp32 1e-5, fp16 5e-3, bf16 2e-2 (8 mantissa
bits: a value rounds by up to 2^-9 = 2e-3, and a re-run on another GPU or batch size may
reorder its reductions); ``--rtol`` overrides it. A rejected annotation, or a flagged one no
reviewer accepted, has no subtask or task target: the fresh pooling of those scopes is empty
too, as in the pool stage.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..config import load_run_config
from ..errors import FocalPrepError
from ..math.atoms import frame_atom_coverage, select_atoms, sum_atoms
from ..math.coverage import patch_coverage
from ..math.pooling import geometry_target, geometry_target_from_sums, motion_target, motion_target_from_sums
from ..math.schedule import clip_complete, clip_frames
from ..stages.annotation_files import read_annotation, relevance_masks
from ..stages.common import SCOPES, read_atoms, read_masks
from ..stages.pool import annotation_usable, scope_bits
from ..teachers import make_geometry_teacher, make_motion_teacher, teacher_features
from ..teachers.base import with_resolved_paths
from .reader import ReleaseReader

TEACHER_RTOL = {"float32": 1e-5, "float16": 5e-3, "bfloat16": 2e-2, "fp32": 1e-5, "fp16": 5e-3, "bf16": 2e-2}


def teacher_rtol(release_identity: dict[str, Any] | None, teacher: Any) -> float:
    """The teacher tolerance for a release: the precision its teacher ran at (the manifest's
    identity), else what the teacher declares, else bf16's (the loosest)."""
    for ident in (release_identity or {}, teacher.identity()):
        dt = (ident.get("resolved_precision") or {}).get("dtype") or ident.get("compute_dtype")
        if dt in TEACHER_RTOL:
            return TEACHER_RTOL[dt]
    return TEACHER_RTOL["bf16"]
CACHE_RTOL = 1e-6
COVERAGE_ATOL = 1e-9


def rel_diff(a: np.ndarray, b: np.ndarray) -> float:
    """max|a - b| / max|b| (0 when both are zero)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    scale = max(float(np.abs(b).max(initial=0.0)), float(np.abs(a).max(initial=0.0)))
    return float(np.abs(a - b).max(initial=0.0)) / scale if scale > 0 else 0.0


def _numpy(x: Any) -> np.ndarray:
    if type(x).__module__.startswith("torch"):
        return x.detach().float().cpu().numpy()
    return np.asarray(x, np.float32)


def audit_release(release: Path, config: Path, rows: int | None = None, rtol: float | None = None) -> dict[str, Any]:
    from ..engine import build_plan
    from ..sources import source_for

    cfg = load_run_config(config)
    plan = build_plan(cfg, until="pool")
    reader = ReleaseReader(release, scopes=SCOPES, raw=True)
    import json

    recorded = json.loads((Path(release) / "manifest.json").read_text()).get("teachers", {})
    src = source_for(cfg)
    eps = {e.episode_index: e for e in plan.episodes}
    results: list[dict[str, Any]] = []
    for branch in ("geometry", "motion"):
        params = getattr(cfg.stages, branch)
        todo = [tuple(r) for r in params.audit.rows][: rows if rows is not None else None]
        if not todo:
            continue
        tp = with_resolved_paths(params.teacher, cfg)
        teacher = make_geometry_teacher(tp) if branch == "geometry" else make_motion_teacher(tp)
        tol = rtol if rtol is not None else teacher_rtol(recorded.get(branch), teacher)
        for ep_i, t in todo:
            res: dict[str, Any] = {"branch": branch, "episode": ep_i, "frame": t, "teacher_rtol": tol}
            try:
                res |= _audit_row(cfg, plan, src, reader, eps, teacher, branch, int(ep_i), int(t), tol)
            except FocalPrepError as e:
                res |= {"ok": False, "error": str(e)}
            results.append(res)
    ok = bool(results) and all(r["ok"] for r in results)
    lines = [f"audit {release}: {'OK' if ok else 'FAILED'} ({sum(r['ok'] for r in results)}/{len(results)} rows)"]
    for r in results:
        if "error" in r:
            lines.append(f"  [FAIL] {r['branch']} episode {r['episode']} frame {r['frame']}: {r['error']}")
        else:
            lines.append(f"  [{'ok' if r['ok'] else 'FAIL'}] {r['branch']} episode {r['episode']} frame {r['frame']}: cached sums {r['sums_rel_diff']:.2g}, "
                         f"fresh target {r['fresh_target_rel_diff']:.2g} (teacher rtol {r['teacher_rtol']:g}); coverage {r['coverage_max_abs_diff']:.2g}, "
                         f"re-pooled {r['cached_target_rel_diff']:.2g}")
    if not results:
        lines.append("  no audit rows configured: set stages.geometry.audit.rows / stages.motion.audit.rows")
    return {"ok": ok, "rows": results, "text": "\n".join(lines)}


def _audit_row(cfg, plan, src, reader, eps, teacher, branch: str, ep_i: int, t: int, tol: float) -> dict[str, Any]:
    if ep_i not in eps:
        raise FocalPrepError(f"audit row ({ep_i}, {t}): episode {ep_i} is not in the dataset")
    ep = eps[ep_i]
    if not 0 <= t < ep.length:
        raise FocalPrepError(f"audit row ({ep_i}, {t}): episode {ep_i} has frames 0..{ep.length - 1}")

    def unit(stage: str) -> Path:
        u = next(u for u in plan.units[stage] if u.episode == ep_i)
        if u.status != "cached":
            raise FocalPrepError(f"stage {stage} of episode {ep_i} is not computed for this config ({u.reason}); run `focal-prep run` first")
        return plan.store.unit_dir(stage, u.unit, u.fingerprint)

    ann, masks, atoms = read_annotation(unit("annotate")), read_masks(unit("masks")), read_atoms(unit(branch))
    views = list(cfg.views.geometry) if branch == "geometry" else [cfg.views.motion]
    if branch == "geometry":
        fresh = _numpy(teacher_features(teacher, np.stack([src.frames(ep, v)[t] for v in views])[None]))[0]  # [V, P, D]
    else:
        if not clip_complete(ep.length, cfg.horizon, cfg.clip_frames)[t]:
            raise FocalPrepError(f"audit row ({ep_i}, {t}): the motion clip of frame {t} runs past the episode (no teacher features)")
        fresh = _numpy(teacher_features(teacher, src.frames(ep, views[0])[clip_frames(t, cfg.horizon, cfg.clip_frames)]))[None]  # [1, P, D]
    sums_diff, mass_diff = 0.0, 0.0
    for vi, v in enumerate(views):
        codes, cov = frame_atom_coverage(masks.frame_codes(v, t), teacher.grid_map(*masks.shapes[v]))
        sel = (atoms.frame == t) & (atoms.view == vi)
        if not np.array_equal(atoms.code[sel], codes):
            raise FocalPrepError(f"episode {ep_i} frame {t} view {v}: cached atoms {atoms.code[sel].tolist()} are not the masks' {codes.tolist()}")
        sums_diff = max(sums_diff, rel_diff(cov @ fresh[vi].astype(np.float64), atoms.sums[sel]))
        mass_diff = max(mass_diff, float(np.abs(cov.sum(axis=1) - atoms.mass[sel]).max(initial=0.0)))
    stored = reader.get(ep_i, t)
    bits = scope_bits(ann, masks.entities, ep.length, ep_i)
    cached_diff, fresh_diff = 0.0, 0.0
    rel = {v: relevance_masks(ann, masks, v) for v in views}
    usable = annotation_usable(ann)
    for s in SCOPES:
        row = (atoms.frame == t)
        sel = row & select_atoms(atoms.code, bits[s][atoms.frame])
        num, mass = sum_atoms(atoms.view.astype(np.int64), atoms.sums, atoms.mass, sel, len(views))
        w = np.stack([patch_coverage(rel[v][s][t] if usable or s == "full" else np.zeros_like(rel[v][s][t]), teacher.grid_map(*masks.shapes[v])).reshape(-1)
                      for v in views])
        if branch == "geometry":
            again = geometry_target_from_sums(num[None], mass[None])["target"][0]
            direct = geometry_target(fresh[None], w[None])["target"][0]
        else:
            again = motion_target_from_sums(num, mass, np.ones(1, bool))["target"][0]
            direct = motion_target(fresh, w, np.ones(1, bool))["target"][0]
        cached_diff = max(cached_diff, rel_diff(again, stored[f"{branch}_{s}"]))
        fresh_diff = max(fresh_diff, rel_diff(direct, stored[f"{branch}_{s}"]))
    ok = sums_diff <= tol and fresh_diff <= tol and mass_diff <= COVERAGE_ATOL and cached_diff <= CACHE_RTOL
    return {"sums_rel_diff": sums_diff, "coverage_max_abs_diff": mass_diff, "cached_target_rel_diff": cached_diff, "fresh_target_rel_diff": fresh_diff, "ok": ok}
