"""Keyframe re-detection, one-to-one track association and tracking QA (pure: numpy + scipy).

The model-backed sources (``grounded_sam2``) plug a detector and a video propagator into
``track_episode``; the benchmark and the tests plug in simulated ones (``synthetic``), so the
same association code is measured against ground truth.

Tracks are the episode's entities: track ``i`` is entity ``i`` for the whole episode, so an
entity that is occluded (its mask empty at a keyframe) keeps its track and is *re-acquired* by
label when a detection of its phrase reappears; it never becomes a new object.

The propagated mask is the identity's evidence; re-detections at keyframes are corrections of
it. At each keyframe k > 0, before matching:

* a track whose mask *jumped* over the last window (reappeared after a gap, or moved, to a place
  that does not overlap its last box, or reappeared on another track's mask: SAM 2 latching onto
  a neighbour when its target stays hidden) is lost from the jump on: those frames are cleared
  (``jump_frame``; the last window is checked at the end too);
* two visible tracks on one object: the one whose phrase fits the label of the detection on
  them less is dropped (lost) and flagged as a track switch (``drop_duplicates``).

Then the detections are matched one-to-one to the tracks (Hungarian algorithm on a score matrix):

* a visible track may take a detection that overlaps its mask's box by ``min_iou`` (IoU, or
  ``overlap_weight`` x intersection over the smaller box, for partly occluded objects) *and* holds
  ``min_mask_coverage`` of its propagated mask's pixels (mask gating), or, when the mask drifted
  off, a detection whose label fits it best lying inside its box grown by ``grow``; score = IoU +
  ``label_weight`` x label similarity + ``proximity_weight`` x closeness. A match whose label fits
  another track better (a swapped label, or a mask drifted onto a neighbour) is no correction:
  the track goes on with its own propagated mask and is flagged (``switch``), so a label never
  re-assigns a visible track;
* only a lost track (empty mask) is re-acquired: by a detection whose label resembles its phrase
  by ``min_label_similarity``, or that lies where the track was last confirmed (box IoU
  ``min_iou``) with a label that fits no other track better, and that overlaps no visible track;
  score = ``label_weight`` x similarity + ``last_seen_weight`` x IoU with the last-seen box.
  Hysteresis: a re-acquisition by label alone (not where the track was last seen) must be seen at
  the same place on ``hysteresis`` keyframes in a row, so a lone false positive takes nothing.

A matched track is re-prompted with the detection's box (this corrects propagation drift and
re-acquires lost objects); an unmatched visible track is re-prompted with its own propagated
mask (the track continues); an unmatched lost track stays empty until a later keyframe. When
a track is (re-)acquired at keyframe k > 0, it is also propagated *backward* from k over the
previous window (from the keyframe before its first sighting when hysteresis deferred it),
filling the frames where it was empty.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

Box = tuple[float, float, float, float]  # x0, y0, x1, y1 in pixels (x1, y1 exclusive)


@dataclass(frozen=True)
class Detection:
    box: Box
    score: float
    label: str


@dataclass(frozen=True)
class Prompt:
    """What a propagator is told about one track at a window's anchor frame."""

    box: Box | None = None
    mask: np.ndarray | None = None  # bool [H, W]


# propagate(start, end, prompts {track: Prompt}, reverse) -> {track: bool [end-start+1, H, W]}
# (frame start..end inclusive; a forward window is prompted at `start`, a reverse one at `end`)
Propagate = Callable[[int, int, dict[int, Prompt], bool], dict[int, np.ndarray]]
Detect = Callable[[int], list[Detection]]


@dataclass(frozen=True)
class AssociationParams:
    min_iou: float = 0.3
    label_weight: float = 0.5
    min_label_similarity: float = 0.5
    duplicate_iou: float = 0.5
    overlap_weight: float = 1.0  # intersection-over-smaller-box counts this much toward the gate
    last_seen_weight: float = 1.0  # re-acquisition: IoU with the box where the track was last seen
    min_mask_coverage: float = 0.5  # a detection corrects a visible track only if its box holds this share of the propagated mask
    jump_overlap: float = 0.1  # a mask that reappears (or moves) overlapping its last box by less than this jumped objects
    hysteresis: int = 2  # keyframes in a row a label-only re-acquisition must be seen at the same place
    clear_jumps: bool = True  # frames after a track's mask jumped to another object are cleared (False: plain propagation)
    grow: float = 0.5  # a drifted visible track may take a detection of its label inside its box grown by this share of its size each side
    proximity_weight: float = 0.25


