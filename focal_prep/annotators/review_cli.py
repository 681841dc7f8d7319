"""``focal-prep review CONFIG``: list, decide, draw and QA the annotations of a run.

Reads the annotate stage's unit outputs (the current fingerprint's, else the newest earlier one,
shown as stale), never recomputes them; decisions go to the review file the config names
(``stages.annotate.review``) and take effect on the next ``focal-prep run``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..config import RunConfig, load_run_config
from ..errors import ConfigError
from .base import AnnotationRecord


def unit_output(plan: Any, stage: str, episode: int, filename: str) -> tuple[Path, bool] | None:
    """(the unit folder holding ``filename`` for this episode, stale?): the current
    fingerprint's, else the newest earlier one (stale: the config, a decision or an upstream
    output changed since, or its upstream has yet to run, so that its fingerprint is not known
    yet), else None (the stage never ran for it)."""
    u = plan.unit(stage, episode)
    if u.fingerprint:  # "" while pending on upstream units
        d = plan.store.unit_dir(stage, u.unit, u.fingerprint)
        if (d / filename).exists():
            return d, False
    parent = plan.store.unit_parent(stage, u.unit)
    older = sorted((p for p in parent.glob(f"*/{filename}") if not p.parent.name.startswith(".")), key=lambda p: p.stat().st_mtime) if parent.exists() else []
    return (older[-1].parent, True) if older else None


def load_annotations(cfg: RunConfig) -> dict[int, tuple[AnnotationRecord, bool]]:
    """episode -> (its annotation record, stale?) from the unit store."""
    from ..engine import build_plan
    from ..stages.annotation_files import ANNOTATION_FILE, read_annotation

    plan = build_plan(cfg, until="annotate")
    assert plan.store is not None
    out: dict[int, tuple[AnnotationRecord, bool]] = {}
    for u in plan.units.get("annotate", []):
        found = unit_output(plan, "annotate", u.episode, ANNOTATION_FILE)
        if found is not None:
            out[u.episode] = (read_annotation(found[0]), found[1])
    return out


def _episode(cfg: RunConfig, episode: int):
    """The dataset's episode of that index, or a ConfigError naming it."""
    from ..sources import source_for

    eps = {e.episode_index: e for e in source_for(cfg).episodes()}
    if episode not in eps:
        raise ConfigError(f"--episode {episode}: episode {episode} is not in the dataset {cfg.path(cfg.dataset.root)} (it has {len(eps)} episodes)")
    return eps[episode]


