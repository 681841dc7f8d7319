"""Coverage-weighted pooling (SPEC 5 and 6). Linear in the coverage on purpose: the numerator
``sum_p w_p F_p`` and the mass ``sum_p w_p`` of a union can be rebuilt from per-entity
partial sums, so a re-annotation can re-scope targets without re-running a teacher."""

from __future__ import annotations

import numpy as np


def weighted_sums(features: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """features [..., P, D], weights [..., P] -> (numerator [..., D], mass [...]) in float64.

    The weighted sum runs as a matrix product in the features' own precision (float32 for
    teachers: no 2x copy of a dense feature map; relative error ~1e-6 over ~2000 patches),
    and the result is promoted to float64; the mass is summed in float64."""
    f = np.asarray(features)
    w64 = np.asarray(weights, dtype=np.float64)
    dt = np.float64 if f.dtype == np.float64 else np.float32
    num = np.matmul(w64.astype(dt)[..., None, :], f.astype(dt, copy=False))[..., 0, :]
    return num.astype(np.float64), w64.sum(axis=-1)


def pool_view(features: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-view mask-weighted mean. Returns (pooled [..., D] float64, mass [...], valid [...]).
    Invalid (zero-mass) entries are exact zeros."""
    num, mass = weighted_sums(features, weights)
    valid = mass > 0
    pooled = np.where(valid[..., None], num / np.where(valid, mass, 1.0)[..., None], 0.0)
    return pooled, mass, valid


def geometry_target(features: np.ndarray, weights: np.ndarray) -> dict[str, np.ndarray]:
    """Eq. 1: mean over valid views of each view's weighted mean.

    features [B, V, P, D], weights [B, V, P] -> target [B, D] float32, valid [B],
    view_valid [B, V], view_mass [B, V] (float32). Rows with no valid view are exact zeros.
    """
    pooled, mass, vvalid = pool_view(features, weights)  # [B,V,D], [B,V], [B,V]
    n = vvalid.sum(axis=1)
    valid = n > 0
    target = np.where(valid[:, None], (pooled * vvalid[..., None]).sum(axis=1) / np.maximum(n, 1)[:, None], 0.0)
    return {
        "target": target.astype(np.float32),
        "valid": valid,
        "view_valid": vvalid,
        "view_mass": mass.astype(np.float32),
    }


def motion_target(features: np.ndarray, weights: np.ndarray, clip_complete: np.ndarray) -> dict[str, np.ndarray]:
    """Eq. 3: features [B, P, D] at time index 0, weights [B, P], clip_complete [B] ->
    target [B, D] float32, valid [B], mass [B]. Invalid rows are exact zeros."""
    pooled, mass, mvalid = pool_view(features, weights)
    valid = mvalid & np.asarray(clip_complete, dtype=bool)
    target = np.where(valid[:, None], pooled, 0.0)
    return {"target": target.astype(np.float32), "valid": valid, "mass": mass.astype(np.float32)}
