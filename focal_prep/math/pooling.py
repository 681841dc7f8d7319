"""Coverage-weighted pooling (SPEC 5 and 6). Linear in the coverage on purpose: the numerator
``sum_p w_p F_p`` and the mass ``sum_p w_p`` of a union are rebuilt from per-atom sums
(``focal_prep.math.atoms``), so a re-annotation re-scopes targets without re-running a teacher."""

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


def atom_sums(features, weights: np.ndarray) -> np.ndarray:
    """Coverage-weighted feature sums of many masks at once, on the features' own device.

    features [..., P, D] (np.ndarray, or a torch.Tensor that may live on a GPU: the reduction
    runs there and only the small sums come back), weights [..., A, P] (A masks per feature
    map; zero rows are padding) -> float64 np.ndarray [..., A, D]. Accumulated in float64 (the
    cache stores float32: accumulating in float32 loses up to 1e-5 relative where positive and
    negative features cancel over ~2000 patches; float64 keeps it at float32's rounding)."""
    if type(features).__module__.startswith("torch"):
        import torch

        dt = torch.float32 if features.device.type == "mps" else torch.float64  # MPS has no float64
        w = torch.as_tensor(np.asarray(weights, dtype=np.float64), device=features.device).to(dt)
        with torch.inference_mode():
            out = torch.matmul(w, features.to(dt))
        return out.double().cpu().numpy()
    return np.matmul(np.asarray(weights, dtype=np.float64), np.asarray(features, dtype=np.float64))


def pool_from_sums(num: np.ndarray, mass: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean from (numerator [..., D], mass [...]): (pooled [..., D], valid [...]).
    Zero-mass entries are invalid and exact zeros."""
    valid = mass > 0
    pooled = np.where(valid[..., None], num / np.where(valid, mass, 1.0)[..., None], 0.0)
    return pooled, valid


def geometry_target_from_sums(num: np.ndarray, mass: np.ndarray) -> dict[str, np.ndarray]:
    """Eq. 1 from per-view sums: num [B, V, D], mass [B, V] -> target [B, D] float32, valid [B],
    view_valid [B, V], view_mass [B, V] (float32). Rows with no valid view are exact zeros."""
    pooled, vvalid = pool_from_sums(num, mass)
    n = vvalid.sum(axis=1)
    valid = n > 0
    target = np.where(valid[:, None], (pooled * vvalid[..., None]).sum(axis=1) / np.maximum(n, 1)[:, None], 0.0)
    return {"target": target.astype(np.float32), "valid": valid, "view_valid": vvalid, "view_mass": mass.astype(np.float32)}


def motion_target_from_sums(num: np.ndarray, mass: np.ndarray, clip_complete: np.ndarray) -> dict[str, np.ndarray]:
    """Eq. 3 from sums: num [B, D], mass [B], clip_complete [B] -> target [B, D] float32,
    valid [B], mass [B] float32. Invalid rows are exact zeros."""
    pooled, mvalid = pool_from_sums(num, mass)
    valid = mvalid & np.asarray(clip_complete, dtype=bool)
    target = np.where(valid[:, None], pooled, 0.0)
    return {"target": target.astype(np.float32), "valid": valid, "mass": mass.astype(np.float32)}


def geometry_target(features: np.ndarray, weights: np.ndarray) -> dict[str, np.ndarray]:
    """Eq. 1 directly from dense features [B, V, P, D] and weights [B, V, P] (the reference
    that the atom path is tested against, and the audit's fresh recomputation)."""
    return geometry_target_from_sums(*weighted_sums(features, weights))


def motion_target(features: np.ndarray, weights: np.ndarray, clip_complete: np.ndarray) -> dict[str, np.ndarray]:
    """Eq. 3 directly from dense features [B, P, D] at time index 0 and weights [B, P]."""
    return motion_target_from_sums(*weighted_sums(features, weights), clip_complete)
