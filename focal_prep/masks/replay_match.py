"""Pure functions of the ``replay`` mask source: episode matching by actions, frame alignment.

Episode matching: datasets that lost the link to their raw demos (openpi's LIBERO copy keeps
images and actions, no states) are matched to raw demos by a hash of the float32 action array
(exact match first), then by the nearest action sequence of the same shape (mean absolute
difference) under a threshold. Ambiguous (two raw demos equally close, or one raw demo claimed
twice) and unmatched episodes are reported, never guessed. ``ActionIndex`` hashes every raw
episode's actions once per run, so matching a dataset is linear in its episodes.

Alignment: the re-rendered RGB of a few sampled frames, at the states of the frame and of its
neighbours (shifts ``offset ± max_offset``), is compared with the dataset's stored frames by
*structure*, not by colour: the correlation of the two images' intensity gradients (grey,
slightly blurred). A renderer version, a lighting model, a video codec or a brightness/gamma
change of the dataset moves the colours but not the edges, so the right pairing stays close to
0 (distance = 1 - correlation); a shifted pairing is best at another shift; a wrong episode is
far at every shift and has no sharp optimum. ``sharpness`` measures that optimum on the sampled
frames where the scene moves: how much farther the stored frame is from the renders of the
neighbouring states than from its own, in units of how much those renders differ from each
other (about 1 for the right pairing, about 0 for a wrong one, negative for a shift).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

# ----------------------------------------------------------------------------- matching


def action_hash(actions: np.ndarray) -> str:
    """SHA-256 of the float32 little-endian action array with its shape."""
    a = np.ascontiguousarray(np.asarray(actions, dtype="<f4"))
    return hashlib.sha256(repr(a.shape).encode() + a.tobytes()).hexdigest()


def action_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Mean absolute difference of two action arrays; inf when their shapes differ."""
    a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
    if a.shape != b.shape:
        return float("inf")
    return float(np.abs(a - b).mean()) if a.size else 0.0


@dataclass
class EpisodeMatch:
    episode: int
    raw: str | None  # matched raw episode key, None when unmatched or ambiguous
    how: str  # "exact", "nearest", "unmatched", "ambiguous"
    distance: float
    candidates: list[str] = field(default_factory=list)  # the tied raw keys when ambiguous

    def as_dict(self) -> dict:
        return {"episode": self.episode, "raw": self.raw, "how": self.how, "distance": self.distance, "candidates": self.candidates}


class ActionIndex:
    """Every raw episode's actions, hashed once; lookups by hash, nearest among equal shapes."""

    def __init__(self, raw_actions: dict[str, np.ndarray]) -> None:
        self.actions = {k: np.asarray(a, np.float32) for k, a in raw_actions.items()}
        self.by_hash: dict[str, list[str]] = {}
        self.by_shape: dict[tuple, list[str]] = {}
        for k, a in self.actions.items():
            self.by_hash.setdefault(action_hash(a), []).append(k)
            self.by_shape.setdefault(a.shape, []).append(k)

    def __len__(self) -> int:
        return len(self.actions)

    def match(self, episode: int, actions: np.ndarray, threshold: float, tie_ratio: float = 1.5) -> EpisodeMatch:
        """An exact hash hit (unique), else the nearest raw episode of the same shape within
        ``threshold`` whose distance is clearly (``tie_ratio``) below the runner-up's."""
        acts = np.asarray(actions, np.float32)
        exact = self.by_hash.get(action_hash(acts), [])
        if len(exact) == 1:
            return EpisodeMatch(episode, exact[0], "exact", 0.0)
        if len(exact) > 1:
            return EpisodeMatch(episode, None, "ambiguous", 0.0, sorted(exact))
        same = self.by_shape.get(acts.shape, [])
        dist = sorted((action_distance(acts, self.actions[k]), k) for k in same)
        if not dist or dist[0][0] > threshold:
            return EpisodeMatch(episode, None, "unmatched", dist[0][0] if dist else float("inf"))
        best_d, best_k = dist[0]
        close = [k for d, k in dist if d <= threshold and d <= max(best_d * tie_ratio, 1e-12)]
        if len(close) > 1:
            return EpisodeMatch(episode, None, "ambiguous", best_d, sorted(close))
        return EpisodeMatch(episode, best_k, "nearest", best_d)

    def match_all(self, dataset_actions: dict[int, np.ndarray], threshold: float) -> dict[int, EpisodeMatch]:
        """Match every dataset episode; a raw episode claimed by several dataset episodes
        through a *nearest* match makes those ambiguous (an exact hit twice is a duplicated
        episode of the dataset, and pairing both with the same raw demo is right)."""
        out = {ep: self.match(ep, a, threshold) for ep, a in sorted(dataset_actions.items())}
        claimed: dict[str, list[int]] = {}
        for m in out.values():
            if m.raw is not None:
                claimed.setdefault(m.raw, []).append(m.episode)
        for m in out.values():
            if m.raw is not None and len(claimed[m.raw]) > 1 and any(out[e].how == "nearest" for e in claimed[m.raw]):
                m.candidates, m.raw, m.how = [m.raw], None, "ambiguous"
        return out


