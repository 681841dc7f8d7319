"""Open-vocabulary mask sources: the association/QA logic against known answers, and the real
transformers GroundingDINO + SAM 2 video path with tiny random-weight models."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from pydantic import TypeAdapter

from focal_prep.atomic import load_npz
from focal_prep.config import GroundedSam2Params, MasksParams, TaskSpec
from focal_prep.errors import ConfigError, DataError
from focal_prep.masks import EpisodeMasks
from focal_prep.masks.synthetic import SimulatedDetector, SimulatedPropagator, occlude
from focal_prep.eval.masks import identity_metrics
from focal_prep.masks.tracking import (
    AssociationParams, Detection, QAParams, associate, episode_track_qa, keyframes_for, track_episode, track_qa,
)

ROOT = Path(__file__).resolve().parents[1]
SIDECAR = ROOT / "demo" / "robosuite" / "sidecar"
ENTITIES = ["red_cube", "green_cube", "blue_cube"]
PHRASES = ["red cube", "green cube", "blue cube"]


def _truth(ep: int, view: str = "image") -> list[np.ndarray]:
    seg = load_npz(SIDECAR / f"episode_{ep:06d}.npz")[f"seg|{view}"]
    return [seg == i + 1 for i in range(len(ENTITIES))]


# ----------------------------------------------------------------------------- association rules


def test_position_wins_over_swapped_labels_and_is_flagged():
    tracks = [(10, 10, 20, 20), (40, 40, 50, 50)]
    dets = [Detection((41, 41, 51, 51), 0.9, "red cube"), Detection((11, 10, 21, 20), 0.8, "green cube")]
    m = associate(dets, tracks, PHRASES[:2], AssociationParams())
    assert [(x.detection, x.track) for x in m] == [(1, 0), (0, 1)]
    assert all(x.switch for x in m)


def test_lost_track_is_reacquired_by_label_but_not_from_a_visible_track():
    p = AssociationParams()
    tracks = [(10, 10, 20, 20), None]
    # the "green cube" detection sits on the visible red track: it stays the red track's
    m = associate([Detection((10, 10, 20, 20), 0.9, "green cube")], tracks, PHRASES[:2], p)
    assert [(x.detection, x.track) for x in m] == [(0, 0)]
    # elsewhere it re-acquires the lost green track
    m = associate([Detection((60, 60, 70, 70), 0.9, "green cube"), Detection((10, 10, 20, 20), 0.9, "red cube")], tracks, PHRASES[:2], p)
    assert sorted((x.detection, x.track) for x in m) == [(0, 1), (1, 0)]
    assert not any(x.switch for x in m)


# ----------------------------------------------------------------------------- synthetic benchmark


def _run(truth, keyframes, seed=0, swap=None):
    t = truth[0].shape[0]
    det = SimulatedDetector(truth, PHRASES, seed=seed, swap_pair=(0, 1) if swap else None, swap_frames=swap or (0, 0))
    prop = SimulatedPropagator(truth, seed=seed)
    return track_episode(t, truth[0].shape[1:], PHRASES, keyframes, det, prop), prop


def test_keyframe_association_beats_first_frame_prompting_against_truth():
    truth = _truth(0)
    t = truth[0].shape[0]
    occlude(truth, 1, t // 3, 12)  # green fully hidden for 12 frames: the first-frame track latches onto a neighbour
    swap = (t // 2, t // 2 + 25)
    first, _ = _run(truth, [0], swap=swap)
    kf, prop = _run(truth, keyframes_for(t, 10), swap=swap)
    m_first, m_kf = identity_metrics(first.masks, truth), identity_metrics(kf.masks, truth)
    assert m_kf["mean_iou"] > m_first["mean_iou"] + 0.3
    assert m_kf["wrong_identity_frames"] <= 5
    # each window is propagated once (+1 overlap frame), backward fills only over one window
    assert prop.frames_processed < 2 * t
    # the green cube comes back after its occlusion as the green track
    back = t // 3 + 20
    assert (kf.masks[1][back] & truth[1][back]).sum() > 0.3 * truth[1][back].sum()
    qa = episode_track_qa(kf, ENTITIES, QAParams())
    assert "track_switch" in qa["red_cube"]["flags"] + qa["green_cube"]["flags"]
    assert any(swap[0] <= f < swap[1] for f in qa["red_cube"]["track_switch_frames"] + qa["green_cube"]["track_switch_frames"])


def test_an_entity_never_detected_is_flagged_not_silently_empty():
    truth = _truth(1)
    truth[2][:] = False  # the blue cube never appears
    res, _ = _run(truth, keyframes_for(truth[0].shape[0], 10))
    qa = episode_track_qa(res, ENTITIES, QAParams())
    assert {"never_detected", "empty"} <= set(qa["blue_cube"]["flags"])
    assert "never_detected" not in qa["red_cube"]["flags"]


def test_qa_flags_near_full_masks_and_area_jumps():
    m = np.zeros((6, 10, 10), bool)
    m[0:3, 2:5, 2:5] = True
    m[3:, :, :] = True  # a lost track became the whole image
    qa = track_qa(m, [], 2, QAParams())
    assert qa["near_full_frames"] == [3, 4, 5] and qa["area_jump_frames"] == [3]
    assert {"near_full", "area_jump", "never_detected"} <= set(qa["flags"])


# ----------------------------------------------------------------------------- real transformers path (tiny models)


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory):
    pytest.importorskip("transformers")
    from .tiny_segment_models import save_tiny_grounding_dino, save_tiny_sam2_video

    d = tmp_path_factory.mktemp("segment_models")
    return save_tiny_grounding_dino(d / "gdino"), save_tiny_sam2_video(d / "sam2")


def _source(tiny_models, **kw):
    from focal_prep.masks.grounded_sam2 import GroundedSam2Source

    det, seg = tiny_models
    # random-weight labels are the whole prompt: a low label similarity lets them match, so SAM 2 runs
    return GroundedSam2Source(GroundedSam2Params(detector=det, segmenter=seg, box_threshold=0.0, text_threshold=0.0, device="cpu",
                                                 min_label_similarity=0.1, **kw))


def test_grounded_sam2_identity_without_loading_and_plan_time_checks(tiny_models, tmp_path):
    from focal_prep.engine import models
    from focal_prep.masks.grounded_sam2 import GroundedSam2Source

    builds = sum(models.BUILDS.values())
    a = _source(tiny_models).identity()
    assert a == _source(tiny_models).identity() and a["kind"] == "grounded-sam2" and len(a["segmenter_sha256"]) == 64
    assert _source(tiny_models, keyframe_interval=7).identity() != a
    assert sum(models.BUILDS.values()) == builds  # nothing was loaded
    missing = GroundedSam2Source(GroundedSam2Params(detector=tmp_path / "nope", segmenter=tiny_models[1]))
    with pytest.raises(ConfigError, match="nope"):
        missing.check([])
    with pytest.raises(ValueError, match=r"grounded-sam2.detector\n  Field required"):
        TypeAdapter(MasksParams).validate_python({"source": "grounded-sam2"})


def test_grounded_sam2_real_path_shapes_storage_and_qa(tiny_models, tmp_path):
    """Garbage detections from random weights; checks shapes (non-square, so a transposed
    mask fails), windows, bit-packed storage and the QA records."""
    from focal_prep.engine import models
    from focal_prep.sources import open_source

    src = open_source(ROOT / "demo" / "robosuite" / "dataset")
    ep = dataclasses.replace(src.episodes()[1], length=6)  # the first 6 frames only
    task = TaskSpec(task=ep.task, entities=["red_cube", "blue_cube"], subtasks=[{"description": "x", "entities": ["red_cube"]}],
                    phrases={"red_cube": "red cube"})
    source = _source(tiny_models, keyframe_interval=4)
    out = source.episode_masks(src, ep, ["image"], ["red_cube", "blue_cube"], task=task)
    assert source.episode_inputs(ep, task) == {"phrases": {"red_cube": "red cube", "blue_cube": "blue cube"}}
    assert out.masks[("image", "red_cube")].shape == (6, 128, 128) and out.masks[("image", "red_cube")].dtype == bool
    qa = out.source_qa["image"]
    assert set(qa) == {"red_cube", "blue_cube"} and qa["red_cube"]["keyframes"] == 2  # frames 0 and 4
    assert qa["red_cube"]["detected_keyframes"] >= 1  # a detection prompted SAM 2 (its masks came from the model)
    assert isinstance(qa["blue_cube"]["flags"], list)
    json.dumps(out.source_qa)  # qa.json-ready
    out.save(tmp_path / "m.npz")
    back = EpisodeMasks.load(tmp_path / "m.npz")
    assert all(np.array_equal(back.masks[k], v) for k, v in out.masks.items())

    # a non-square video shorter than one window, models reused (one build per process)
    n_builds = sum(models.BUILDS.values())
    frames = (np.random.default_rng(0).random((3, 96, 128, 3)) * 255).astype(np.uint8)
    short = _source(tiny_models, keyframe_interval=10)
    res = short.track_view(short._models(), frames, ["red cube"])
    assert res.keyframes == [0] and res.masks[0].shape == (3, 96, 128)
    assert sum(models.BUILDS.values()) == n_builds


def test_cuda_out_of_memory_becomes_a_named_transient_error():
    """Out of memory says nothing about the episode: transient (retried), never a DataError,
    which on_bad_episode: exclude would cache as the episode's exclusion (issue 24)."""
    torch = pytest.importorskip("torch")
    from focal_prep.errors import TransientError, failure_kind
    from focal_prep.masks.grounded_sam2 import oom_guard

    def boom():
        raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")

    with pytest.raises(TransientError, match=r"episode 3.*'wrist_image'.*out of memory") as e:
        oom_guard(boom, episode=3, view="wrist_image", hint="window of 16 frames")
    assert failure_kind(e.value) == "transient" and not isinstance(e.value, DataError)


