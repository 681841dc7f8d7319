"""``gripper-events``: a model-free heuristic that aligns the manual descriptions to gripper
close/open transitions (pick ends when the gripper has closed, place ends when it has
opened, ...).

The gripper signal is the spread (max - min) of the configured state dimensions, i.e. the
finger distance when the two fingers have opposite signs (LIBERO, robosuite), or their mean.
Its transitions (smoothed velocity above 2% of its range) are grasps and releases; taking
them alternately from the first grasp, the ends of the first n-1 become the n-1 boundaries.
Subtasks that end without a gripper motion (pushing a drawer shut) get no event of their own.
When there are fewer events than boundaries, the remaining boundaries are spread evenly over
the last segment and the repair is recorded.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..config import GripperEventsParams, TaskSpec
from ..errors import DataError
from ..sources import DatasetSource, EpisodeInfo
from .base import AnnotationRecord, build_subtasks, validate_record


def gripper_events(signal: np.ndarray, closing: str = "decreasing", smooth: int = 3, min_gap: int = 3) -> list[tuple[int, int, str]]:
    """(first frame, frame after the motion settles, "close"|"open") of each gripper transition.

    The signal is smoothed with a centred box filter; a transition is a run of frames whose
    velocity exceeds 2% of the signal's range in one direction. Runs of the same kind closer
    than ``min_gap`` frames are merged (a jittery close is one event)."""
    g = np.asarray(signal, dtype=np.float64)
    if smooth > 1 and len(g) >= smooth:
        g = np.convolve(np.pad(g, (smooth // 2, smooth - 1 - smooth // 2), mode="edge"), np.ones(smooth) / smooth, mode="valid")
    v = np.diff(g)
    span = float(np.ptp(g)) if len(g) else 0.0
    eps = max(1e-9, 0.02 * span)
    sign = np.where(v > eps, 1, np.where(v < -eps, -1, 0))
    runs: list[list] = []
    for t, sg in enumerate(sign):
        if sg == 0:
            continue
        kind = "close" if (sg < 0) == (closing == "decreasing") else "open"
        if runs and runs[-1][2] == kind and t - runs[-1][1] <= min_gap:
            runs[-1][1] = t + 2
        else:
            runs.append([t, t + 2, kind])  # t+1 is the last moving frame; t+2 the first settled one
    return [(a, b, k) for a, b, k in runs]


class GripperEventsAnnotator:
    def __init__(self, params: GripperEventsParams) -> None:
        self.p = params

    @classmethod
    def from_params(cls, params: GripperEventsParams, config: Any) -> "GripperEventsAnnotator":
        return cls(params)

    def identity(self) -> dict[str, Any]:
        return {"kind": "gripper-events", "model": None, "prompt_version": None, "params": self.p.model_dump(mode="json", include=set(GripperEventsParams.model_fields))}

    def episode_inputs(self, episode: EpisodeInfo, task: TaskSpec) -> dict[str, Any]:
        return {}  # the episode's own content (its state column) is all it reads

    def annotate(self, source: DatasetSource, episode: EpisodeInfo, task: TaskSpec) -> AnnotationRecord:
        ep, T, n = episode.episode_index, episode.length, len(task.subtasks)
        state = source.column(episode, self.p.state_key)
        try:
            g = state[:, self.p.gripper_dims]
            signal = g.max(axis=1) - g.min(axis=1) if self.p.reduce == "spread" and g.shape[1] > 1 else g.mean(axis=1)
        except IndexError:
            raise DataError(f"gripper_dims {self.p.gripper_dims} are out of range for a state of {state.shape[1]} dims", episode=ep, field=self.p.state_key) from None
        bad = np.nonzero(~np.isfinite(signal))[0]
        if bad.size:
            raise DataError(f"the gripper signal (dims {self.p.gripper_dims}) is NaN or Inf", episode=ep, frame=int(bad[0]), field=self.p.state_key)
        events = gripper_events(signal, self.p.closing, self.p.smooth_frames, self.p.min_gap_frames)
        # a subtask ends when its gripper motion completes; grasps and releases alternate,
        # starting with a grasp (an opening before the first grasp, e.g. at reset, is skipped)
        bounds, expect = [], "close"
        for _, end, kind in events:
            if kind == expect and 0 < end < T:
                bounds.append(end)
                expect = "open" if expect == "close" else "close"
        bounds = bounds[: n - 1]
        repairs = []
        if len(bounds) < n - 1:
            last = bounds[-1] if bounds else 0
            missing = n - 1 - len(bounds)
            fill = np.linspace(last, T, missing + 2)[1:-1].round().astype(int).tolist()
            repairs.append(f"found {len(bounds)} gripper events for {n - 1} boundaries; filled {missing} evenly")
            bounds += fill
        starts = [0] + sorted(bounds)
        for i in range(1, len(starts)):  # keep starts strictly increasing
            if starts[i] <= starts[i - 1]:
                starts[i] = starts[i - 1] + 1
                repairs.append(f"moved boundary {i} to frame {starts[i]} to keep starts increasing")
        rec = AnnotationRecord(
            ep, task.task, T, build_subtasks(starts, T, task), self.identity(),
            raw_response={"events": events}, repairs=repairs,
        )
        rec.validation = {"ok": True, "errors": []}
        validate_record(rec, task)
        return rec
