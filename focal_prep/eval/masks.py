"""Entity-mask metrics against reference masks (pure: numpy; no files).

Per (view, entity) track, over the frames where the prediction or the reference is not empty
(frames where both are empty are right and carry no information): IoU per frame, its mean and
5th percentile, and the frames where exactly one of the two is empty. Identity (MOT-style):
per predicted track and frame, the reference entity it overlaps best with IoU >= ``min_iou``;
an *identity switch* is a change of that entity from one matched frame to the next, a *wrong
identity frame* one where it is not the track's own entity. QA flags are scored per track
against what the reference shows: a track is *bad* when its mean IoU is below ``bad_iou`` or
it switches identity; precision = flagged and bad / flagged, recall = flagged and bad / bad.

API: ``iou_per_frame``, ``track_metrics``, ``identity``, ``identity_metrics``,
``flag_scores``, ``episode_mask_metrics``, ``summarize_masks``.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

MIN_IOU = 0.5  # a track "covers" a reference entity from this IoU on
BAD_IOU = 0.5  # a track whose mean IoU is below this is bad (what QA should have flagged)


def iou_per_frame(pred: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """float [T]: IoU of each frame; NaN where both masks are empty."""
    p, r = pred.reshape(pred.shape[0], -1), ref.reshape(ref.shape[0], -1)
    inter = np.logical_and(p, r).sum(axis=1)
    union = np.logical_or(p, r).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / np.maximum(union, 1), np.nan)


def track_metrics(pred: np.ndarray, ref: np.ndarray) -> dict[str, Any]:
    """IoU statistics of one track and its empty/non-empty disagreements."""
    iou = iou_per_frame(pred, ref)
    seen = ~np.isnan(iou)
    pe = ~pred.reshape(pred.shape[0], -1).any(axis=1)
    re = ~ref.reshape(ref.shape[0], -1).any(axis=1)
    v = iou[seen]
    return {
        "frames": int(pred.shape[0]), "frames_compared": int(seen.sum()),
        "mean_iou": float(v.mean()) if v.size else None,
        "p5_iou": float(np.percentile(v, 5)) if v.size else None,
        "pred_empty_ref_not": int((pe & ~re).sum()), "ref_empty_pred_not": int((re & ~pe).sum()),
    }


def identity(pred: Sequence[np.ndarray], ref: Sequence[np.ndarray], min_iou: float = MIN_IOU) -> list[dict[str, Any]]:
    """Per predicted track i: ``best`` (per frame the reference index it covers best with
    IoU >= min_iou, -1 none), ``switches`` and ``wrong_identity_frames`` (best != i)."""
    n = len(pred)
    ious = np.stack([np.stack([iou_per_frame(pred[i], ref[j]) for j in range(len(ref))], axis=1) for i in range(n)]) if n and len(ref) else None
    out = []
    for i in range(n):
        if ious is None:
            out.append({"best": [], "switches": 0, "wrong_identity_frames": 0})
            continue
        m = np.nan_to_num(ious[i], nan=0.0)  # [T, n_ref]
        nonempty = pred[i].reshape(pred[i].shape[0], -1).any(axis=1)
        best = np.where(nonempty & (m.max(axis=1) >= min_iou), m.argmax(axis=1), -1)
        matched = best[best >= 0]
        switches = int((matched[1:] != matched[:-1]).sum()) if matched.size > 1 else 0
        out.append({"best": best.tolist(), "switches": switches, "wrong_identity_frames": int(((best >= 0) & (best != i)).sum())})
    return out


def identity_metrics(pred: Sequence[np.ndarray], truth: Sequence[np.ndarray], min_iou: float = MIN_IOU) -> dict[str, Any]:
    """Over a set of tracks (track i is entity i): mean IoU over the frames where either is
    not empty, identity switches, wrong-identity frames, and the share of frames with the
    entity visible that its own track covers with IoU >= min_iou (``correct_identity_rate``)."""
    ious, visible, correct = [], 0, 0
    for p, t in zip(pred, truth):
        iou = iou_per_frame(p, t)
        ious.append(iou[~np.isnan(iou)])
        vis = t.reshape(t.shape[0], -1).any(axis=1)
        visible += int(vis.sum())
        correct += int((np.nan_to_num(iou) >= min_iou)[vis].sum())
    ids = identity(pred, truth, min_iou)
    allv = np.concatenate(ious) if ious else np.zeros(0)
    return {"mean_iou": float(allv.mean()) if allv.size else 1.0, "id_switches": int(sum(x["switches"] for x in ids)),
            "wrong_identity_frames": int(sum(x["wrong_identity_frames"] for x in ids)),
            "correct_identity_rate": correct / visible if visible else 1.0}


def flag_scores(flagged: Mapping[Any, bool], bad: Mapping[Any, bool]) -> dict[str, Any]:
    """Precision and recall of QA flags over the same keys (None where undefined)."""
    keys = set(flagged) & set(bad)
    tp = sum(1 for k in keys if flagged[k] and bad[k])
    fp = sum(1 for k in keys if flagged[k] and not bad[k])
    fn = sum(1 for k in keys if bad[k] and not flagged[k])
    return {"tracks": len(keys), "flagged": tp + fp, "bad": tp + fn, "true_positives": tp,
            "precision": tp / (tp + fp) if tp + fp else None, "recall": tp / (tp + fn) if tp + fn else None}


def episode_mask_metrics(pred: Mapping[tuple[str, str], np.ndarray], ref: Mapping[tuple[str, str], np.ndarray], views: Sequence[str],
                         entities: Sequence[str], flags: Mapping[tuple[str, str], list[str]] | None = None,
                         min_iou: float = MIN_IOU, bad_iou: float = BAD_IOU) -> dict[str, Any]:
    """Per ``"view/entity"``: ``track_metrics``, identity switches and wrong-identity frames
    (against every entity of the reference in that view), QA flags and whether the track is bad."""
    out: dict[str, Any] = {}
    for v in views:
        preds = [pred[(v, e)] for e in entities]
        refs = [ref[(v, e)] for e in entities]
        for e, p, r, ident in zip(entities, preds, refs, identity(preds, refs, min_iou)):
            m = track_metrics(p, r)
            m["id_switches"], m["wrong_identity_frames"] = ident["switches"], ident["wrong_identity_frames"]
            m["flags"] = list((flags or {}).get((v, e), []))
            m["bad"] = bool((m["mean_iou"] is not None and m["mean_iou"] < bad_iou) or ident["switches"] > 0)
            out[f"{v}/{e}"] = m
    return out


def summarize_masks(per_episode: Mapping[Any, Mapping[str, dict[str, Any]]], iou_values: Mapping[str, Sequence[np.ndarray]] | None = None) -> dict[str, Any]:
    """Per ``"view/entity"`` over episodes and in total: frame-weighted mean IoU, 5th
    percentile (from ``iou_values``, the per-frame IoUs, when given), empty disagreements,
    identity switches, and the QA flags' precision / recall over every (episode, track)."""
    tracks: dict[str, dict[str, Any]] = {}
    flagged, bad = {}, {}
    for ep, per in per_episode.items():
        for key, m in per.items():
            t = tracks.setdefault(key, {"episodes": 0, "frames_compared": 0, "_iou_sum": 0.0, "pred_empty_ref_not": 0, "ref_empty_pred_not": 0,
                                        "id_switches": 0, "wrong_identity_frames": 0, "flagged": 0, "bad": 0})
            t["episodes"] += 1
            t["frames_compared"] += m["frames_compared"]
            t["_iou_sum"] += (m["mean_iou"] or 0.0) * m["frames_compared"]
            for k in ("pred_empty_ref_not", "ref_empty_pred_not", "id_switches", "wrong_identity_frames"):
                t[k] += m[k]
            t["flagged"] += bool(m["flags"])
            t["bad"] += m["bad"]
            flagged[(ep, key)], bad[(ep, key)] = bool(m["flags"]), m["bad"]
    total = {"frames_compared": 0, "_iou_sum": 0.0, "pred_empty_ref_not": 0, "ref_empty_pred_not": 0, "id_switches": 0, "wrong_identity_frames": 0}
    for key, t in tracks.items():
        for k in total:
            total[k] += t[k]
        t["mean_iou"] = t.pop("_iou_sum") / t["frames_compared"] if t["frames_compared"] else None
        vals = np.concatenate(list(iou_values[key])) if iou_values and iou_values.get(key) else np.zeros(0)
        t["p5_iou"] = float(np.percentile(vals, 5)) if vals.size else None
    total["mean_iou"] = total.pop("_iou_sum") / total["frames_compared"] if total["frames_compared"] else None
    allv = [v for vs in (iou_values or {}).values() for v in vs]
    allc = np.concatenate(allv) if allv else np.zeros(0)
    total["p5_iou"] = float(np.percentile(allc, 5)) if allc.size else None
    total["episodes"] = len(per_episode)
    return {"tracks": dict(sorted(tracks.items())), "total": total, "qa_flags": flag_scores(flagged, bad)}
