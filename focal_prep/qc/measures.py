"""Quality measurements of one episode, pure NumPy: evidence first, verdicts (flags) apart.

Every measurement has a name and a version (``MEASUREMENTS``); bump the version when a change
changes what it reports (the qc stage's fingerprint holds the versions, the release records
them). Each function takes arrays and thresholds and returns a JSON-able dict; ``episode_flags``
turns a whole episode's measurements into flags with the run config's thresholds, so that a
trainer can re-threshold the same evidence later (the release keeps both).

Definitions (docs/qc.md):

- idle (``command`` actions, LIBERO / robosuite / openvla's no-op rule): the motion part of the
  action has norm below ``threshold`` and the gripper part equals the previous frame's;
  (``target`` actions, absolute joint targets): the whole action moved less than ``threshold``
  since the previous frame. Runs shorter than ``min_frames`` are not idle.
- frames, per view: *frozen* stretches are runs of frames equal to their predecessor (mean |diff|
  <= ``max_diff``) while the robot is not idle, at least ``frozen_min_frames`` long;
  *duplicated* frames are such frames outside frozen stretches; *black* frames have a mean level (0..255) <= ``black_max_mean``.
- timing: steps of the acquisition clock against 1/fps: gaps (> ``max_gap_factor``/fps),
  backward steps, jitter (std of the step minus 1/fps).
- jumps: per dimension of a continuous signal, frames where the step changes (second
  difference) by more than ``factor`` times the 90th percentile of its non-zero steps
  (dimensions with at most 3 distinct values, i.e. binary gripper commands, and dimensions
  that hardly move are skipped).
"""

from __future__ import annotations

from typing import Any

import numpy as np

# name -> version of every measurement the qc stage records
MEASUREMENTS = {
    "idle": "1",
    "frames": "1",
    "timing": "1",
    "jumps": "1",
    "success": "1",
    "replay_drift": "1",
    "annotation": "1",
    "masks": "1",
    "calibration": "1",
}


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of every run of True."""
    m = np.asarray(mask, bool)
    d = np.diff(np.concatenate([[0], m.astype(np.int8), [0]]))
    return list(zip(np.nonzero(d == 1)[0].tolist(), np.nonzero(d == -1)[0].tolist()))


def keep_runs(mask: np.ndarray, min_frames: int) -> np.ndarray:
    """The mask with runs shorter than ``min_frames`` removed."""
    out = np.zeros(len(mask), bool)
    for a, b in runs(mask):
        if b - a >= min_frames:
            out[a:b] = True
    return out


def _dims(n: int, dims: list[int] | None, default: list[int]) -> list[int]:
    idx = default if dims is None else dims
    out = sorted({d % n for d in idx}) if n else []
    return out


# ----------------------------------------------------------------------------- idle


def idle_mask(actions: np.ndarray, mode: str = "command", motion_dims: list[int] | None = None, gripper_dims: list[int] | None = None,
              threshold: float = 1e-4, min_frames: int = 1) -> np.ndarray:
    """Per frame: is the action a no-op (module docstring)? ``actions`` [T, A]."""
    a = np.asarray(actions, np.float64).reshape(len(actions), -1)
    T, A = a.shape
    if T == 0:
        return np.zeros(0, bool)
    if mode == "target":
        step = np.r_[np.inf, np.linalg.norm(np.diff(a, axis=0), axis=1)]
        idle = step < threshold
    else:
        grip = _dims(A, gripper_dims, [-1])
        motion = _dims(A, motion_dims, [d for d in range(A) if d not in grip])
        still = np.linalg.norm(a[:, motion], axis=1) < threshold if motion else np.ones(T, bool)
        same_grip = np.r_[False, np.all(a[1:, grip] == a[:-1, grip], axis=1)] if grip else np.ones(T, bool)
        idle = still & same_grip
    return keep_runs(idle, max(1, int(min_frames)))


def idle_measure(idle: np.ndarray, fps: float) -> dict[str, Any]:
    r = runs(idle)
    longest = max((b - a for a, b in r), default=0)
    T = len(idle)
    return {"frames": int(idle.sum()), "fraction": float(idle.mean()) if T else 0.0, "ranges": [[a, b] for a, b in r],
            "longest_frames": int(longest), "longest_s": float(longest / fps)}


# ----------------------------------------------------------------------------- frames


def frame_levels(frames: np.ndarray, prev: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per frame of uint8 [T, H, W, C]: mean |diff| to the previous frame (the first frame
    against ``prev``, the last frame of an earlier chunk, else +inf) and the mean level."""
    f = np.asarray(frames)
    T = len(f)
    flat = f.reshape(T, -1)
    level = flat.mean(axis=1, dtype=np.float64) if T else np.zeros(0)
    diff = np.full(T, np.inf)
    if T > 1:
        diff[1:] = np.abs(flat[1:].astype(np.int16) - flat[:-1].astype(np.int16)).mean(axis=1, dtype=np.float64)
    if T and prev is not None:
        diff[0] = float(np.abs(flat[0].astype(np.int16) - np.asarray(prev).reshape(-1).astype(np.int16)).mean())
    return diff, level


