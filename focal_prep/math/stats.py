"""Per-dimension statistics from mergeable partial sums (SPEC 7).

Each shard (an episode) keeps (count, mean, M2) in float64; shards merge with Chan et al.'s
pairwise update, which is exact up to rounding and stable where sum/sum-of-squares is not.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Moments:
    count: int
    mean: np.ndarray  # float64 [D]
    m2: np.ndarray  # float64 [D], sum of squared deviations

    @classmethod
    def empty(cls, dim: int) -> "Moments":
        return cls(0, np.zeros(dim), np.zeros(dim))

    @classmethod
    def of(cls, rows: np.ndarray) -> "Moments":
        x = np.asarray(rows, dtype=np.float64)
        if x.shape[0] == 0:
            return cls.empty(x.shape[1])
        mean = x.mean(axis=0)
        return cls(int(x.shape[0]), mean, ((x - mean) ** 2).sum(axis=0))

    def merge(self, other: "Moments") -> "Moments":
        if other.count == 0:
            return Moments(self.count, self.mean.copy(), self.m2.copy())
        if self.count == 0:
            return Moments(other.count, other.mean.copy(), other.m2.copy())
        n = self.count + other.count
        delta = other.mean - self.mean
        mean = self.mean + delta * (other.count / n)
        m2 = self.m2 + other.m2 + delta**2 * (self.count * other.count / n)
        return Moments(n, mean, m2)

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"count": np.array(self.count, dtype=np.int64), "mean": self.mean, "m2": self.m2}

    @classmethod
    def from_arrays(cls, d: dict[str, np.ndarray]) -> "Moments":
        return cls(int(d["count"]), np.asarray(d["mean"], dtype=np.float64), np.asarray(d["m2"], dtype=np.float64))


def finalize(m: Moments, floor: float = 1e-6) -> dict[str, np.ndarray | list[int] | int]:
    """Mean, population std floored at ``floor``, and the indices of floored dimensions."""
    if m.count == 0:
        raise ValueError("no valid rows")
    std = np.sqrt(np.maximum(m.m2 / m.count, 0.0))
    floored = np.nonzero(std < floor)[0]
    return {"count": m.count, "mean": m.mean, "std": np.maximum(std, floor), "floored_dims": floored.tolist()}