def _parse_starts(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        try:
            out.append(int(part.strip()))
        except ValueError:
            raise ConfigError(f"--edit-starts: {part.strip()!r} is not a frame index (expected e.g. '0,24,59,83')") from None
    return out


def _check_edit(cfg: RunConfig, episode: int, entry: dict[str, Any]) -> None:
    """The edit is validated now (``review.check_edit``), not on the next run."""
    from ..errors import DataError
    from ..stages.common import task_spec_for
    from .review import check_edit

    ep = _episode(cfg, episode)
    try:
        check_edit(entry, task_spec_for(cfg, ep), episode, ep.length)
    except DataError as e:
        raise ConfigError(f"--edit-starts/--edit-entities for episode {episode}: {e.bare_message}") from None


def _reference(cfg: RunConfig, ground_truth: str | None, episodes: list[int]) -> tuple[dict[int, list[int]], str]:
    if ground_truth:
        try:
            gt = json.loads(Path(ground_truth).read_text(encoding="utf-8"))
            if not isinstance(gt, dict) or not isinstance(gt.get("episodes", {}), dict):
                raise ValueError("expected {'episodes': {index: [{'start': frame, ...}, ...]}}")
            starts = {int(k): [int(r["start"]) for r in v] for k, v in gt.get("episodes", {}).items() if int(k) in episodes}
        except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as e:
            raise ConfigError(f"{ground_truth}: cannot read the ground-truth annotation file: {e}") from None
        return starts, f"ground truth {ground_truth}"
    from ..config import GripperEventsParams
    from ..sources import source_for
    from ..stages.common import task_spec_for
    from .gripper_events import GripperEventsAnnotator

    p = cfg.stages.annotate
    # the annotator's own gripper signal: a VLM's snapping signal, the gripper-events annotator's params
    gp = getattr(p, "gripper", None) or (p if isinstance(p, GripperEventsParams) else GripperEventsParams())
    src = source_for(cfg)
    ann = GripperEventsAnnotator(gp)
    ref = {}
    for ep in src.episodes():
        if ep.episode_index in episodes:
            ref[ep.episode_index] = ann.annotate(src, ep, task_spec_for(cfg, ep)).starts
    return ref, "the gripper-events heuristic"


def _line(ep: int, rec: AnnotationRecord, stale: bool) -> str:
    v = rec.validation
    state = "FLAGGED" if v.get("flagged") else ("ok" if v.get("ok", True) else "invalid")
    parts = [f"episode {ep}: {state}, review {rec.review_state}" + (f" ({v['review']})" if v.get("review") else "") + (" [stale]" if stale else "")]
    if v.get("flagged"):
        parts.append(f"    reason: {v.get('reason')}")
    for s in rec.subtasks:
        parts.append(f"    {s.index}: frames {s.start:4d}-{s.end:<4d} {s.description!r} {s.entities}")
    if rec.repairs:
        parts.append(f"    repairs: {'; '.join(rec.repairs)}")
    return "\n".join(parts)


def review_command(args: Any) -> int:
    if getattr(args, "serve", False):
        return _serve(args)
    cfg = load_run_config(args.config)
    p = cfg.stages.annotate
    if p is None:
        raise ConfigError(f"{cfg.source_path}: no `stages.annotate` to review")
    review_path = cfg.path(p.review) if p.review is not None else None
    decision = "accept" if args.accept else "reject" if args.reject else "edit" if args.edit_starts else None
    if decision is not None:
        from .review import write_review_entry

        if review_path is None:
            raise ConfigError(f"{cfg.source_path}: stages.annotate.review names no review file to write")
        if args.episode is None:
            raise ConfigError("--accept/--reject/--edit-starts need --episode N")
        if args.edit_entities and decision != "edit":
            raise ConfigError("--edit-entities goes with --edit-starts (an edit); accept and reject keep the entities")
        _episode(cfg, args.episode)
        entry: dict[str, Any] = {"decision": decision}
        if decision == "edit":
            entry["starts"] = _parse_starts(args.edit_starts)
            if args.edit_entities:
                entry["entities"] = [[e.strip() for e in grp.split(",") if e.strip()] for grp in args.edit_entities.split(";")]
            _check_edit(cfg, args.episode, entry)
        if args.note:
            entry["note"] = args.note
        write_review_entry(review_path, args.episode, entry)
        print(f"{review_path}: episode {args.episode} -> {decision}; run `focal-prep run {args.config}` to apply it")
        return 0
    if args.tolerance < 0:
        raise ConfigError(f"--tolerance must be 0 or more frames (got {args.tolerance})")
    if args.episode is not None:
        _episode(cfg, args.episode)
    anns = load_annotations(cfg)
    if not anns:
        print(f"no annotations yet: run `focal-prep run {args.config} --until annotate`")
        return 1
    if args.qa:
        from .review import describe_qa, qa_report

        ref, against = _reference(cfg, args.ground_truth, sorted(anns))
        rep = qa_report({e: r.starts for e, (r, _) in anns.items()}, ref, against, tolerance=args.tolerance,
                        flags={e: bool(r.validation.get("flagged")) for e, (r, _) in anns.items()})
        print(json.dumps(rep, indent=2) if args.json else describe_qa(rep))
        return 0
    if args.sheets:
        _write_sheets(cfg, anns, args.episode)
    shown = 0
    for ep, (rec, stale) in sorted(anns.items()):
        if args.episode is not None and ep != args.episode:
            continue
        if args.all or args.episode is not None or rec.review_state == "unreviewed" or rec.validation.get("flagged"):
            print(_line(ep, rec, stale))
            shown += 1
    n_flag = sum(bool(r.validation.get("flagged")) for r, _ in anns.values())
    n_unrev = sum(r.review_state == "unreviewed" for r, _ in anns.values())
    print(f"{len(anns)} episodes annotated: {n_flag} flagged, {n_unrev} unreviewed" + (f"; review file {review_path}" if review_path else ""))
    return 0


def _serve(args: Any) -> int:
    """``--serve``: the review page (focal_prep.review_app); decisions go to the same file."""
    import os

    clash = [f for f, on in (("--accept", args.accept), ("--reject", args.reject), ("--edit-starts", args.edit_starts), ("--qa", args.qa),
                             ("--sheets", args.sheets), ("--json", args.json), ("--episode", args.episode is not None)) if on]
    if clash:
        raise ConfigError(f"--serve does not combine with {', '.join(clash)}: the page lists every episode and makes the decisions itself")
    if not 0 <= args.port <= 65535:
        raise ConfigError(f"--port must be 0..65535 (got {args.port})")
    from ..review_app.server import TOKEN_ENV, check_bind

    token = args.token or os.environ.get(TOKEN_ENV) or None
    check_bind(args.host, token)  # before the dataset is opened
    try:
        import starlette  # noqa: F401
        import uvicorn  # noqa: F401
    except ImportError as e:
        raise ConfigError(f"the review page needs the `review` extra: pip install 'focal-prep[review]' ({e})") from None
    from ..review_app.server import serve

    cfg = load_run_config(args.config)
    return serve(cfg, host=args.host, port=args.port, token=token, ground_truth=args.ground_truth, tolerance=args.tolerance, verbose=args.verbose > 0)


def _write_sheets(cfg: RunConfig, anns: dict[int, tuple[AnnotationRecord, bool]], only: int | None) -> None:
    """A PNG per episode with its current boundaries, under <output_root>/review/."""
    from ..sources import source_for
    from .contact_sheet import make_tiles, sample_frame_indices, write_review_png

    from ..config import VLMAnnotatorParams

    p = cfg.stages.annotate
    v = p if isinstance(p, VLMAnnotatorParams) else None
    views = list(v.views) if v else [cfg.views.motion]
    src = source_for(cfg)
    out = cfg.path(cfg.output_root) / "review"
    for ep in src.episodes():
        if ep.episode_index not in anns or (only is not None and ep.episode_index != only):
            continue
        rec = anns[ep.episode_index][0]
        idx = sample_frame_indices(ep.length, ep.fps, v.sample_fps if v else 2.0, v.max_frames if v else 48)
        idx = sorted(set(idx) | set(rec.starts))  # every boundary frame gets its own tile
        tiles = make_tiles({k: src.frames(ep, k) for k in views}, idx, v.tile_size if v else 128)
        path = write_review_png(out / f"ep_{ep.episode_index:06d}.png", tiles, idx, rec.starts, 8)
        print(f"wrote {path}")
