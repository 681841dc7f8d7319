"""Alignment of asynchronous streams on a fixed-fps grid (pure; tested on synthetic clocks).

The reference camera's frames define the grid ``t0 + i/fps``. Each camera takes its nearest
frame; continuous signals are interpolated linearly; discrete ones hold their last value.
A grid slot whose sample is farther than ``max_staleness`` (or outside a signal's range) is
dropped; a camera frame used for two slots counts as duplicated.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class AlignReport:
    grid: int = 0
    kept: int = 0
    dropped: list[tuple[float, str]] = field(default_factory=list)  # (grid time, why)
    duplicated: int = 0

    def to_json(self) -> dict:
        stale = sum(1 for _, w in self.dropped if "no frame within" in w or "no sample within" in w)
        return {"grid_frames": self.grid, "kept": self.kept, "dropped": len(self.dropped), "stale": stale,
                "undecodable": sum(1 for _, w in self.dropped if "cannot be decoded" in w), "duplicated": self.duplicated,
                "dropped_examples": [{"t": round(t, 4), "why": w} for t, w in self.dropped[:5]]}


def make_grid(ref_times: np.ndarray, fps: float) -> np.ndarray:
    t = np.sort(np.asarray(ref_times, np.float64))
    n = int(np.floor((t[-1] - t[0]) * fps + 1e-6)) + 1
    return t[0] + np.arange(n) / fps


def nearest(times: np.ndarray, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest sample per grid time, and its distance."""
    times = np.asarray(times, np.float64)
    j = np.clip(np.searchsorted(times, grid), 1, len(times) - 1) if len(times) > 1 else np.zeros(len(grid), int)
    if len(times) > 1:
        left_closer = np.abs(grid - times[j - 1]) <= np.abs(times[j] - grid)
        j = np.where(left_closer, j - 1, j)
    return j, np.abs(times[j] - grid)


def interpolate(times: np.ndarray, values: np.ndarray, grid: np.ndarray, max_staleness: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation per dimension; ok = inside the range and both neighbours near."""
    times = np.asarray(times, np.float64)
    out = np.stack([np.interp(grid, times, values[:, d]) for d in range(values.shape[1])], axis=1)
    j = np.searchsorted(times, grid)
    inside = (grid >= times[0]) & (grid <= times[-1])
    lo = times[np.clip(j - 1, 0, len(times) - 1)]
    hi = times[np.clip(j, 0, len(times) - 1)]
    near = np.minimum(np.abs(grid - lo), np.abs(hi - grid)) <= max_staleness
    return out, inside & near


def hold(times: np.ndarray, values: np.ndarray, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Last value at or before each grid time (discrete signals such as the gripper, often
    published only on change: no staleness limit); ok = some value exists yet."""
    j = np.searchsorted(np.asarray(times, np.float64), grid + 1e-9, side="right") - 1
    return values[np.clip(j, 0, None)], j >= 0
