"""Motion clips and subtask lookup (SPEC 2 and 6)."""

from __future__ import annotations

import numpy as np


def clip_frames(t: int, horizon: int, k: int) -> list[int]:
    """Anchor first, then tau_k = t + round(k*H/K), k = 1..K (Python's round: half to even,
    as in the reference implementation)."""
    return [t] + [t + round(i * horizon / k) for i in range(1, k + 1)]


def clip_complete(length: int, horizon: int, k: int) -> np.ndarray:
    """[T] bool: every future frame of the anchor's clip exists in the episode."""
    last = np.array([clip_frames(t, horizon, k)[-1] for t in range(length)])
    return last < length


def subtask_of_frames(starts: list[int], length: int) -> np.ndarray:
    """subtask(t) = max{i : s_i <= t} for t in 0..T-1 (0-based subtask indices)."""
    s = np.asarray(starts)
    return np.searchsorted(s, np.arange(length), side="right") - 1
