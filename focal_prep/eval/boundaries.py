"""Subtask-boundary metrics (pure: numpy + scipy; no files).

A segmentation of an episode is its ordered subtask starts (the first is frame 0), each with
its description and entity set. Metrics of a predicted segmentation against a true one:

* boundary error in frames: the boundaries (starts after frame 0) are paired one-to-one by an
  optimal assignment minimising the total |predicted - true| (for two segmentations of the
  same task this pairs boundary i with boundary i); mean, median and max of |error|;
* boundary precision / recall / F1 at a tolerance of ``k`` frames: a predicted boundary is a
  hit when it is paired with a true boundary at most ``k`` frames away, each true boundary
  taking at most one predicted boundary (maximum one-to-one matching by
  ``scipy.optimize.linear_sum_assignment``, never greedy, so one true boundary cannot be
  credited twice and a near miss cannot steal another's match);
* per-frame accuracy of the subtask text and of the entity set (frames where the prediction
  says the same description / exactly the same entities as the truth).

Totals pool boundaries and frames over episodes (micro averages), so a long episode counts as
much as its frames and boundaries. The API is ``Segmentation``, ``match_boundaries``,
``boundary_scores``, ``episode_metrics`` and ``summarize``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np

TOLERANCES = (1, 3, 5)


@dataclass(frozen=True)
class Segmentation:
    """One episode's subtasks: ``starts[i]`` is where subtask i begins (``starts[0] == 0``)."""

    length: int
    starts: tuple[int, ...]
    descriptions: tuple[str, ...] = ()
    entities: tuple[frozenset[str], ...] = ()

    @classmethod
    def of(cls, length: int, starts: Sequence[int], descriptions: Sequence[str] = (), entities: Sequence[Iterable[str]] = ()) -> "Segmentation":
        return cls(int(length), tuple(int(s) for s in starts), tuple(descriptions), tuple(frozenset(e) for e in entities))

    @property
    def boundaries(self) -> list[int]:
        """Starts after frame 0 (frame 0 always starts the first subtask: not a boundary)."""
        return [s for s in self.starts if s > 0]

    def subtask_of_frames(self) -> np.ndarray:
        """int [length]: index of the subtask each frame is in."""
        return np.searchsorted(np.asarray(self.starts), np.arange(self.length), side="right") - 1


