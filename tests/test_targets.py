"""Geometry and motion targets on the demo, per SPEC 5-7, and their failure modes."""

import json

import numpy as np

from focal_prep.config import load_run_config
from focal_prep.engine import build_plan, run_plan
from focal_prep.release import ReleaseReader


def unit_dir(cfg, stage, ep):
    return next((cfg.path(cfg.output_root) / "cache" / stage / f"ep_{ep:06d}").glob("*/record.json")).parent


def test_valid_counts(demo_release):
    cfg_path, rel = demo_release
    man = json.loads((rel / "manifest.json").read_text())
    lengths = ReleaseReader(rel).episodes["length"].to_pylist()
    assert man["counts"]["rows"] == sum(lengths)
    assert man["counts"]["geometry"]["full"] == sum(lengths)
    assert man["counts"]["motion"]["full"] == sum(max(0, T - 10) for T in lengths)  # last H frames invalid
    assert 0 < man["counts"]["geometry"]["subtask"] <= man["counts"]["geometry"]["task"] <= sum(lengths)
    assert 0 < man["counts"]["motion"]["subtask"] <= man["counts"]["motion"]["full"]


def test_cached_atom_sums_rebuild_the_release_rows(demo_release):
    """The release rows are the atom sums re-pooled: pooling a frame's atoms directly equals them."""
    from focal_prep.math.atoms import entity_bits, select_atoms
    from focal_prep.stages.common import AtomSums

    cfg_path, rel = demo_release
    cfg = load_run_config(cfg_path)
    reader = ReleaseReader(rel, scopes=("subtask", "task", "full"), raw=True)
    atoms = AtomSums.load(unit_dir(cfg, "motion", 0) / "atoms.npz")
    row = reader.get(0, 5)
    sel = (atoms.frame == 5) & select_atoms(atoms.code, entity_bits(row["entities"], atoms.entities))
    expect = atoms.sums[sel].astype(np.float64).sum(axis=0) / atoms.mass[sel].sum()
    assert np.allclose(row["motion_subtask"], expect, rtol=1e-5, atol=1e-7)
    full = atoms.frame == 5
    assert np.allclose(row["motion_full"], atoms.sums[full].astype(np.float64).sum(axis=0) / atoms.mass[full].sum(), rtol=1e-5, atol=1e-7)


def test_scopes_select_different_regions(demo_release):
    _, rel = demo_release
    r = ReleaseReader(rel, scopes=("subtask", "full"), raw=True).get(0, 5)
    assert not np.allclose(r["geometry_subtask"], r["geometry_full"])
    assert not np.allclose(r["motion_subtask"], r["motion_full"])


def test_subtask_text_and_entities_per_frame(demo_release):
    cfg_path, rel = demo_release
    cfg = load_run_config(cfg_path)
    gt = json.loads(cfg.path(cfg.stages.annotate.path).read_text())["episodes"]["0"]
    reader = ReleaseReader(rel)
    s2 = gt[1]["start"]
    assert reader.get(0, s2 - 1)["subtask_text"] == gt[0]["description"]
    assert reader.get(0, s2)["subtask_text"] == gt[1]["description"]
    assert reader.get(0, s2)["entities"] == gt[1]["entities"]


def test_motion_row_crossing_a_boundary_is_flagged(demo_release):
    import pyarrow.parquet as pq

    _, rel = demo_release
    t = pq.read_table(rel / "rows.parquet").to_pydict()
    rows = [i for i, (e, f) in enumerate(zip(t["episode_index"], t["frame_index"])) if e == 0]
    crossing = [t["frame_index"][i] for i in rows if t["motion_crosses_boundary"][i]]
    sub = [t["subtask_index"][i] for i in rows]
    for f in crossing:
        assert sub[f + 10] != sub[f]
    assert crossing


def test_nan_features_name_episode_and_frame(demo_copy, monkeypatch):
    from focal_prep.teachers.reference import PatchStatsGeometryTeacher

    real = PatchStatsGeometryTeacher.forward

    def poisoned(self, prepared):
        out = real(self, prepared)
        out[1, 0, 3, 7] = np.nan  # second frame of the first batch
        return out

    monkeypatch.setattr(PatchStatsGeometryTeacher, "forward", poisoned)
    cfg = load_run_config(demo_copy())
    report = run_plan(build_plan(cfg, stage="geometry", episodes=[1]), progress=False)
    assert len(report.failures) == 1
    msg = report.failures[0].message
    assert "episode 1" in msg and "frame 1" in msg and "NaN or Inf" in msg


def test_no_mask_source_gives_full_scope_only(demo_copy):
    cfg = load_run_config(demo_copy(**{"stages.masks": {"source": "none"}, "stages.annotate": None, "tasks": None,
                                       "stages.release": {"name": "nomask", "version": "1"}}))
    report = run_plan(build_plan(cfg), progress=False)
    assert report.ok, report.describe()
    man = json.loads((cfg.path(cfg.output_root) / "releases/nomask/1/manifest.json").read_text())
    assert man["counts"]["geometry"]["subtask"] == 0 and man["counts"]["geometry"]["task"] == 0
    assert man["counts"]["geometry"]["full"] == man["counts"]["rows"]
    assert man["mask_source"] == {"kind": "none"} and man["annotator"] == {"kind": "none"}
    assert man["statistics"]["branches"]["geometry"]["subtask"]["usable"] is False
    assert man["statistics"]["branches"]["geometry"]["full"]["usable"] is True


def test_empty_train_split_is_an_error(demo_copy):
    cfg = load_run_config(demo_copy(**{"split": {"default": "val"}}))
    report = run_plan(build_plan(cfg, until="stats"), progress=False)
    assert [f.stage for f in report.failures] == ["stats"]
    assert "the train split is empty" in report.failures[0].message


def test_audit_recomputes_rows_from_the_teacher(demo_release, monkeypatch):
    from focal_prep.release.audit import audit_release
    from focal_prep.teachers.reference import DISFlowMotionTeacher

    cfg_path, rel = demo_release
    rep = audit_release(rel, cfg_path)
    assert rep["ok"], rep["text"]
    assert [(r["branch"], r["episode"], r["frame"]) for r in rep["rows"]] == [("geometry", 0, 5), ("geometry", 1, 0), ("motion", 0, 5)]
    real = DISFlowMotionTeacher.forward
    monkeypatch.setattr(DISFlowMotionTeacher, "forward", lambda self, clip: real(self, clip) * 1.001)  # a drifted teacher
    rep = audit_release(rel, cfg_path)
    assert not rep["ok"] and "[FAIL] motion episode 0 frame 5" in rep["text"]
    assert rep["rows"][2]["sums_rel_diff"] > 1e-5 and rep["rows"][2]["cached_target_rel_diff"] < 1e-6  # the cache still agrees with the release