def match_one(episode: int, actions: np.ndarray, raw_actions: dict[str, np.ndarray], threshold: float, tie_ratio: float = 1.5) -> EpisodeMatch:
    """Match one dataset episode against raw episodes (builds a one-off index)."""
    return ActionIndex(raw_actions).match(episode, actions, threshold, tie_ratio)


def match_episodes(dataset_actions: dict[int, np.ndarray], raw_actions: dict[str, np.ndarray], threshold: float) -> list[EpisodeMatch]:
    """Match every dataset episode (see ``ActionIndex.match_all``)."""
    return list(ActionIndex(raw_actions).match_all(dataset_actions, threshold).values())


# ----------------------------------------------------------------------------- alignment


def mean_abs_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per frame mean absolute difference of uint8 images [T,H,W,C] (0..255)."""
    return np.abs(a.astype(np.int16) - b.astype(np.int16)).reshape(len(a), -1).mean(axis=1)


def psnr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per frame PSNR in dB (capped at 99 for identical frames)."""
    mse = ((a.astype(np.float64) - b.astype(np.float64)) ** 2).reshape(len(a), -1).mean(axis=1)
    return np.where(mse > 0, 10 * np.log10(255.0**2 / np.maximum(mse, 1e-12)), 99.0)


_BLUR = np.array([1, 4, 6, 4, 1], np.float32) / 16