def frames_measure(diff: np.ndarray, level: np.ndarray, idle: np.ndarray, fps: float, max_diff: float = 0.1,
                   frozen_min_s: float = 0.5, black_max_mean: float = 10.0) -> dict[str, Any]:
    """One view's duplicated, frozen and black frames from ``frame_levels``' arrays."""
    moving = ~np.asarray(idle, bool)
    same = (np.asarray(diff) <= max_diff) & moving
    min_frames = max(2, int(np.ceil(frozen_min_s * fps)))
    frozen = [[a, b] for a, b in runs(same) if b - a >= min_frames]
    dup = same.copy()  # duplicates outside the frozen stretches
    for a, b in frozen:
        dup[a:b] = False
    black = np.nonzero(np.asarray(level) <= black_max_mean)[0]
    n_moving = int(moving[1:].sum()) if len(moving) > 1 else 0
    return {
        "duplicated_frames": int(dup.sum()), "duplicated_fraction": float(dup.sum() / n_moving) if n_moving else 0.0,
        "frozen_ranges": frozen, "frozen_frames": int(sum(b - a for a, b in frozen)), "frozen_min_frames": min_frames,
        "black_frames": black.tolist(), "min_level": float(np.min(level)) if len(level) else None,
        "max_diff_to_previous": float(np.max(diff[np.isfinite(diff)])) if np.isfinite(diff).any() else None,
    }


# ----------------------------------------------------------------------------- timing


def timing_measure(times: np.ndarray, fps: float, max_gap_factor: float = 2.0) -> dict[str, Any]:
    """Steps of a clock (seconds, one per frame) against the nominal 1/fps."""
    t = np.asarray(times, np.float64).reshape(-1)
    nominal = 1.0 / fps
    if len(t) < 2:
        return {"nominal_step_s": nominal, "steps": 0, "jitter_s": 0.0, "max_step_s": None, "min_step_s": None, "gap_frames": [], "backwards_frames": []}
    dt = np.diff(t)
    gap = np.nonzero(dt > max_gap_factor * nominal)[0] + 1  # the frame after the gap
    back = np.nonzero(dt <= 0)[0] + 1
    ok = (dt > 0) & (dt <= max_gap_factor * nominal)
    jitter = float(np.std(dt[ok] - nominal)) if ok.any() else 0.0
    return {"nominal_step_s": nominal, "steps": int(len(dt)), "jitter_s": jitter, "max_step_s": float(dt.max()), "min_step_s": float(dt.min()),
            "gap_frames": gap.tolist(), "gaps_s": [float(dt[i - 1]) for i in gap.tolist()], "backwards_frames": back.tolist()}


# ----------------------------------------------------------------------------- jumps


def jumps_measure(x: np.ndarray, factor: float = 8.0, min_moving_steps: int = 5) -> dict[str, Any]:
    """Frames where a continuous dimension's step changes by more than ``factor`` times its
    usual step (the 90th percentile of its non-zero steps) from one frame to the next: a
    physical signal cannot change its velocity that fast, a glitch or a teleport does. Also
    each dimension's largest such ratio."""
    a = np.asarray(x, np.float64).reshape(len(x), -1)
    T, D = a.shape
    frames: set[int] = set()
    ratios: list[float | None] = []
    if T < 3:
        return {"frames": [], "max_ratio": None, "ratio_by_dim": [None] * D, "factor": factor}
    step = np.abs(np.diff(a, axis=0))
    accel = np.abs(np.diff(a, n=2, axis=0))  # accel[i] is centred on frame i + 1
    for j in range(D):
        nz = step[:, j][step[:, j] > 1e-9]
        if len(np.unique(a[:, j])) <= 3 or len(nz) < min_moving_steps:
            ratios.append(None)
            continue
        r = accel[:, j] / float(np.percentile(nz, 90))
        ratios.append(float(r.max()))
        frames |= set((np.nonzero(r > factor)[0] + 1).tolist())
    known = [r for r in ratios if r is not None]
    return {"frames": sorted(frames), "max_ratio": max(known) if known else None, "ratio_by_dim": ratios, "factor": factor}


# ----------------------------------------------------------------------------- flags


def episode_flags(m: dict[str, Any], th: dict[str, Any]) -> list[str]:
    """The flags of one episode's measurements (``m``: name -> measurement dict, as the qc
    stage writes them) under thresholds ``th`` (the stage's resolved parameters). Sorted."""
    flags: set[str] = set()
    idle = m.get("idle") or {}
    if idle.get("available"):
        if idle["longest_s"] >= th["idle"]["max_seconds"] or idle["fraction"] >= th["idle"]["max_fraction"]:
            flags.add("idle")
    for view, f in ((m.get("frames") or {}).get("views") or {}).items():
        if f["frozen_ranges"]:
            flags.add(f"frozen:{view}")
        if f["black_frames"]:
            flags.add(f"black:{view}")
        if f["duplicated_fraction"] > th["frames"]["max_duplicated_fraction"]:
            flags.add(f"duplicated:{view}")
    tm = m.get("timing") or {}
    if tm.get("gap_frames"):
        flags.add("timestamp_gap")
    if tm.get("backwards_frames"):
        flags.add("timestamp_backwards")
    if tm.get("steps") and tm.get("jitter_s", 0.0) > th["timing"]["max_jitter_factor"] * tm["nominal_step_s"]:
        flags.add("timestamp_jitter")
    for sig in th["jumps"]["flag"]:
        j = (m.get("jumps") or {}).get(sig)
        if j and j.get("frames"):
            flags.add(f"{sig}_jump")
    if (m.get("success") or {}).get("value") is False:
        flags.add("failed")
    rd = m.get("replay_drift") or {}
    if rd.get("max_mean_abs_diff") is not None and rd["max_mean_abs_diff"] > th["replay_drift"]["max_mean_abs_diff"]:
        flags.add("replay_drift")
    ann = m.get("annotation") or {}
    if ann.get("review_state") == "rejected":
        flags.add("annotation_rejected")
    elif ann.get("flagged") and ann.get("review_state") != "accepted":
        flags.add("annotation_flagged")
    mk = m.get("masks") or {}
    if mk.get("near_full_frames"):
        flags.add("mask_near_full")
    if mk.get("source_flags"):
        flags.add("mask_tracking")
    return sorted(flags)