def test_sam3_real_path_windows_one_object_per_entity(tmp_path):
    pytest.importorskip("transformers")
    from focal_prep.config import Sam3Params
    from focal_prep.masks.sam3 import Sam3Source

    from .tiny_segment_models import save_tiny_sam3_video

    model = save_tiny_sam3_video(tmp_path / "sam3")
    src = Sam3Source(Sam3Params(model=model, score_threshold=0.0, window_frames=2, device="cpu"))
    assert src.identity()["kind"] == "sam3" and len(src.identity()["model_sha256"]) == 64
    with pytest.raises(ConfigError, match="missing"):
        Sam3Source(Sam3Params(model=tmp_path / "missing")).check([])
    frames = (np.random.default_rng(1).random((3, 48, 64, 3)) * 255).astype(np.uint8)
    masks, events, n_windows = src.track_view(src._models(), frames, ["red cube", "red cube"])
    assert n_windows == 2 and [m.shape for m in masks] == [(3, 48, 64)] * 2  # windows [0,1], [1,2]
    qa = track_qa(masks[0], [e for e in events if e.track == 0], n_windows, QAParams())
    assert qa["keyframes"] == 2 and isinstance(qa["flags"], list)
    # two entities with one phrase never get the same SAM 3 object
    for f in range(3):
        both = masks[0][f] & masks[1][f]
        assert not (masks[0][f].any() and np.array_equal(masks[0][f], masks[1][f])) or not both.any()


def test_inspect_shows_tracking_flags():
    from focal_prep.inspect import source_qa_lines

    truth = _truth(1)
    truth[2][:] = False
    res, _ = _run(truth, keyframes_for(truth[0].shape[0], 10))
    qa = episode_track_qa(res, ENTITIES, QAParams())
    (line,) = source_qa_lines("image", "blue_cube", json.loads(json.dumps(qa["blue_cube"])))
    assert "never_detected" in line and "blue_cube" in line and "0/" in line
    assert source_qa_lines("image", "x", None) == []