def structure(frames: np.ndarray) -> np.ndarray:
    """Intensity gradients of uint8 RGB frames [N,H,W,3] -> float32 [N,2,H,W]: grey (Rec. 601),
    a 5-tap binomial blur (codec blocks and aliasing), central differences."""
    g = np.asarray(frames[..., :3], np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    n, h, w = g.shape
    p = np.pad(g, ((0, 0), (2, 2), (2, 2)), mode="edge")
    rows = sum(_BLUR[i] * p[:, :, i : i + w] for i in range(5))
    g = sum(_BLUR[i] * rows[:, i : i + h, :] for i in range(5))
    out = np.zeros((n, 2, h, w), np.float32)
    out[:, 0, :, 1:-1] = g[:, :, 2:] - g[:, :, :-2]
    out[:, 1, 1:-1, :] = g[:, 2:, :] - g[:, :-2, :]
    return out


def structure_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per frame 1 - correlation of two gradient fields from ``structure`` (0: the same edges;
    unchanged by a gain or offset of either image's intensity)."""
    a2, b2 = a.reshape(len(a), -1), b.reshape(len(b), -1)
    num = (a2 * b2).sum(axis=1, dtype=np.float64)
    den = np.sqrt((a2 * a2).sum(axis=1, dtype=np.float64) * (b2 * b2).sum(axis=1, dtype=np.float64))
    return 1.0 - np.where(den > 0, num / np.maximum(den, 1e-12), 0.0)


def sample_frames(n_frames: int, motion: np.ndarray, n: int) -> list[int]:
    """``n`` frames spread over the episode: in each of ``n`` equal bins the frame whose state
    moves most (``motion[t]``), so that shifts are visible where there is anything to see."""
    if n_frames <= n:
        return list(range(n_frames))
    edges = np.linspace(0, n_frames, n + 1).astype(int)
    return [int(lo + np.argmax(motion[lo:hi])) for lo, hi in zip(edges[:-1], edges[1:]) if hi > lo]


@dataclass
class AlignmentReport:
    offset: int  # best shift k: dataset frame t looks like the render of state t + k
    distance_by_offset: dict[int, float]  # k -> median structure distance over the sampled frames
    frames: list[int]  # the sampled dataset frames
    distance: list[float]  # per sampled frame, at the configured offset
    sharpness: float | None  # None when no sampled frame moves (a shift is not measurable)
    moving_frames: int  # sampled frames whose neighbouring renders differ (where sharpness is measured)
    mean_abs_diff: list[float]  # per sampled frame at the configured offset (colour; informational)
    psnr: list[float]
    kinematics: dict[str, float] = field(default_factory=dict)  # kinematics setting -> median distance at the offset

    def as_dict(self) -> dict:
        d, mad, ps = np.array(self.distance), np.array(self.mean_abs_diff), np.array(self.psnr)
        return {
            "best_offset": self.offset,
            "distance_by_offset": {str(k): round(v, 5) for k, v in sorted(self.distance_by_offset.items())},
            "distance": round(float(np.median(d)), 5) if d.size else None,
            "max_distance": round(float(d.max()), 5) if d.size else None,
            "sharpness": None if self.sharpness is None else round(self.sharpness, 4),
            "moving_frames": self.moving_frames,
            "frames": self.frames,
            "mean_abs_diff": round(float(mad.mean()), 4) if mad.size else None,
            "psnr_mean_db": round(float(ps.mean()), 3) if ps.size else None,
            "psnr_min_db": round(float(ps.min()), 3) if ps.size else None,
            "kinematics": {k: round(v, 5) for k, v in self.kinematics.items()},
        }


def frame_alignment(rendered: dict[int, np.ndarray], stored: dict[int, np.ndarray], offset: int, max_offset: int,
                    min_gain: float = 0.8, moving: float = 0.02) -> AlignmentReport:
    """Compare stored frames ``stored[t]`` (uint8 [H,W,3]) with renders of states
    ``rendered[s]`` at every shift k within ``max_offset`` of the configured ``offset`` (frame t
    against state t + k; pairs whose state was not rendered are skipped). The best shift must
    beat the configured offset's median distance by ``min_gain`` to count as different, so that
    noise never reports a spurious shift. A sampled frame counts as moving when the renders of
    its neighbouring states are at least ``moving`` apart from its own."""
    frames = sorted(stored)
    st = dict(zip(frames, structure(np.stack([stored[t] for t in frames]))))
    states = sorted(rendered)
    rs = dict(zip(states, structure(np.stack([rendered[s] for s in states]))))
    d: dict[int, dict[int, float]] = {}  # k -> t -> distance
    for k in range(offset - max_offset, offset + max_offset + 1):
        ts = [t for t in frames if t + k in rs]
        if ts:
            dist = structure_distance(np.stack([st[t] for t in ts]), np.stack([rs[t + k] for t in ts]))
            d[k] = dict(zip(ts, dist.tolist()))
    scores = {k: float(np.median(list(v.values()))) for k, v in d.items() if len(v) >= 1}
    best = min(scores, key=lambda k: (scores[k], abs(k - offset))) if scores else offset
    if offset in scores and scores[best] >= min_gain * scores[offset]:
        best = offset
    # sharpness at the configured offset, over the frames where the neighbouring renders move
    ratios = []
    for t in d.get(offset, {}):
        nb = [k for k in (offset - 1, offset + 1) if t in d.get(k, {})]
        if not nb:
            continue
        motion = min(float(structure_distance(rs[t + offset][None], rs[t + k][None])[0]) for k in nb)
        if motion >= moving:
            ratios.append((min(d[k][t] for k in nb) - d[offset][t]) / motion)
    at = sorted(d.get(offset, {}))
    mad = mean_abs_diff(np.stack([stored[t] for t in at]), np.stack([rendered[t + offset] for t in at])) if at else np.zeros(0)
    ps = psnr(np.stack([stored[t] for t in at]), np.stack([rendered[t + offset] for t in at])) if at else np.zeros(0)
    return AlignmentReport(best, scores, at, [d[offset][t] for t in at], float(np.median(ratios)) if ratios else None, len(ratios),
                           mad.tolist(), ps.tolist())
