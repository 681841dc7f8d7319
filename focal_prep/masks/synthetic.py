"""Simulated detector and video propagator built from ground-truth masks (benchmark and tests).

They stand in for GroundingDINO and SAM 2 so that the association logic of ``tracking`` can be
scored against known answers. What they simulate, deliberately including the failure modes
users report for the first-frame-only Grounded-SAM-2 demos:

* ``SimulatedDetector``: per keyframe one box per visible entity (the truth mask's box, each
  coordinate with Gaussian noise ``box_noise_px``), score uniform in [0.45, 0.95], label = the
  entity's phrase; a visible entity is missed with probability ``miss_rate``; within
  ``swap_frames`` the labels of the ``swap_pair`` are exchanged (the detector confuses two
  objects). Entities smaller than ``min_area_px`` are not detected. ``false_positives``: spurious
  boxes (Poisson count per call, random place and size, a random entity's phrase as label);
  ``lookalike_label``: entities the detector cannot tell apart get one label (e.g. "cube").
* ``SimulatedPropagator``: a prompt (box or mask) binds to the truth object it overlaps most at
  the anchor frame (nothing when it overlaps none). Propagating, the mask is that object's truth
  mask shifted by a drift that grows by ``drift_px_per_frame`` per frame since the prompt
  (direction fixed per prompt, from the seed). While the object is invisible the mask is empty;
  once it has been invisible for more than ``lose_after`` frames the track *latches onto the
  nearest other visible object* (a lost target jumping to a neighbour: an identity switch) and
  follows that one from then on.

``occlude(truth, entity, start, length)`` blanks an entity's truth over a frame range (a full
occlusion; truth masks are visible-only, so the truth is empty there too).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .tracking import Box, Detection, Prompt, box_iou, box_of, mask_iou


def occlude(truth: list[np.ndarray], entity: int, start: int, length: int) -> None:
    truth[entity][start : start + length] = False


def detector_scenarios(n_frames: int) -> dict[str, dict]:
    """The benchmark's detector failure modes for three entities (SimulatedDetector arguments):
    entities 0 and 1's labels swapped over 25 frames at T/2; 35 % missed detections; 1.5 false
    positives per call; entities 0 and 2 given one label, "cube" (look-alikes)."""
    t = n_frames
    return {
        "label swap": {"swap_pair": (0, 1), "swap_frames": (t // 2, t // 2 + 25)},
        "missed detections": {"miss_rate": 0.35},
        "false positives": {"false_positives": 1.5},
        "look-alikes": {"lookalike_label": {0: "cube", 2: "cube"}},
    }


@dataclass
class SimulatedDetector:
    truth: Sequence[np.ndarray]  # per entity bool [T, H, W]
    phrases: Sequence[str]
    seed: int = 0
    box_noise_px: float = 2.0
    miss_rate: float = 0.1
    min_area_px: int = 4
    swap_pair: tuple[int, int] | None = None
    swap_frames: tuple[int, int] = (0, 0)  # [start, end)
    false_positives: float = 0.0  # expected spurious boxes per call (Poisson), labelled as a random entity
    lookalike_label: dict[int, str] | None = None  # entity -> the label the detector gives it (two look-alikes: one label)
    calls: int = 0

    def __call__(self, frame: int) -> list[Detection]:
        self.calls += 1
        rng = np.random.default_rng([self.seed, frame])
        out = []
        for e, m in enumerate(self.truth):
            b = box_of(m[frame])
            u = rng.random(6)
            if b is None or m[frame].sum() < self.min_area_px or u[0] < self.miss_rate:
                continue
            noisy = tuple(float(v) for v in np.asarray(b) + rng.normal(0, self.box_noise_px, 4))
            label = self.phrases[e]
            if self.swap_pair and e in self.swap_pair and self.swap_frames[0] <= frame < self.swap_frames[1]:
                label = self.phrases[self.swap_pair[1] if e == self.swap_pair[0] else self.swap_pair[0]]
            if self.lookalike_label and e in self.lookalike_label:
                label = self.lookalike_label[e]
            out.append(Detection(noisy, float(0.45 + 0.5 * u[1]), label))
        h, w = self.truth[0].shape[1:]
        for _ in range(rng.poisson(self.false_positives) if self.false_positives else 0):
            bw, bh = rng.uniform(0.08, 0.25, 2) * (w, h)
            x0, y0 = rng.uniform(0, w - bw), rng.uniform(0, h - bh)
            out.append(Detection((float(x0), float(y0), float(x0 + bw), float(y0 + bh)), float(rng.uniform(0.45, 0.7)),
                                 self.phrases[int(rng.integers(len(self.phrases)))]))
        return out


@dataclass
class SimulatedPropagator:
    truth: Sequence[np.ndarray]
    seed: int = 0
    drift_px_per_frame: float = 0.2
    lose_after: int = 5
    frames_processed: int = 0

    def _bind(self, frame: int, p: Prompt) -> int | None:
        if p.mask is not None:
            ov = [mask_iou(p.mask, m[frame]) if m[frame].any() else 0.0 for m in self.truth]
        else:
            ov = [box_iou(p.box, box_of(m[frame])) for m in self.truth]
        j = int(np.argmax(ov))
        return j if ov[j] > 0 else None

    def __call__(self, start: int, end: int, prompts: dict[int, Prompt], reverse: bool) -> dict[int, np.ndarray]:
        n = end - start + 1
        self.frames_processed += n
        h, w = self.truth[0].shape[1:]
        out = {}
        for t, p in prompts.items():
            anchor = end if reverse else start
            obj = self._bind(anchor, p)
            ang = np.random.default_rng([self.seed, t, anchor]).uniform(0, 2 * np.pi)
            res = np.zeros((n, h, w), bool)
            gone, last_box = 0, box_of(self.truth[obj][anchor]) if obj is not None else None
            order = range(n - 1, -1, -1) if reverse else range(n)
            for step, i in enumerate(order):
                f = start + i
                if obj is None:
                    break
                m = self.truth[obj][f]
                if not m.any():
                    gone += 1
                    if gone > self.lose_after:
                        obj = self._nearest_other(obj, f, last_box)
                        gone = 0
                    continue
                gone, last_box = 0, box_of(m)
                d = self.drift_px_per_frame * step
                res[i] = _shift(m, int(round(d * np.cos(ang))), int(round(d * np.sin(ang))))
            out[t] = res
        return out

    def _nearest_other(self, obj: int, f: int, last_box: Box | None) -> int | None:
        if last_box is None:
            return None
        cx, cy = (last_box[0] + last_box[2]) / 2, (last_box[1] + last_box[3]) / 2
        best, best_d = None, np.inf
        for j, m in enumerate(self.truth):
            b = box_of(m[f])
            if j == obj or b is None:
                continue
            dd = ((b[0] + b[2]) / 2 - cx) ** 2 + ((b[1] + b[3]) / 2 - cy) ** 2
            if dd < best_d:
                best, best_d = j, dd
        return best


def _shift(m: np.ndarray, dx: int, dy: int) -> np.ndarray:
    out = np.zeros_like(m)
    h, w = m.shape
    ys, yd = (slice(0, h - dy), slice(dy, h)) if dy >= 0 else (slice(-dy, h), slice(0, h + dy))
    xs, xd = (slice(0, w - dx), slice(dx, w)) if dx >= 0 else (slice(-dx, w), slice(0, w + dx))
    if h - abs(dy) > 0 and w - abs(dx) > 0:
        out[yd, xd] = m[ys, xs]
    return out