@dataclass(frozen=True)
class QAParams:
    near_full_fraction: float = 0.9
    area_jump_ratio: float = 0.6  # |a_t - a_t-1| / max(a_t, a_t-1) above this is a jump
    min_area_px: int = 16  # jumps between masks smaller than this are noise
    low_score: float = 0.4


# ----------------------------------------------------------------------------- geometry


def box_of(mask: np.ndarray) -> Box | None:
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return None
    return (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))


def box_iou(a: Box | None, b: Box | None) -> float:
    if a is None or b is None:
        return 0.0
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def _grow(b: Box | None, f: float) -> Box | None:
    if b is None:
        return None
    dx, dy = f * (b[2] - b[0]), f * (b[3] - b[1])
    return (b[0] - dx, b[1] - dy, b[2] + dx, b[3] + dy)


def box_overlap(a: Box | None, b: Box | None) -> float:
    """Intersection over the smaller box: tolerant of a partly occluded object whose visible
    box shrank inside its track's box, which IoU alone would reject."""
    if a is None or b is None:
        return 0.0
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    small = min((a[2] - a[0]) * (a[3] - a[1]), (b[2] - b[0]) * (b[3] - b[1]))
    return float(iw * ih / small) if small > 0 else 0.0


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def overlap_fraction(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over the smaller mask (two drifting copies of one object overlap mostly)."""
    small = min(a.sum(), b.sum())
    return float(np.logical_and(a, b).sum() / small) if small else 0.0


def _words(text: str) -> set[str]:
    return set(re.findall(r"[a-z0-9]+", text.lower()))


def label_similarity(label: str, phrase: str) -> float:
    """Word-set Jaccard similarity of a detector label and an entity's phrase (GroundingDINO
    returns the matched words of the prompt, lower-cased, sometimes a partial phrase)."""
    a, b = _words(label), _words(phrase)
    return len(a & b) / len(a | b) if a | b else 0.0


# ----------------------------------------------------------------------------- association


@dataclass
class Match:
    detection: int
    track: int
    iou: float
    label_similarity: float
    switch: bool  # the detection's label fits another track's phrase better


def mask_in_box(mask: np.ndarray, box: Box) -> float:
    """Share of a mask's pixels inside a box (how much of the tracked object a detection holds)."""
    total = mask.sum()
    if not total:
        return 0.0
    h, w = mask.shape
    x0, y0 = max(0, int(np.floor(box[0]))), max(0, int(np.floor(box[1])))
    x1, y1 = min(w, int(np.ceil(box[2]))), min(h, int(np.ceil(box[3])))
    return float(mask[y0:y1, x0:x1].sum() / total) if x1 > x0 and y1 > y0 else 0.0


