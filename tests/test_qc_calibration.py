"""Camera calibration from the MuJoCo model and states (issue 29), checked the way a user would:
the robosuite demo's end effector, projected with the intrinsics and per-frame extrinsics the
qc stage stores, lands on the gripper in MuJoCo's own render of it, in both views (the wrist
camera moves with the arm). ``benchmarks/calibration_check.py`` runs it on every episode.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from focal_prep.config import load_run_config
from focal_prep.engine import build_plan, run_plan

pytest.importorskip("mujoco")

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "manifests/demo/robosuite_sim_events.yaml"
EPISODE = 1  # the shortest episode of the demo (64 frames)


@pytest.fixture(scope="module")
def qc_unit(tmp_path_factory):
    cfg = load_run_config(CONFIG).model_copy(update={"output_root": tmp_path_factory.mktemp("robosuite-qc")})
    report = run_plan(build_plan(cfg, stage="qc", episodes=[EPISODE]), progress=False)
    assert report.ok, report.describe()
    plan = build_plan(cfg, stage="qc", episodes=[EPISODE])  # now every fingerprint is known
    (u,) = [u for u in plan.units["qc"] if u.episode == EPISODE]
    return cfg, plan.store.unit_dir("qc", u.unit, u.fingerprint)


def test_calibration_records_both_views_and_a_moving_wrist_camera(qc_unit):
    _, d = qc_unit
    cal = json.loads((d / "qc.json").read_text())["measurements"]["calibration"]
    assert cal["source"] == "mujoco" and set(cal["views"]) == {"image", "wrist_image"}
    assert cal["views"]["image"]["moving"] is False and cal["views"]["wrist_image"]["moving"] is True
    assert cal["end_effector_site"].endswith("grip_site")
    with np.load(d / "frames.npz") as z:
        poses = z["world_from_camera"]
    R = poses[:, :, :3, :3]
    assert np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-6)  # rigid transforms
    assert np.ptp(poses[:, 1, :3, 3], axis=0).max() > 0.05 and np.ptp(poses[:, 0, :3, 3], axis=0).max() < 1e-9


@pytest.fixture(scope="module")
def evidence(qc_unit):
    from focal_prep.qc.calibration_check import unit_evidence

    cfg, d = qc_unit
    return unit_evidence(cfg, d, EPISODE)


def test_projected_end_effector_lies_on_the_gripper_in_both_views(evidence):
    from focal_prep.qc.calibration_check import end_effector_check

    assert evidence["views"] == ["image", "wrist_image"]
    for i, v in enumerate(evidence["views"]):
        r = end_effector_check(evidence["K"][i], evidence["world_from_camera"][:, i], evidence["end_effector"], evidence["masks"][v])
        assert r["frames"] == 64 and evidence["masks"][v].any(axis=(1, 2)).all()  # the gripper is in view on every frame
        assert r["in_silhouette_fraction"] >= 0.95, (v, r["in_silhouette_fraction"])
        assert r["max_px_to_mask"] < 10, (v, r["max_px_to_mask"])  # a few pixels from a gripper pixel at most


def test_a_wrong_calibration_fails_the_check(evidence):
    """The check can fail: the agent view's extrinsics moved 10 cm along the camera's x axis."""
    from focal_prep.qc.calibration_check import end_effector_check

    poses = evidence["world_from_camera"][:, 0].copy()
    poses[:, :3, 3] += poses[:, :3, 0] * 0.10
    bad = end_effector_check(evidence["K"][0], poses, evidence["end_effector"], evidence["masks"]["image"])
    assert bad["in_silhouette_fraction"] < 0.5 and bad["mean_px_to_mask"] > 5


def test_inspect_draws_the_projected_end_effector_on_the_gripper(qc_unit, evidence, tmp_path):
    """`focal-prep inspect` of a run up to qc: the end effector's point in each view, where the
    stored calibration projects it (the check a user makes by eye)."""
    from focal_prep.inspect import write_recording
    from focal_prep.qc.calibration_check import silhouette

    from .test_inspect import column, frames_of, read_rrd

    cfg, _ = qc_unit
    out = tmp_path / "ep.rrd"
    write_recording(cfg, [EPISODE], out)
    data = read_rrd(out)
    for v in evidence["views"]:
        ent = data[f"/episode_{EPISODE}/{v}/end_effector"]
        pts, frames = column(ent, "Points2D:positions"), frames_of(ent)
        assert sorted(frames) == list(range(64))
        on = [silhouette(evidence["masks"][v][f])[int(round(p[0][1])), int(round(p[0][0]))] for f, p in zip(frames, pts)]
        assert np.mean(on) >= 0.95, (v, np.mean(on))
