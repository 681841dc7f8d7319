"""``focal-prep eval annotations | masks``: read a run's caches (never recompute them) and score
them against ground truth or another run's caches, with ``boundaries`` / ``masks``.

Only the units of the config's *current* fingerprints are read: an episode whose unit is not
cached (not run yet, or stale after a config change) is an error naming the command to run,
never an old result scored in silence.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ..config import RunConfig, load_run_config
from ..errors import ConfigError, DataError
from .boundaries import TOLERANCES, Segmentation, episode_metrics, summarize


# ----------------------------------------------------------------------------- reading caches


def _current_units(cfg: RunConfig, stage: str, episodes: list[int] | None) -> tuple[dict[int, Path], Any]:
    """episode -> the unit folder of its current fingerprint (excluded episodes left out); a
    missing one is a ConfigError."""
    from ..engine import build_plan

    plan = build_plan(cfg, stage=stage, episodes=episodes)
    assert plan.store is not None
    out, missing = {}, []
    for u in plan.units.get(stage, []):
        if u.status == "excluded":  # on_bad_episode: exclude: no output to score (the run's report says why)
            continue
        if u.pending:  # its upstream has not run: its output cannot be in the cache
            missing.append(u.episode)
            continue
        d = plan.store.unit_dir(stage, u.unit, u.fingerprint)
        if (d / "record.json").exists():
            out[u.episode] = d
        else:
            missing.append(u.episode)
    if missing:
        sel = ",".join(map(str, missing[:20]))
        raise ConfigError(f"{cfg.source_path}: {stage} of episodes {missing[:20]}{' ...' if len(missing) > 20 else ''} is not in the cache "
                          f"(not run yet, or stale after a change): run `focal-prep run {cfg.source_path} --stage {stage} --episodes {sel}` first")
    return out, plan


def load_annotations(cfg: RunConfig, episodes: list[int] | None = None) -> dict[int, Any]:
    """episode -> its AnnotationRecord from the annotate stage's current cache."""
    from ..stages.annotation_files import read_annotation

    if cfg.stages.annotate is None:
        raise ConfigError(f"{cfg.source_path}: no `stages.annotate`: nothing to evaluate")
    dirs, _ = _current_units(cfg, "annotate", episodes)
    return {ep: read_annotation(d) for ep, d in sorted(dirs.items())}


def segmentation_of(rec: Any) -> Segmentation:
    return Segmentation.of(rec.length, rec.starts, [s.description for s in rec.subtasks], [s.entities for s in rec.subtasks])


def read_ground_truth(path: Path, cfg: RunConfig, lengths: dict[int, int], tasks: dict[int, str]) -> dict[int, Segmentation]:
    """A manual-annotation file (docs/annotations.md) as segmentations of the episodes in
    ``lengths``; a subtask's entities default to the task manifest's, as the manual annotator's."""
    from ..annotators.manual import FORMAT
    from ..stages.common import task_manifest

    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DataError("ground-truth file not found", file=str(path)) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DataError(f"cannot read the ground-truth file: {e}", file=str(path)) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT or not isinstance(data.get("episodes"), dict):
        raise DataError(f"expected a manual-annotation file ({{'format': {FORMAT!r}, 'episodes': {{index: [{{'start': frame, ...}}]}}}})", file=str(path), field="format")
    man = task_manifest(cfg)
    out: dict[int, Segmentation] = {}
    for key, rows in data["episodes"].items():
        try:
            ep = int(key)
        except ValueError:
            raise DataError(f"episode key {key!r} is not an episode index", file=str(path), field=f"episodes.{key}") from None
        if ep not in lengths:
            continue
        if not isinstance(rows, list) or not rows or not all(isinstance(r, dict) for r in rows):
            raise DataError("an episode's entry must be a non-empty list of {'start': frame, 'description': ...}", file=str(path), episode=ep)
        spec = man.for_task(tasks[ep]) if man is not None else None
        starts, descs, ents = [], [], []
        for i, r in enumerate(rows):
            s = r.get("start")
            if not isinstance(s, int) or isinstance(s, bool) or not 0 <= s < lengths[ep]:
                raise DataError(f"subtask {i}: 'start' must be a frame of the episode (0..{lengths[ep] - 1}), got {s!r}", file=str(path), episode=ep, field="start")
            if starts and s <= starts[-1]:
                raise DataError(f"subtask {i} starts at frame {s}, not after frame {starts[-1]}", file=str(path), episode=ep, frame=s, field="start")
            starts.append(s)
            descs.append(str(r.get("description", "")))
            default = spec.subtasks[i].entities if spec is not None and i < len(spec.subtasks) else []
            ents.append(list(r.get("entities", default)))
        if starts[0] != 0:
            raise DataError(f"the first subtask starts at frame {starts[0]}, not 0", file=str(path), episode=ep, field="start")
        out[ep] = Segmentation.of(lengths[ep], starts, descs, ents)
    return out