def associate(detections: Sequence[Detection], track_boxes: Sequence[Box | None], phrases: Sequence[str], params: AssociationParams,
              last_boxes: Sequence[Box | None] | None = None, track_masks: Sequence[np.ndarray] | None = None) -> list[Match]:
    """One-to-one matching of detections to tracks (see the module docstring for the rules).
    ``last_boxes``: where each lost track was last seen (objects rarely move far while hidden);
    ``track_masks``: the propagated masks, whose pixels a detection must hold to correct a track."""
    nd, nt = len(detections), len(track_boxes)
    if nd == 0 or nt == 0:
        return []
    iou = np.array([[box_iou(d.box, tb) for tb in track_boxes] for d in detections])
    ov = np.array([[box_overlap(d.box, tb) for tb in track_boxes] for d in detections])
    near = np.maximum(iou, params.overlap_weight * ov)  # gate: IoU, or a box mostly inside the other
    lab = np.array([[label_similarity(d.label, p) for p in phrases] for d in detections])
    visible = np.array([tb is not None for tb in track_boxes])
    if track_masks is not None:  # mask gating: the detection holds most of the propagated mask
        cover = np.array([[mask_in_box(m, d.box) if tb is not None else 0.0 for m, tb in zip(track_masks, track_boxes)] for d in detections])
        near = np.where(cover >= params.min_mask_coverage, near, 0.0)
    # a detection on a visible track is that track's: it never re-acquires a lost one
    on_visible = (near[:, visible] >= params.min_iou).any(axis=1) if visible.any() else np.zeros(nd, bool)
    # the label fits this track at least as well as any other
    other_best = np.array([[max((lab[d, o] for o in range(nt) if o != t), default=0.0) for t in range(nt)] for d in range(nd)])
    label_ok = (lab >= params.min_label_similarity) & (lab >= other_best)
    # a drifted track: a detection with its label close by (inside its box grown by ``grow`` of its size each side)
    grown = np.array([[box_overlap(d.box, _grow(tb, params.grow)) for tb in track_boxes] for d in detections])
    close = label_ok & (grown >= 0.5)
    last = np.zeros((nd, nt))
    if last_boxes is not None:
        last = np.array([[box_iou(d.box, lb) for lb in last_boxes] for d in detections])
    # by place only when the label fits no other track better (a detection labelled as another entity never takes a lost track)
    reacquire = ((lab >= params.min_label_similarity) | ((last >= params.min_iou) & (other_best <= lab))) & ~on_visible[:, None]
    allowed = np.where(visible[None, :], (near >= params.min_iou) | close, reacquire)
    score = np.where(visible[None, :], iou + params.label_weight * lab + params.proximity_weight * grown,
                     params.label_weight * lab + params.last_seen_weight * last)
    score = np.where(allowed, score, -1.0)
    rows, cols = _max_assignment(score)
    out = []
    for d, t in zip(rows, cols):
        if not allowed[d, t]:
            continue
        best_other = max((lab[d, o] for o in range(nt) if o != t), default=0.0)
        out.append(Match(int(d), int(t), float(iou[d, t]), float(lab[d, t]), switch=bool(best_other > lab[d, t])))
    return sorted(out, key=lambda m: m.track)


def drop_duplicates(track_masks: Sequence[np.ndarray], track_boxes: Sequence[Box | None], detections: Sequence[Detection], phrases: Sequence[str], params: AssociationParams) -> list[int]:
    """Tracks to drop because another track covers the same object and fits the label of the
    detection on it better (see the module docstring)."""
    drop: set[int] = set()
    n = len(track_boxes)
    for a in range(n):
        for b in range(a + 1, n):
            if a in drop or b in drop or track_boxes[a] is None or track_boxes[b] is None:
                continue
            if overlap_fraction(track_masks[a], track_masks[b]) < params.duplicate_iou:
                continue
            on = [d for d in detections if max(box_iou(d.box, track_boxes[a]), box_iou(d.box, track_boxes[b])) >= params.min_iou]
            if not on:
                continue
            best = max(on, key=lambda d: d.score)
            la, lb = label_similarity(best.label, phrases[a]), label_similarity(best.label, phrases[b])
            if la != lb:
                drop.add(b if la > lb else a)
    return sorted(drop)


