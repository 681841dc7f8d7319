"""export lerobot: a LeRobot v3.0 copy with subtask rows in ``language_persistent``, read back
by ``LeRobotDataset`` and resolved with LeRobot's own ``active_at``."""

import json
import shutil
from pathlib import Path

import pytest

from focal_prep.config import load_run_config
from focal_prep.errors import ConfigError, DataError
from focal_prep.export.evidence import IDLE
from focal_prep.export.lerobot_language import EXTRA_FINGERPRINT, EXTRA_VALIDITY, export_lerobot, subtask_rows
from focal_prep.hashing import sha256_file
from focal_prep.release import ReleaseReader


def tree_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): sha256_file(p) for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def exported(demo_release, tmp_path_factory):
    cfg_path, rel = demo_release
    cfg = load_run_config(cfg_path)
    src = cfg.path(cfg.dataset.root)
    before = tree_hashes(src)
    out = tmp_path_factory.mktemp("export") / "lerobot_lang"
    res = export_lerobot(rel, src, out)
    return {"cfg": cfg, "rel": rel, "src": src, "out": out, "res": res, "before": before}


def test_subtask_rows_one_per_boundary_with_the_frame_timestamp():
    rows = subtask_rows([0.0, 0.1, 0.2, 0.3], [0, 0, 1, 1], ["a", "a", "b", "b"])
    assert [(r["content"], r["timestamp"]) for r in rows] == [("a", 0.0), ("b", 0.2)]
    assert all(r["style"] == "subtask" and r["role"] == "assistant" and r["camera"] is None for r in rows)
    assert subtask_rows([0.0, 0.1], [-1, -1], ["", ""]) == []  # an excluded episode has no subtask


def test_lerobot_dataset_reads_the_subtasks_back(exported):
    from lerobot.datasets.language import LANGUAGE_EVENTS, LANGUAGE_PERSISTENT
    from lerobot.datasets.language_render import active_at
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out, reader = exported["out"], ReleaseReader(exported["rel"], scopes=())
    ds = LeRobotDataset(exported["cfg"].dataset.repo_id, root=out, video_backend="pyav")
    assert LANGUAGE_PERSISTENT in ds.meta.features and ds.meta.has_language_columns
    assert len(ds) == len(reader)
    sub, text, frame = reader.column("subtask_index"), reader.column("subtask_text").to_pylist(), reader.column("frame_index")
    geo, mot = reader.column("geometry_valid_subtask"), reader.column("motion_valid_subtask")
    boundaries = [i for i in range(len(reader)) if frame[i] == 0 or sub[i] != sub[i - 1]]
    checked = sorted(set(boundaries) | {max(b - 1, 0) for b in boundaries})  # each boundary and the frame before it
    assert len(boundaries) >= 4
    for i in checked:
        s = ds[i]
        assert (int(s["episode_index"]), int(s["frame_index"])) == (reader.column("episode_index")[i], frame[i])
        row = active_at(float(s["timestamp"]), persistent=s[LANGUAGE_PERSISTENT], style="subtask")
        assert row is not None and row["content"] == text[i], (i, row, text[i])
        assert s[LANGUAGE_EVENTS] == []
        assert bool(s["focal_prep.geometry_valid"]) == geo[i] and bool(s["focal_prep.motion_valid"]) == mot[i]
        assert s[EXTRA_FINGERPRINT] == reader.manifest["release_fingerprint"]
    # the persistent slice is the same on every frame of an episode, one row per boundary
    ep0 = [i for i in range(len(reader)) if reader.column("episode_index")[i] == reader.column("episode_index")[0]]
    rows = ds[ep0[0]][LANGUAGE_PERSISTENT]
    assert rows == ds[ep0[-1]][LANGUAGE_PERSISTENT]
    assert [r["content"] for r in rows] == [text[i] for i in boundaries if i in ep0]
    assert exported["res"]["subtask_rows"] == len(boundaries)


def test_info_json_declares_lerobots_language_features_and_the_extras(exported):
    from lerobot.datasets.language import language_feature_info

    info = json.loads((exported["out"] / "meta" / "info.json").read_text())
    src_info = json.loads((exported["src"] / "meta" / "info.json").read_text())
    for k, v in language_feature_info().items():
        assert info["features"][k] == {**v, "shape": list(v["shape"])}
    assert {k for k in info["features"]} - {k for k in src_info["features"]} == {*language_feature_info(), *EXTRA_VALIDITY, EXTRA_FINGERPRINT, IDLE}  # the demo has no calibration: no extrinsics
    assert {k: v for k, v in info.items() if k != "features"} == {k: v for k, v in src_info.items() if k != "features"}


def test_the_source_is_never_modified_and_videos_are_copied_verbatim(exported):
    assert tree_hashes(exported["src"]) == exported["before"]
    after = tree_hashes(exported["out"])
    videos = {k: v for k, v in exported["before"].items() if k.startswith("videos/")}
    assert videos and all(after[k] == v for k, v in videos.items())
    assert not [p for p in exported["out"].parent.iterdir() if p.name.startswith(".")]  # no temporary folder left


def test_same_inputs_give_the_same_bytes_and_no_extras_means_only_language(exported, tmp_path):
    again = export_lerobot(exported["rel"], exported["src"], tmp_path / "again")
    assert tree_hashes(Path(again["path"])) == tree_hashes(exported["out"])
    bare = export_lerobot(exported["rel"], exported["src"], tmp_path / "bare", extras=False)
    info = json.loads((Path(bare["path"]) / "meta" / "info.json").read_text())
    assert not [k for k in info["features"] if k.startswith("focal_prep.")]


def test_bad_inputs_are_named(exported, tmp_path, v20_dataset):
    rel, src = exported["rel"], exported["src"]
    with pytest.raises(ConfigError, match="already exists"):
        export_lerobot(rel, src, exported["out"])
    with pytest.raises(DataError, match="v3.0") as e:
        export_lerobot(rel, v20_dataset, tmp_path / "x")
    assert "info.json" in str(e.value)
    other = tmp_path / "other"
    shutil.copytree(src, other)
    info = json.loads((other / "meta" / "info.json").read_text())
    info["robot_type"] = "something else"
    (other / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(DataError, match="not the release's source"):
        export_lerobot(rel, other, tmp_path / "y")
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
