"""``gripper-events``: a model-free heuristic that aligns the manual descriptions to gripper
close/open transitions (pick ends when the gripper closes, place ends when it opens, ...).

The gripper signal is the mean of the configured state dimensions (finger positions). Its
smoothed velocity changes sign at events; the first n-1 events become the n-1 boundaries.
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


def gripper_events(signal: np.ndarray, closing: str = "decreasing", smooth: int = 3, min_gap: int = 3) -> list[tuple[int, str]]:
    """(frame, "close"|"open") where the gripper starts to close or open."""
    g = np.asarray(signal, dtype=np.float64)
    if smooth > 1 and len(g) >= smooth:
        g = np.convolve(np.pad(g, (smooth // 2, smooth - 1 - smooth // 2), mode="edge"), np.ones(smooth) / smooth, mode="valid")
    v = np.diff(g)
    span = float(np.ptp(g)) if len(g) else 0.0
    eps = max(1e-6, 0.02 * span)
    sign = np.where(v > eps, 1, np.where(v < -eps, -1, 0))
    events: list[tuple[int, str]] = []
    state = 0
    for t, s in enumerate(sign):
        if s != 0 and s != state:
            kind = "close" if (s < 0) == (closing == "decreasing") else "open"
            if not events or t + 1 - events[-1][0] >= min_gap or events[-1][1] != kind:
                events.append((t + 1, kind))
            state = s
    # drop repeats of the same kind (a jittery close is one event)
    out: list[tuple[int, str]] = []
    for e in events:
        if not out or out[-1][1] != e[1]:
            out.append(e)
    return out


class GripperEventsAnnotator:
    def __init__(self, params: GripperEventsParams) -> None:
        self.p = params

    def identity(self) -> dict[str, Any]:
        return {"kind": "gripper-events", "model": None, "prompt_version": None, "params": self.p.model_dump(mode="json")}

    def annotate(self, source: DatasetSource, episode: EpisodeInfo, task: TaskSpec) -> AnnotationRecord:
        ep, T, n = episode.episode_index, episode.length, len(task.subtasks)
        state = source.column(episode, self.p.state_key)
        try:
            signal = state[:, self.p.gripper_dims].mean(axis=1)
        except IndexError:
            raise DataError(f"gripper_dims {self.p.gripper_dims} are out of range for a state of {state.shape[1]} dims", episode=ep, field=self.p.state_key) from None
        events = gripper_events(signal, self.p.closing, self.p.smooth_frames, self.p.min_gap_frames)
        bounds = [t for t, _ in events if 0 < t < T][: n - 1]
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
