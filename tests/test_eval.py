"""`focal-prep eval`: the metrics on hand-made truth and predictions (known answers), and the
commands through the CLI on the shipped robosuite demo (manual, gripper-events and sim-events
annotations against the scripted ground truth; replay masks against the simulator's)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from focal_prep.cli import main
from focal_prep.eval.boundaries import Segmentation, boundary_scores, episode_metrics, match_boundaries, summarize
from focal_prep.eval.masks import episode_mask_metrics, flag_scores, identity, iou_per_frame, summarize_masks, track_metrics

ROOT = Path(__file__).resolve().parents[1]
GT = ROOT / "demo/robosuite/ground_truth.json"


# ----------------------------------------------------------------------------- boundary metrics (known answers)


def test_matching_is_one_to_one_and_optimal_not_greedy():
    # one true start cannot be credited twice
    assert boundary_scores([10, 11], [10], (1,))["hits@1"] == 1
    s = boundary_scores([10], [9, 11], (1,))
    assert (s["hits@1"], s["precision@1"], s["recall@1"]) == (1, 1.0, 0.5)
    assert s["f1@1"] == pytest.approx(2 / 3)
    # greedy (closest pair first: 12-11, then 10 has nothing within 1) finds 1 match; the optimum finds 2
    assert len(match_boundaries([10, 12], [11, 13], 1)) == 2
    assert boundary_scores([10, 12], [11, 13], (1,))["f1@1"] == 1.0
    # nothing to find and nothing claimed is perfect; claims without truth are not
    assert boundary_scores([], [], (3,))["f1@3"] == 1.0 and boundary_scores([5], [], (3,))["f1@3"] == 0.0


def test_errors_tolerances_and_frame_accuracy_of_a_hand_made_episode():
    truth = Segmentation.of(20, [0, 5, 12], ["pick", "place", "push"], [["a"], ["a", "b"], ["c"]])
    pred = Segmentation.of(20, [0, 7, 11], ["pick", "place", "push"], [["a"], ["b", "a"], ["c"]])
    m = episode_metrics(pred, truth)
    assert m["errors"] == [2, -1]
    assert (m["mean_abs_error"], m["median_abs_error"], m["max_abs_error"]) == (1.5, 1.5, 2)
    assert (m["hits@1"], m["hits@3"], m["f1@1"], m["f1@5"]) == (1, 2, 0.5, 1.0)
    # frames 5, 6 say "pick" (truth "place"), frame 11 "push" (truth "place"): 17 of 20 right; entity sets are sets
    assert (m["text_correct_frames"], m["entity_correct_frames"]) == (17, 17)
    other = episode_metrics(Segmentation.of(10, [0, 4], ["x", "y"], [["a"], ["b"]]), Segmentation.of(10, [0, 4], ["x", "y"], [["a"], ["b"]]))
    tot = summarize({"0": m, "1": other})
    assert tot["boundaries_true"] == 3 and tot["paired"] == 3
    assert tot["median_abs_error"] == 1.0 and tot["max_abs_error"] == 2
    assert tot["f1@1"] == pytest.approx(2 / 3) and tot["text_accuracy"] == pytest.approx(27 / 30)


# ----------------------------------------------------------------------------- mask metrics (known answers)


def _squares(T=6, size=10):
    a = np.zeros((T, size, size), bool)
    b = np.zeros((T, size, size), bool)
    a[:, 0:4, 0:4] = True
    b[:, 6:10, 6:10] = True
    return a, b


def test_mask_iou_empty_frames_and_identity_switches():
    a, b = _squares()
    pred = a.copy()
    pred[2, 0:4, 0:2] = False  # half the object: IoU 0.5
    pred[4] = False  # lost one frame
    ref = a.copy()
    ref[5] = False  # truth hidden, prediction not
    iou = iou_per_frame(pred, ref)
    assert iou[2] == 0.5 and iou[4] == 0.0 and iou[5] == 0.0 and iou[0] == 1.0
    m = track_metrics(pred, ref)
    assert (m["frames_compared"], m["pred_empty_ref_not"], m["ref_empty_pred_not"]) == (6, 1, 1)
    assert m["mean_iou"] == pytest.approx(3.5 / 6) and m["p5_iou"] == pytest.approx(0.0)
    # track 0 covers a for frames 0-2, then b (it jumped): one switch, 3 wrong-identity frames
    jumpy = a.copy()
    jumpy[3:] = b[3:]
    ids = identity([jumpy, b], [a, b])
    assert (ids[0]["switches"], ids[0]["wrong_identity_frames"], ids[1]["switches"]) == (1, 3, 0)
    per = episode_mask_metrics({("v", "a"): jumpy, ("v", "b"): b}, {("v", "a"): a, ("v", "b"): b}, ["v"], ["a", "b"],
                               {("v", "a"): [], ("v", "b"): ["area_jump"]})
    assert per["v/a"]["bad"] and not per["v/b"]["bad"]
    s = summarize_masks({0: per})
    assert s["total"]["id_switches"] == 1
    assert s["qa_flags"] == {"tracks": 2, "flagged": 1, "bad": 1, "true_positives": 0, "precision": 0.0, "recall": 0.0}
    assert flag_scores({1: True, 2: True, 3: False}, {1: True, 2: False, 3: True})["precision"] == 0.5


# ----------------------------------------------------------------------------- CLI on the robosuite demo


def _config(tmp: Path, name: str, out: Path, views: list[str] | None = None) -> Path:
    """A copy of a shipped demo config with absolute paths and its own output root (no decode
    check at ingest, and optionally fewer views: to keep the tests short)."""
    src = ROOT / "manifests/demo" / name
    cfg = yaml.safe_load(src.read_text())
    cfg["stages"]["ingest"] = {"decode_check": False}
    if views:
        cfg["views"] = {"geometry": views, "motion": views[0]}
    cfg["dataset"]["root"] = str((src.parent / cfg["dataset"]["root"]).resolve())
    cfg["tasks"] = str((src.parent / cfg["tasks"]).resolve())
    cfg["output_root"] = str(out)
    for block in ("annotate", "masks"):
        st = cfg["stages"].get(block) or {}
        for key in ("path", "sidecar"):
            if key in st:
                st[key] = str((src.parent / st[key]).resolve())
    for st in ("geometry", "motion", "release"):
        cfg["stages"].pop(st, None)
    p = tmp / name
    p.write_text(yaml.safe_dump(cfg))
    return p


@pytest.fixture(scope="module")
def annotated(tmp_path_factory):
    """The three annotators' caches on the robosuite demo, made through `focal-prep run`."""
    pytest.importorskip("mujoco")
    tmp = tmp_path_factory.mktemp("eval")
    out = tmp / "out"
    cfgs = {k: _config(tmp, f, out) for k, f in (("manual", "robosuite.yaml"), ("gripper-events", "robosuite_gripper_events.yaml"),
                                                  ("sim-events", "robosuite_sim_events.yaml"))}
    for c in cfgs.values():
        assert main(["run", str(c), "--stage", "annotate", "--quiet"]) == 0
    return tmp, cfgs