def _annotator_name(cfg: RunConfig) -> str:
    p = cfg.stages.annotate
    return getattr(p, "annotator", "none") if p is not None else "none"


# ----------------------------------------------------------------------------- eval annotations


def evaluate_annotations(cfg: RunConfig, *, ground_truth: Path | None = None, against: RunConfig | None = None,
                         episodes: list[int] | None = None, tolerances=TOLERANCES) -> dict[str, Any]:
    """The full result (what ``--json`` prints): per episode and in total."""
    if (ground_truth is None) == (against is None):
        raise ConfigError("eval annotations needs exactly one of --ground-truth FILE and --against CONFIG2")
    recs = load_annotations(cfg, episodes)
    pred = {ep: segmentation_of(r) for ep, r in recs.items()}
    if ground_truth is not None:
        truth = read_ground_truth(ground_truth, cfg, {e: r.length for e, r in recs.items()}, {e: r.task for e, r in recs.items()})
        reference = {"kind": "ground truth", "file": str(ground_truth)}
        ref_recs: dict[int, Any] = {}
    else:
        assert against is not None
        ref_recs = load_annotations(against, episodes)
        truth = {ep: segmentation_of(r) for ep, r in ref_recs.items()}
        reference = {"kind": "annotations", "config": str(against.source_path), "annotator": _annotator_name(against)}
    common = sorted(set(pred) & set(truth))
    per: dict[str, Any] = {}
    for ep in common:
        if pred[ep].length != truth[ep].length:
            raise DataError(f"the prediction has {pred[ep].length} frames, the reference {truth[ep].length}: not the same episode", episode=ep)
        r = recs[ep]
        per[str(ep)] = {**episode_metrics(pred[ep], truth[ep], tolerances), "flagged": bool(r.validation.get("flagged")),
                        "review_state": r.review_state, "pred_descriptions": list(pred[ep].descriptions), "true_descriptions": list(truth[ep].descriptions)}
    total = summarize(per, tolerances)
    total["flagged"] = sum(m["flagged"] for m in per.values())
    total["rejected"] = sum(m["review_state"] == "rejected" for m in per.values())
    if ref_recs:
        total["reference_flagged"] = sum(bool(ref_recs[e].validation.get("flagged")) for e in common)
        total["reference_rejected"] = sum(ref_recs[e].review_state == "rejected" for e in common)
    return {"what": "annotations", "prediction": {"config": str(cfg.source_path), "annotator": _annotator_name(cfg)}, "reference": reference,
            "tolerances": list(tolerances), "episodes": per, "total": total,
            "only_in_prediction": sorted(set(pred) - set(truth)), "only_in_reference": sorted(set(truth) - set(pred))}


def _f(v: Any, fmt: str = ".2f") -> str:
    return "-" if v is None else format(v, fmt)


