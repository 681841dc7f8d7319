"""Tracking that keeps identities (masks/tracking.py): the simulated-detector benchmark's cases
(label swaps, missed detections, false positives, look-alikes on the robosuite demo's true
masks) and the association rules one by one, with known answers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from focal_prep.atomic import load_npz
from focal_prep.eval.masks import identity_metrics
from focal_prep.masks.synthetic import SimulatedDetector, SimulatedPropagator, detector_scenarios, occlude
from focal_prep.masks.tracking import AssociationParams, Detection, jump_frame, keyframes_for, track_episode

SIDECAR = Path(__file__).resolve().parents[1] / "demo/robosuite/sidecar"
PHRASES = ["red cube", "green cube", "blue cube"]


@pytest.fixture(scope="module")
def benchmark_subset():
    """First-frame prompting vs keyframe association over episodes 1 and 3, both views, the four
    detector scenarios (green hidden 12 frames at T/3), at 0 and 0.2 px/frame drift."""
    out = {}
    for drift in (0.0, 0.2):
        tot = {"first-frame": {"switches": 0, "iou": []}, "association": {"switches": 0, "iou": []}}
        for ep in (1, 3):
            z = load_npz(SIDECAR / f"episode_{ep:06d}.npz")
            for view in ("image", "wrist_image"):
                seg = z[f"seg|{view}"]
                t = seg.shape[0]
                for kw in detector_scenarios(t).values():
                    truth = [seg == i + 1 for i in range(3)]
                    occlude(truth, 1, t // 3, 12)
                    for mode, ks, params in (("first-frame", [0], AssociationParams(clear_jumps=False)), ("association", keyframes_for(t, 10), AssociationParams())):
                        r = track_episode(t, seg.shape[1:], PHRASES, ks, SimulatedDetector(truth, PHRASES, seed=ep, **kw),
                                          SimulatedPropagator(truth, seed=ep, drift_px_per_frame=drift), params)
                        m = identity_metrics(r.masks, truth)
                        tot[mode]["switches"] += m["id_switches"]
                        tot[mode]["iou"].append(m["mean_iou"])
        out[drift] = {k: {"switches": v["switches"], "iou": float(np.mean(v["iou"]))} for k, v in tot.items()}
    return out


def test_association_switches_less_and_covers_more_than_first_frame(benchmark_subset):
    for drift, r in benchmark_subset.items():
        ff, kf = r["first-frame"], r["association"]
        assert kf["switches"] < ff["switches"], (drift, r)
        assert kf["iou"] > ff["iou"] + 0.15, (drift, r)
    assert benchmark_subset[0.0]["association"]["switches"] * 3 <= benchmark_subset[0.0]["first-frame"]["switches"]


# ----------------------------------------------------------------------------- the rules


def _square(T, x0, y0, size=6, shape=(32, 32)):
    m = np.zeros((T, *shape), bool)
    m[:, y0 : y0 + size, x0 : x0 + size] = True
    return m


def test_a_mask_that_reappears_on_another_track_jumped():
    a, b = _square(6, 2, 2), _square(6, 20, 20)
    track = a.copy()
    track[2:4] = False
    track[4:] = b[4:]  # hidden two frames, then on b's object
    p = AssociationParams()
    assert jump_frame(track, [b], 0, 5, p) == 4
    assert jump_frame(a, [b], 0, 5, p) is None
    near = a.copy()
    near[2:4] = False  # hidden, back where it was: the same object
    assert jump_frame(near, [b], 0, 5, p) is None


class ScriptedDetector:
    def __init__(self, per_frame):
        self.per_frame = per_frame

    def __call__(self, k):
        return list(self.per_frame.get(k, []))


def _static_propagator(truth):
    """Propagation that binds a prompt to the truth object it overlaps most and follows it."""
    return SimulatedPropagator(truth, drift_px_per_frame=0.0)


def test_label_only_reacquisition_waits_for_a_second_sighting_and_fills_back():
    T = 31
    red, green = _square(T, 2, 2), _square(T, 20, 20)
    green[:12] = False  # green appears at frame 12
    truth = [red, green]
    box_red, box_green = (2, 2, 8, 8), (20, 20, 26, 26)
    fp = (10, 20, 16, 26)  # a false positive labelled "green cube" at frame 10 only
    det = ScriptedDetector({0: [Detection(box_red, 0.9, "red cube")], 10: [Detection(box_red, 0.9, "red cube"), Detection(fp, 0.6, "green cube")],
                            20: [Detection(box_red, 0.9, "red cube"), Detection(box_green, 0.9, "green cube")],
                            30: [Detection(box_red, 0.9, "red cube"), Detection(box_green, 0.9, "green cube")]})
    r = track_episode(T, (32, 32), PHRASES[:2], [0, 10, 20, 30], det, _static_propagator(truth))
    acquired = [e.frame for e in r.events if e.track == 1 and e.kind == "acquired"]
    assert acquired == [30]  # the lone false positive at 10 took nothing; green seen at 20 and 30 is taken at 30
    assert not r.masks[1][:12].any()  # nothing before green existed
    assert r.masks[1][12:].any(axis=(1, 2)).all()  # filled back from its first sighting (keyframe 20), so from frame 12 on


def test_a_detection_labelled_as_another_entity_does_not_correct_a_visible_track():
    T = 21
    red, green = _square(T, 2, 2), _square(T, 20, 20)
    truth = [red, green]
    det = ScriptedDetector({0: [Detection((2, 2, 8, 8), 0.9, "red cube"), Detection((20, 20, 26, 26), 0.9, "green cube")],
                            10: [Detection((2, 2, 8, 8), 0.9, "green cube"), Detection((20, 20, 26, 26), 0.9, "red cube")]})  # swapped
    calls = []

    class Recording(SimulatedPropagator):
        def __call__(self, start, end, prompts, reverse):
            calls.append((start, {t: "box" if p.box is not None else "mask" for t, p in prompts.items()}))
            return super().__call__(start, end, prompts, reverse)

    r = track_episode(T, (32, 32), PHRASES[:2], [0, 10], det, Recording(truth, drift_px_per_frame=0.0))
    assert calls[-1] == (10, {0: "mask", 1: "mask"})  # both go on with their own masks
    assert {e.track for e in r.events if e.kind == "switch" and e.frame == 10} == {0, 1}  # and are flagged
    assert identity_metrics(r.masks, truth)["id_switches"] == 0