def _max_assignment(score: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from scipy.optimize import linear_sum_assignment

    return linear_sum_assignment(-score)


# ----------------------------------------------------------------------------- the tracking loop


@dataclass
class KeyframeEvent:
    frame: int
    track: int
    kind: str  # "matched" | "missed" | "acquired" | "switch"
    score: float = 0.0


@dataclass
class TrackResult:
    masks: list[np.ndarray]  # per track, bool [T, H, W]
    events: list[KeyframeEvent] = field(default_factory=list)
    keyframes: list[int] = field(default_factory=list)


def keyframes_for(n_frames: int, interval: int, extra: Sequence[int] = ()) -> list[int]:
    """Frame 0, every ``interval`` frames, and any extra frames (e.g. subtask starts)."""
    ks = set(range(0, n_frames, max(1, interval))) | {int(k) for k in extra if 0 <= k < n_frames}
    return sorted(ks)


def jump_frame(track: np.ndarray, others: Sequence[np.ndarray], start: int, end: int, params: AssociationParams) -> int | None:
    """The first frame in start..end where a track's mask moved to another object: it reappeared
    after a gap, or moved, to a place that does not overlap its last box (by ``jump_overlap``),
    or it reappeared on another track's mask (by ``duplicate_iou``). That is the propagator
    latching onto another object (SAM 2 does when its target stays hidden); from there on the
    mask is no evidence of the track's identity. None: it stayed on one object."""
    last, gap = None, False
    for f in range(start, end + 1):
        b = box_of(track[f])
        if b is None:
            gap = last is not None
            continue
        if last is not None and box_overlap(b, last) < params.jump_overlap:
            return f
        if gap and any(o[f].any() and overlap_fraction(track[f], o[f]) >= params.duplicate_iou for o in others):
            return f
        last, gap = b, False
    return None


def track_episode(
    n_frames: int,
    shape: tuple[int, int],
    phrases: Sequence[str],
    keyframes: Sequence[int],
    detect: Detect,
    propagate: Propagate,
    params: AssociationParams = AssociationParams(),
    backward: bool = True,
) -> TrackResult:
    """Masks for every track over ``n_frames`` frames, processed one window (keyframe to the
    next keyframe, inclusive) at a time, so a propagator needs only one window of frames."""
    h, w = shape
    nt = len(phrases)
    masks = [np.zeros((n_frames, h, w), bool) for _ in range(nt)]
    ks = sorted(set(keyframes) | {0})
    res = TrackResult(masks, keyframes=ks)
    confirmed: list[Box | None] = [None] * nt  # box of each track's last matched detection
    pending: list[tuple[Box, int, int] | None] = [None] * nt  # deferred label-only re-acquisition: (box, times seen, first keyframe index)
    for i, k in enumerate(ks):
        end = ks[i + 1] if i + 1 < len(ks) else n_frames - 1
        predicted = [box_of(masks[t][k]) if i > 0 else None for t in range(nt)]
        if i > 0 and params.clear_jumps:  # the propagated mask is the identity's evidence only while it stayed on one object
            for t in range(nt):
                others = [masks[o] for o in range(nt) if o != t]
                f = jump_frame(masks[t], others, ks[i - 1], k, params) if predicted[t] is not None else None
                if f is not None:  # the frames after the jump show another object: they are cleared, the track is lost
                    masks[t][f : k + 1] = False
                    predicted[t] = None
                    res.events.append(KeyframeEvent(k, t, "switch"))
        dets = detect(k)
        for t in drop_duplicates([masks[t][k] for t in range(nt)], predicted, dets, phrases, params):
            predicted[t] = None
            res.events.append(KeyframeEvent(k, t, "switch"))
        last_seen = [confirmed[t] if predicted[t] is None else None for t in range(nt)]
        matches = associate(dets, predicted, phrases, params, last_seen, [masks[t][k] for t in range(nt)])
        prompts: dict[int, Prompt] = {}
        matched = {m.track: m for m in matches}
        back_from: dict[int, int] = {}  # re-acquired track -> index of the keyframe its backward fill starts from
        for t in range(nt):
            m = matched.get(t)
            deferred = False
            if m is not None and predicted[t] is None and i > 0:
                d = dets[m.detection]
                by_place = last_seen[t] is not None and box_iou(d.box, last_seen[t]) >= params.min_iou
                back_from[t] = i - 1
                if not by_place:  # hysteresis: a re-acquisition by label alone must be seen again at the same place
                    prev = pending[t]
                    again = prev is not None and box_iou(prev[0], d.box) >= params.min_iou
                    pending[t] = (d.box, prev[1] + 1, prev[2]) if again and prev is not None else (d.box, 1, i)
                    if pending[t][1] < params.hysteresis:
                        m, deferred = None, True
                    else:  # seen since keyframe pending[t][2]: fill back from the one before it
                        back_from[t] = max(0, pending[t][2] - 1)
            if not deferred:
                pending[t] = None
            if m is not None and m.switch and predicted[t] is not None:
                # the detection sits where the track is, but its label says it is another entity: a
                # swapped label, or a mask drifted onto a neighbour. Neither is a correction: the track
                # goes on with its own propagated mask, and the conflict is flagged.
                res.events.append(KeyframeEvent(k, t, "switch", dets[m.detection].score))
                m = None
            if m is not None:
                d = dets[m.detection]
                prompts[t] = Prompt(box=d.box)
                confirmed[t] = d.box
                kind = "acquired" if predicted[t] is None else "matched"
                res.events.append(KeyframeEvent(k, t, kind, d.score))
                if m.switch:
                    res.events.append(KeyframeEvent(k, t, "switch", d.score))
            else:
                res.events.append(KeyframeEvent(k, t, "missed"))
                if predicted[t] is not None:
                    prompts[t] = Prompt(mask=masks[t][k].copy())
        if backward and i > 0:
            back = {t: Prompt(box=p.box) for t, p in prompts.items() if p.box is not None and predicted[t] is None}
            for j in sorted({back_from.get(t, i - 1) for t in back}):  # one reverse window per start keyframe
                start = ks[j]
                for t, m in propagate(start, k, {t: p for t, p in back.items() if back_from.get(t, i - 1) == j}, True).items():
                    empty = ~masks[t][start : k + 1].reshape(k + 1 - start, -1).any(axis=1)
                    masks[t][start : k + 1][empty] = m[empty]
        if prompts:
            for t, m in propagate(k, end, prompts, False).items():
                masks[t][k : end + 1] = m
        for t in range(nt):
            if t not in prompts:  # a lost track stays empty over this window
                masks[t][k : end + 1] = False
    if ks and params.clear_jumps:  # the last window has no keyframe after it: its jumps are cleared all the same
        for t in range(nt):
            f = jump_frame(masks[t], [masks[o] for o in range(nt) if o != t], ks[-1], n_frames - 1, params)
            if f is not None:
                masks[t][f:] = False
                res.events.append(KeyframeEvent(ks[-1], t, "switch"))
    return res


# ----------------------------------------------------------------------------- QA


def track_qa(mask: np.ndarray, events: Sequence[KeyframeEvent], n_keyframes: int, params: QAParams) -> dict:
    """QA figures and flags for one (view, entity) track: ``flags`` lists what needs review."""
    t = mask.shape[0]
    px = mask.reshape(t, -1).sum(axis=1).astype(np.int64)
    frac = px / max(1, mask.shape[1] * mask.shape[2])
    prev, cur = px[:-1], px[1:]
    big = np.maximum(prev, cur)
    jumps = (np.nonzero((big >= params.min_area_px) & (np.abs(cur - prev) > params.area_jump_ratio * np.maximum(big, 1)))[0] + 1).tolist()
    scores = [e.score for e in events if e.kind in ("matched", "acquired")]
    low = sorted({e.frame for e in events if e.kind in ("matched", "acquired") and e.score < params.low_score})
    switches = sorted({e.frame for e in events if e.kind == "switch"})
    near_full = np.nonzero(frac >= params.near_full_fraction)[0].tolist()
    qa = {
        "empty_rate": float(np.mean(px == 0)) if t else 1.0,
        "near_full_frames": near_full,
        "area_jump_frames": jumps,
        "track_switch_frames": switches,
        "low_score_keyframes": low,
        "detected_keyframes": len(scores),
        "keyframes": n_keyframes,
        "mean_detection_score": float(np.mean(scores)) if scores else 0.0,
    }
    flags = []
    if not scores:
        flags.append("never_detected")
    if t and (px == 0).all():
        flags.append("empty")
    if near_full:
        flags.append("near_full")
    if jumps:
        flags.append("area_jump")
    if switches:
        flags.append("track_switch")
    if low:
        flags.append("low_score")
    qa["flags"] = flags
    return qa


def episode_track_qa(result: TrackResult, entities: Sequence[str], params: QAParams) -> dict[str, dict]:
    return {
        e: track_qa(result.masks[i], [ev for ev in result.events if ev.track == i], len(result.keyframes), params)
        for i, e in enumerate(entities)
    }
