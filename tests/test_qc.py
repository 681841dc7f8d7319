"""The qc stage (issue 29): per-episode evidence, `focal-prep qc`, load-time filters (`where=`),
`export lerobot --where`, and verify's checks of the quality columns.

The injected-faults demo goes through `focal-prep run --stage qc` (ingest, annotate, masks, qc:
no teachers); the release-level checks share the session's synthetic demo release (conftest).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from focal_prep.cli import main
from focal_prep.errors import ConfigError
from focal_prep.release import ReleaseReader
from focal_prep.release.verify import verify_release
from focal_prep.release.writer import parquet_bytes

from .test_release import failed, rehash, release_files, rewrite_manifest, writable_copy


def _json_out(capsys, argv: list[str]) -> dict:
    capsys.readouterr()
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


@pytest.fixture(scope="session")
def faults_demo(tmp_path_factory) -> Path:
    """The injected-faults demo (`focal-prep demo --kind faults`), its qc stage run by the CLI."""
    out = tmp_path_factory.mktemp("faults") / "faults"
    assert main(["demo", str(out), "--kind", "faults", "--size", "64"]) == 0
    assert main(["run", str(out / "run.yaml"), "--stage", "qc", "--quiet"]) == 0
    return out


def test_qc_finds_every_injected_fault_and_flags_no_clean_episode(faults_demo, capsys):
    injected = {int(k): v for k, v in json.loads((faults_demo / "faults.json").read_text())["episodes"].items()}
    assert any(v for v in injected.values()) and any(not v for v in injected.values())
    rep = _json_out(capsys, ["qc", str(faults_demo / "run.yaml"), "--json"])
    found = {e["episode_index"]: sorted(e["qc_flags"]) for e in rep["episodes"]}
    assert found == {e: sorted(v) for e, v in injected.items()}  # every fault found, exactly; clean episodes unflagged
    by_ep = {e["episode_index"]: e for e in rep["episodes"]}
    m = by_ep[2]["qc"]["measurements"]  # the idle stretch: 30 frames = 3 s at 10 fps
    assert m["idle"]["version"] and by_ep[2]["longest_idle_s"] >= 2.9
    assert by_ep[3]["frozen_frames"] >= 10 and by_ep[0]["frozen_frames"] == 0
    assert by_ep[4]["black_frames"] == 1 and by_ep[5]["max_step_s"] > 0.5 > by_ep[0]["max_step_s"]
    assert by_ep[6]["success"] is False and by_ep[0]["success"] is True
    # --strict: a flagged episode fails a script; the clean ones pass
    assert main(["qc", str(faults_demo / "run.yaml"), "--strict"]) == 1
    assert main(["qc", str(faults_demo / "run.yaml"), "--strict", "--episodes", "0,1"]) == 0


def test_qc_of_a_release_json_matches_its_episodes_table(demo_release, capsys):
    _, rel = demo_release
    rep = _json_out(capsys, ["qc", str(rel), "--json"])
    eps = ReleaseReader(rel, scopes=()).episodes
    assert [e["episode_index"] for e in rep["episodes"]] == eps["episode_index"].to_pylist()
    man = json.loads((rel / "manifest.json").read_text())
    for e, flags, idle in zip(rep["episodes"], eps["qc_flags"].to_pylist(), eps["idle_fraction"].to_pylist()):
        assert e["qc_flags"] == flags and e["idle_fraction"] == pytest.approx(idle)
        ms = e["qc"]["measurements"]
        assert {k: v["version"] for k, v in ms.items() if v} == {k: v for k, v in man["quality"]["measurements"].items() if ms.get(k)}
    capsys.readouterr()
    assert main(["qc", str(rel)]) == 0
    table = capsys.readouterr().out
    assert "episode" in table and "flags" in table and f"{len(rep['episodes'])} episodes measured" in table


def test_where_filters_rows_and_leaves_the_release_unchanged(demo_release, capsys):
    _, rel = demo_release
    before = release_files(rel)
    full = ReleaseReader(rel, scopes=())
    idle = np.asarray(full.table["idle"].to_numpy(zero_copy_only=False), bool)
    assert 0 < idle.sum() < len(idle)  # the demo has idle frames (the gripper-only commands) and moving ones
    r = ReleaseReader(rel, scopes=(), where="not idle")
    assert len(r) == int((~idle).sum())
    assert not any(r.column("idle")) and all(not r[i]["idle"] for i in (0, len(r) - 1))
    first_idle = int(np.nonzero(idle)[0][0])
    ep, fr = full.table["episode_index"][first_idle].as_py(), full.table["frame_index"][first_idle].as_py()
    with pytest.raises(KeyError, match="left out by where="):
        r.get(ep, fr)
    # an episode-level column and the SQL rule for unknowns: the demo has no success column
    r1 = ReleaseReader(rel, scopes=(), where="episode_index == 1 and not idle")
    assert len(r1) == int(((full.table["episode_index"].to_numpy() == 1) & ~idle).sum()) > 0
    assert len(ReleaseReader(rel, scopes=(), where="success")) == len(ReleaseReader(rel, scopes=(), where="not success")) == 0
    assert len(ReleaseReader(rel, scopes=(), where='not flag("frozen")')) == len(full)
    with pytest.raises(ConfigError, match="where="):
        ReleaseReader(rel, scopes=(), where="__import__('os')")
    rep = _json_out(capsys, ["qc", str(rel), "--json", "--where", "not idle"])
    assert rep["selection"]["rows"] == len(r) and rep["selection"]["of_rows"] == len(full)
    assert release_files(rel) == before  # the filter changed what the loader returns, not the release


def test_export_lerobot_where_writes_the_selected_episodes(demo_release, demo_src, tmp_path, capsys):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    _, rel = demo_release
    before = release_files(rel)
    full = ReleaseReader(rel, scopes=())
    n_eps = full.episodes.num_rows
    assert n_eps >= 2
    out = tmp_path / "subset"
    assert main(["export", "lerobot", str(rel), "--dataset", str(demo_src / "dataset"), "--out", str(out), "--where", "episode_index != 0 and not idle"]) == 0
    assert "source episodes [1" in capsys.readouterr().out
    ds = LeRobotDataset("focal-prep/subset", root=out)
    assert ds.num_episodes == n_eps - 1
    lengths = dict(zip(full.episodes["episode_index"].to_pylist(), full.episodes["length"].to_pylist()))
    assert ds.num_frames == sum(v for e, v in lengths.items() if e != 0)
    t = pq.read_table(sorted((out / "data").rglob("*.parquet"))[0])
    src = t["focal_prep.source_episode_index"].to_pylist()
    assert 0 not in src and set(src) <= set(lengths)
    sel, idl = t["focal_prep.selected"].to_pylist(), t["focal_prep.idle"].to_pylist()
    assert sel == [not x for x in idl] and any(idl)  # the kept episodes' frames the filter left out are marked
    assert "focal_prep/qc_flags" in ds.meta.episodes.column_names
    assert release_files(rel) == before
    assert main(["export", "lerobot", str(rel), "--dataset", str(demo_src / "dataset"), "--out", str(tmp_path / "none"), "--where", "episode_index < 0"]) == 2
    assert not (tmp_path / "none").exists()


def _rewrite(rel: Path, name: str, fn) -> None:
    t = fn(pq.read_table(rel / name))
    os.chmod(rel / name, 0o644)
    (rel / name).write_bytes(parquet_bytes(t))
    rewrite_manifest(rel, lambda m: rehash(rel, name, m))


def test_verify_checks_the_quality_columns(demo_release, tmp_path):
    _, rel = demo_release
    rep = verify_release(rel)
    assert rep.ok and {"quality: columns", "rows.parquet: idle = the qc idle ranges"} <= {c.name for c in rep.checks}

    a = writable_copy(rel, tmp_path / "a")  # an idle frame turned active, consistently rehashed
    def flip(t):
        v = t["idle"].to_pylist()
        v[v.index(True)] = False
        return t.set_column(t.schema.get_field_index("idle"), "idle", pa.array(v, pa.bool_()))
    _rewrite(a, "rows.parquet", flip)
    assert any(x.startswith("rows.parquet: idle") for x in failed(verify_release(a))), failed(verify_release(a))

    b = writable_copy(rel, tmp_path / "b")  # an edited headline number of episodes.parquet
    def edit(t):
        v = t["idle_fraction"].to_pylist()
        v[1] = 0.99
        return t.set_column(t.schema.get_field_index("idle_fraction"), "idle_fraction", pa.array(v, t.schema.field("idle_fraction").type))
    _rewrite(b, "episodes.parquet", edit)
    f = failed(verify_release(b))
    assert any(x.startswith("episodes.parquet: quality columns") and "episode 1: columns ['idle_fraction']" in x for x in f), f


def test_a_converted_recording_is_calibrated_from_its_camera_info_and_static_transform(tmp_path, capsys):
    """`convert mcap` with `cameras.<view>.extrinsics` -> meta/camera_info.json -> the qc stage's
    calibration (K from CameraInfo, the static pose on every frame) and timing of the true clock."""
    import yaml

    from focal_prep.config import load_mcap_config
    from focal_prep.convert.mcap import convert_mcap

    from .mcap_writers import K, write_ros2
    from .test_mcap import config

    rec = write_ros2(tmp_path / "rec" / "ep_a.mcap")
    pose = {"frame": "base", "translation": [0.5, 0.0, 1.0], "rotation_xyzw": [0.0, 0.0, 0.0, 1.0]}
    cams = {"image": {"topic": "/camera/image/compressed", "info_topic": "/camera/camera_info", "extrinsics": pose}}
    convert_mcap(load_mcap_config(config(tmp_path, rec.parent, cameras=cams)))
    run = tmp_path / "run.yaml"
    run.write_text(yaml.safe_dump({"dataset": {"root": "lerobot"}, "views": {"geometry": ["image"], "motion": "image"},
                                   "horizon": 2, "clip_frames": 2, "output_root": "out"}))
    assert main(["run", str(run), "--stage", "qc", "--quiet"]) == 0
    (e,) = _json_out(capsys, ["qc", str(run), "--json"])["episodes"]
    cal = e["qc"]["measurements"]["calibration"]
    assert cal["source"] == "camera-info" and cal["frame"] == "base"
    v = cal["views"]["image"]
    assert np.asarray(v["K"]).reshape(-1).tolist() == K and v["camera"] == "/camera/camera_info" and v["moving"] is False
    assert np.allclose(v["world_from_camera"], [[1, 0, 0, 0.5], [0, 1, 0, 0], [0, 0, 1, 1.0], [0, 0, 0, 1]])
    tm = e["qc"]["measurements"]["timing"]
    assert tm["steps"] == e["length"] - 1 and 0 < e["jitter_s"] < 0.01 and e["qc_flags"] == []  # the writer's 4 ms jitter, measured on acquisition_time