def describe_annotations(res: dict[str, Any]) -> str:
    ref = res["reference"]
    against = f"ground truth {ref['file']}" if ref["kind"] == "ground truth" else f"{ref['config']} ({ref['annotator']})"
    tols = res["tolerances"]
    lines = [f"{res['prediction']['config']} ({res['prediction']['annotator']}) against {against}",
             f"  {'episode':>7}  {'|err| mean':>10} {'median':>6} {'max':>4}  " + " ".join(f"{'F1@' + str(k):>6}" for k in tols)
             + f"  {'text acc':>8} {'entity acc':>10}  flags"]
    rows = list(res["episodes"].items()) + [("total", res["total"])]
    for ep, m in rows:
        flag = ("FLAGGED " if m.get("flagged") is True else "") + (f"{m['review_state']}" if m.get("review_state") == "rejected" else "")
        if ep == "total":
            flag = f"{m['flagged']} flagged, {m['rejected']} rejected"
        lines.append(f"  {ep:>7}  {_f(m['mean_abs_error']):>10} {_f(m['median_abs_error'], '.1f'):>6} {_f(m['max_abs_error'], 'd'):>4}  "
                     + " ".join(f"{_f(m['f1@' + str(k)]):>6}" for k in tols)
                     + f"  {_f(m['text_accuracy'], '.3f'):>8} {_f(m['entity_accuracy'], '.3f'):>10}  {flag}")
    if res["only_in_prediction"] or res["only_in_reference"]:
        lines.append(f"  episodes on one side only: prediction {res['only_in_prediction']}, reference {res['only_in_reference']}")
    return "\n".join(lines)


def annotations_command(args: Any) -> int:
    from ..cli import parse_episodes

    cfg = load_run_config(args.config)
    if args.report:
        require_report_extra()
    against = load_run_config(args.against) if args.against else None
    res = evaluate_annotations(cfg, ground_truth=Path(args.ground_truth) if args.ground_truth else None, against=against,
                               episodes=parse_episodes(args.episodes))
    if args.report:
        from .report import annotation_report

        res["report"] = str(annotation_report(Path(args.report), res))
    print(json.dumps(res, indent=2) if args.json else describe_annotations(res) + (f"\nreport: {res['report']}" if args.report else ""))
    return 0


# ----------------------------------------------------------------------------- eval masks


def evaluate_masks(cfg: RunConfig, reference: RunConfig, *, episodes: list[int] | None = None, min_iou: float = 0.5, bad_iou: float = 0.5,
                   keep_series: bool = False) -> dict[str, Any]:
    """``eval masks`` of ``cfg``'s masks against ``reference``'s, per episode and in total."""
    from ..stages.common import read_masks
    from .masks import episode_mask_metrics, iou_per_frame, summarize_masks

    dirs, _ = _current_units(cfg, "masks", episodes)
    ref_dirs, _ = _current_units(reference, "masks", episodes)
    per: dict[int, Any] = {}
    series: dict[str, list[np.ndarray]] = {}
    per_frame: dict[tuple[int, str], np.ndarray] = {}
    for ep in sorted(set(dirs) & set(ref_dirs)):
        pm, rm = read_masks(dirs[ep]), read_masks(ref_dirs[ep])
        if pm.length != rm.length:
            raise DataError(f"{pm.length} frames of masks against {rm.length} in the reference: not the same episode", episode=ep)
        views = [v for v in pm.shapes if v in rm.shapes]
        for v in views:
            if pm.shapes[v] != rm.shapes[v]:
                raise DataError(f"masks are {pm.shapes[v]} in view {v!r}, the reference's {rm.shapes[v]}", episode=ep, field=v)
        entities = [e for e in pm.entities if e in rm.entities]
        if not entities or not views:
            continue
        qa_path = dirs[ep] / "qa.json"
        qa = json.loads(qa_path.read_text()) if qa_path.exists() else {}
        flags = {}
        for v in views:
            for e in entities:
                q = qa.get(v, {}).get(e, {})
                flags[(v, e)] = list(q.get("source", {}).get("flags", [])) + (["near_full"] if q.get("near_full_frames") else [])
        p = {(v, e): pm.get(v, e) for v in views for e in entities}
        r = {(v, e): rm.get(v, e) for v in views for e in entities}
        per[ep] = episode_mask_metrics(p, r, views, entities, {k: sorted(set(f)) for k, f in flags.items()}, min_iou, bad_iou)
        for (v, e) in p:
            iou = iou_per_frame(p[(v, e)], r[(v, e)])
            series.setdefault(f"{v}/{e}", []).append(iou[~np.isnan(iou)])
            per_frame[(ep, f"{v}/{e}")] = iou
    summary = summarize_masks(per, series)
    res = {"what": "masks", "prediction": {"config": str(cfg.source_path), "source": cfg.stages.masks.source},
           "reference": {"config": str(reference.source_path), "source": reference.stages.masks.source},
           "min_iou": min_iou, "bad_iou": bad_iou, "episodes": {str(k): v for k, v in per.items()}, **summary,
           "only_in_prediction": sorted(set(dirs) - set(ref_dirs)), "only_in_reference": sorted(set(ref_dirs) - set(dirs))}
    if keep_series:
        res["_per_frame_iou"] = per_frame
        res["_mask_dirs"] = (dirs, ref_dirs)
    return res