def _assignment(cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from scipy.optimize import linear_sum_assignment

    return linear_sum_assignment(cost)


def match_boundaries(pred: Sequence[int], true: Sequence[int], tolerance: float | None = None) -> list[tuple[int, int]]:
    """Optimal one-to-one pairs (index into ``pred``, index into ``true``).

    Without a tolerance: a minimum-total-|error| assignment of min(len) pairs. With one: the
    largest set of pairs at most ``tolerance`` apart (ties broken by the smaller total error)."""
    p, t = np.asarray(pred, float), np.asarray(true, float)
    if p.size == 0 or t.size == 0:
        return []
    cost = np.abs(p[:, None] - t[None, :])
    if tolerance is None:
        rows, cols = _assignment(cost)
        return [(int(r), int(c)) for r, c in zip(rows, cols)]
    allowed = cost <= tolerance
    # a disallowed pair costs more than any set of allowed pairs: the assignment first
    # maximises the number of allowed pairs, then minimises their total error
    big = (float(tolerance) + 1.0) * (min(p.size, t.size) + 1)
    rows, cols = _assignment(np.where(allowed, cost, big))
    return [(int(r), int(c)) for r, c in zip(rows, cols) if allowed[r, c]]


def boundary_scores(pred: Sequence[int], true: Sequence[int], tolerances: Sequence[int] = TOLERANCES) -> dict[str, Any]:
    """Signed errors of the optimally paired boundaries, their |error| statistics, and
    hits / precision / recall / F1 at each tolerance (``"f1@3"``...). Empty sides score 1.0
    when both are empty (nothing to find, nothing claimed), else 0.0."""
    pairs = match_boundaries(pred, true)
    errors = [int(pred[i]) - int(true[j]) for i, j in sorted(pairs, key=lambda ij: ij[1])]
    a = np.abs(np.asarray(errors, float))
    out: dict[str, Any] = {
        "predicted": len(pred), "true": len(true), "errors": errors,
        "mean_abs_error": float(a.mean()) if a.size else None,
        "median_abs_error": float(np.median(a)) if a.size else None,
        "max_abs_error": int(a.max()) if a.size else None,
    }
    for k in tolerances:
        hits = len(match_boundaries(pred, true, k))
        out[f"hits@{k}"] = hits
        out |= _prf(hits, len(pred), len(true), f"@{k}")
    return out


def _prf(hits: int, n_pred: int, n_true: int, suffix: str) -> dict[str, float]:
    precision = hits / n_pred if n_pred else (1.0 if n_true == 0 else 0.0)
    recall = hits / n_true if n_true else (1.0 if n_pred == 0 else 0.0)
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {f"precision{suffix}": precision, f"recall{suffix}": recall, f"f1{suffix}": f1}


def frame_accuracy(pred: Segmentation, true: Segmentation) -> dict[str, Any]:
    """Frames whose predicted subtask text / entity set equals the truth's (over the shorter
    length when the two disagree on it; ``frames`` says how many were compared)."""
    n = min(pred.length, true.length)
    sp, st = pred.subtask_of_frames()[:n], true.subtask_of_frames()[:n]
    text = ent = None
    if pred.descriptions and true.descriptions:
        dp, dt = np.asarray(pred.descriptions, object)[sp], np.asarray(true.descriptions, object)[st]
        text = int((dp == dt).sum())
    if pred.entities and true.entities:
        ent = int(sum(pred.entities[a] == true.entities[b] for a, b in zip(sp.tolist(), st.tolist())))
    return {"frames": n, "text_correct_frames": text, "entity_correct_frames": ent,
            "text_accuracy": text / n if text is not None and n else None,
            "entity_accuracy": ent / n if ent is not None and n else None}


def episode_metrics(pred: Segmentation, true: Segmentation, tolerances: Sequence[int] = TOLERANCES) -> dict[str, Any]:
    """Boundary scores and per-frame accuracies of one episode."""
    return {"pred_starts": list(pred.starts), "true_starts": list(true.starts), "length": true.length,
            **boundary_scores(pred.boundaries, true.boundaries, tolerances), **frame_accuracy(pred, true)}


def summarize(per_episode: dict[Any, dict[str, Any]], tolerances: Sequence[int] = TOLERANCES) -> dict[str, Any]:
    """Pooled totals of ``episode_metrics`` results: |error| statistics over every paired
    boundary, precision / recall / F1 from the summed hits, frame-weighted accuracies."""
    errs = np.abs(np.asarray([e for m in per_episode.values() for e in m["errors"]], float))
    n_pred = sum(m["predicted"] for m in per_episode.values())
    n_true = sum(m["true"] for m in per_episode.values())
    out: dict[str, Any] = {
        "episodes": len(per_episode), "boundaries_predicted": n_pred, "boundaries_true": n_true, "paired": int(errs.size),
        "mean_abs_error": float(errs.mean()) if errs.size else None,
        "median_abs_error": float(np.median(errs)) if errs.size else None,
        "max_abs_error": int(errs.max()) if errs.size else None,
    }
    for k in tolerances:
        hits = sum(m[f"hits@{k}"] for m in per_episode.values())
        out[f"hits@{k}"] = hits
        out |= _prf(hits, n_pred, n_true, f"@{k}")
    frames = sum(m["frames"] for m in per_episode.values())
    out["frames"] = frames
    for what in ("text", "entity"):
        vals = [m[f"{what}_correct_frames"] for m in per_episode.values()]
        out[f"{what}_accuracy"] = sum(vals) / frames if frames and vals and all(v is not None for v in vals) else None
    return out