def _eval_json(capsys, *argv) -> dict:
    capsys.readouterr()
    assert main(["eval", "annotations", *map(str, argv), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_eval_annotations_of_three_annotators_against_the_scripted_truth(annotated, capsys):
    tmp, cfgs = annotated
    res = {k: _eval_json(capsys, c, "--ground-truth", GT) for k, c in cfgs.items()}
    man, grip, sim = (res[k]["total"] for k in ("manual", "gripper-events", "sim-events"))
    assert man["max_abs_error"] == 0 and man["f1@1"] == 1.0 and man["text_accuracy"] == 1.0  # the truth itself
    assert man["boundaries_true"] == 8 and res["manual"]["total"]["episodes"] == 4
    assert sim["median_abs_error"] <= 1 and sim["f1@3"] >= 0.95  # the goal
    assert sim["mean_abs_error"] < grip["mean_abs_error"] and sim["f1@1"] > grip["f1@1"]
    assert sim["flagged"] == 0 and sim["rejected"] == 0
    # the text table names every episode and the total
    capsys.readouterr()
    assert main(["eval", "annotations", str(cfgs["sim-events"]), "--ground-truth", str(GT)]) == 0
    text = capsys.readouterr().out
    assert "sim-events" in text and "total" in text and "F1@3" in text
    # --against: one run's cache as the other's reference
    vs = _eval_json(capsys, cfgs["gripper-events"], "--against", cfgs["manual"])
    assert vs["reference"]["annotator"] == "manual" and vs["total"]["mean_abs_error"] == grip["mean_abs_error"]


def test_eval_annotations_report_is_an_offline_page(annotated, capsys):
    pytest.importorskip("matplotlib")
    tmp, cfgs = annotated
    rep = tmp / "report"
    assert main(["eval", "annotations", str(cfgs["gripper-events"]), "--ground-truth", str(GT), "--report", str(rep)]) == 0
    page = (rep / "index.html").read_text()
    assert "<script" not in page.lower() and "http" not in page.lower()
    pngs = sorted(p.name for p in rep.glob("*.png"))
    assert pngs == ["errors.png", *[f"timeline_{e:06d}.png" for e in range(4)]]
    assert all(f"src='{p}'" in page for p in pngs)
    assert (rep / "errors.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_eval_errors_are_named(annotated, tmp_path, capsys, monkeypatch):
    tmp, cfgs = annotated
    fresh = _config(tmp_path, "robosuite_gripper_events.yaml", tmp_path / "empty")  # nothing run there
    assert main(["eval", "annotations", str(fresh), "--ground-truth", str(GT)]) == 2
    err = capsys.readouterr().err
    assert "annotate of episodes [0, 1, 2, 3] is not in the cache" in err and "--stage annotate" in err
    bad = tmp_path / "gt.json"
    bad.write_text(json.dumps({"format": "focal-prep/manual-annotations@1", "episodes": {"0": [{"start": 5}]}}))
    assert main(["eval", "annotations", str(cfgs["manual"]), "--ground-truth", str(bad)]) == 2
    assert "episode 0" in capsys.readouterr().err
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "matplotlib" else real(name, *a))
    assert main(["eval", "annotations", str(cfgs["manual"]), "--ground-truth", str(GT), "--report", str(tmp_path / "r")]) == 2
    assert "pip install 'focal-prep[report]'" in capsys.readouterr().err


def test_eval_masks_of_replay_against_the_recorded_simulator_masks(tmp_path, capsys):
    """`replay` (re-rendered from the recorded states, as on main) against the sidecar the
    simulator wrote while recording, through the CLI, with the report."""
    pytest.importorskip("mujoco")
    pytest.importorskip("matplotlib")
    out = tmp_path / "out"
    replay, sim = (_config(tmp_path, n, out, views=["image"]) for n in ("robosuite_replay.yaml", "robosuite.yaml"))
    for c in (replay, sim):
        assert main(["run", str(c), "--stage", "masks", "--episodes", "1", "--quiet"]) == 0
    capsys.readouterr()
    assert main(["eval", "masks", str(replay), "--reference", str(sim), "--episodes", "1", "--json", "--report", str(tmp_path / "rep")]) == 0
    res = json.loads(capsys.readouterr().out)
    assert set(res["tracks"]) == {"image/blue_cube", "image/green_cube"}  # episode 1's task: the blue cube on the green one
    assert res["total"]["id_switches"] == 0 and res["total"]["wrong_identity_frames"] == 0
    assert res["total"]["mean_iou"] > 0.9
    for key, t in res["tracks"].items():
        assert t["mean_iou"] is None or t["mean_iou"] > 0.8, key
    page = (tmp_path / "rep" / "index.html").read_text()
    assert "worst_overlays.png" in page and "iou_000001.png" in page and "<script" not in page.lower()