def describe_masks(res: dict[str, Any]) -> str:
    lines = [f"{res['prediction']['config']} ({res['prediction']['source']}) against {res['reference']['config']} ({res['reference']['source']})",
             f"  {'view/entity':<28} {'mean IoU':>8} {'p5 IoU':>7} {'pred empty':>10} {'ref empty':>9} {'ID sw':>5} {'wrong ID':>8} {'flagged':>7} {'bad':>4}"]
    for key, t in res["tracks"].items():
        lines.append(f"  {key:<28} {_f(t['mean_iou'], '.3f'):>8} {_f(t['p5_iou'], '.3f'):>7} {t['pred_empty_ref_not']:>10} {t['ref_empty_pred_not']:>9} "
                     f"{t['id_switches']:>5} {t['wrong_identity_frames']:>8} {t['flagged']:>7} {t['bad']:>4}")
    t = res["total"]
    lines.append(f"  {'total':<28} {_f(t['mean_iou'], '.3f'):>8} {_f(t['p5_iou'], '.3f'):>7} {t['pred_empty_ref_not']:>10} {t['ref_empty_pred_not']:>9} "
                 f"{t['id_switches']:>5} {t['wrong_identity_frames']:>8}")
    q = res["qa_flags"]
    lines.append(f"  QA flags against the reference: {q['flagged']} of {q['tracks']} tracks flagged, {q['bad']} bad "
                 f"(mean IoU < {res['bad_iou']} or an identity switch); precision {_f(q['precision'])}, recall {_f(q['recall'])}")
    return "\n".join(lines)


def masks_command(args: Any) -> int:
    from ..cli import parse_episodes

    cfg = load_run_config(args.config)
    if args.report:
        require_report_extra()
    ref = load_run_config(args.reference)
    for flag, v in (("--min-iou", args.min_iou), ("--bad-iou", args.bad_iou)):
        if not 0 < v <= 1:
            raise ConfigError(f"{flag} must be in (0, 1] (got {v})")
    res = evaluate_masks(cfg, ref, episodes=parse_episodes(args.episodes), min_iou=args.min_iou, bad_iou=args.bad_iou, keep_series=bool(args.report))
    if args.report:
        from .report import mask_report

        res["report"] = str(mask_report(Path(args.report), res, cfg, ref))
    res.pop("_per_frame_iou", None)
    res.pop("_mask_dirs", None)
    print(json.dumps(res, indent=2) if args.json else describe_masks(res) + (f"\nreport: {res['report']}" if args.report else ""))
    return 0


def require_report_extra() -> None:
    """``--report`` draws with matplotlib (the ``report`` extra): say so before any work."""
    import importlib.util

    if importlib.util.find_spec("matplotlib") is None:
        raise ConfigError("--report needs matplotlib, which is not installed: pip install 'focal-prep[report]'")
