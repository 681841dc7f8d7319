"""ROS 1 bags and rosbag2 sqlite folders (written with rosbags' own writers) through the same
topic mapping and alignment as MCAP; broken bags are flagged by name and never stop the others."""

import sqlite3

import numpy as np
import pytest

from focal_prep.config import load_mcap_config
from focal_prep.convert.mcap import align_recording, convert_mcap, find_recordings
from focal_prep.errors import DataError
from focal_prep.sources import open_source

from .bag_writers import sqlite_file, unindex_ros1, write_ros1, write_rosbag2_sqlite
from .mcap_writers import K, q, write_ros2
from .test_mcap import config


def test_ros1_and_sqlite_bags_align_exactly_like_mcap(tmp_path):
    d = tmp_path / "rec"
    kw = {"duration": 2.0, "jitter": 0.004, "seed": 7}
    paths = {"mcap": write_ros2(d / "a.mcap", **kw), "ros1 bag": write_ros1(d / "b.bag", **kw),
             "rosbag2 sqlite3": write_rosbag2_sqlite(d / "c", **kw), "rosbag2 mcap": write_rosbag2_sqlite(d / "d", storage="mcap", **kw)}
    assert find_recordings(d) == list(paths.values())
    cfg = load_mcap_config(config(tmp_path, d, task={"a": "pick", "b": "place", "c": "push", "d": "pull"}))
    ref = align_recording(paths["mcap"], cfg)
    for fmt, p in paths.items():
        out = align_recording(p, cfg)
        assert out["report"]["format"] == fmt
        for k in ("state", "actions", "acquisition_time"):
            assert np.array_equal(out["arrays"][k], ref["arrays"][k]), (fmt, k)
        assert np.array_equal(out["frames"].array("image"), ref["frames"].array("image")), fmt
        assert np.abs(out["arrays"]["state"][:, :7] - q(out["arrays"]["acquisition_time"])).max() < 1e-5
        assert out["camera_info"]["image"]["K"] == K  # ROS 1 CameraInfo says K, ROS 2 k
    res = convert_mcap(cfg)
    assert res["episodes"] == 4 and all(r["status"] == "ok" for r in res["recordings"])
    src = open_source(cfg.path(cfg.output))
    assert [e.task for e in src.episodes()] == ["pick", "place", "push", "pull"]


def test_broken_bags_are_named_and_the_others_still_convert(tmp_path):
    d = tmp_path / "rec"
    kw = {"duration": 1.0}
    write_ros1(d / "a_good.bag", **kw)
    write_ros1(d / "b_custom.bag", custom_state=True, **kw)
    unindex_ros1(write_ros1(d / "c_unindexed.bag", **kw))
    locked = write_rosbag2_sqlite(d / "d_locked", **kw)
    db = sqlite_file(write_rosbag2_sqlite(d / "e_truncated", **kw))
    db.write_bytes(db.read_bytes()[: int(db.stat().st_size * 0.6)])
    write_rosbag2_sqlite(d / "f_good", **kw)
    cfg = load_mcap_config(config(tmp_path, d))
    writer = sqlite3.connect(sqlite_file(locked))  # a recorder still writing
    writer.execute("BEGIN EXCLUSIVE")
    try:
        res = convert_mcap(cfg)
    finally:
        writer.rollback()
        writer.close()
    by = {r["file"]: r for r in res["recordings"]}
    assert by["a_good.bag"]["status"] == by["f_good"]["status"] == "ok" and res["episodes"] == 2
    reasons = {k: v.get("reason", "") for k, v in by.items()}
    assert "b_custom.bag" in reasons["b_custom.bag"] and "topic /joint_states carries message type 'custom_msgs/msg/ArmState'" in reasons["b_custom.bag"]
    assert "c_unindexed.bag" in reasons["c_unindexed.bag"] and "not indexed" in reasons["c_unindexed.bag"] and "rosbag reindex" in reasons["c_unindexed.bag"]
    assert "d_locked" in reasons["d_locked"] and "locked by another process" in reasons["d_locked"]
    assert "e_truncated" in reasons["e_truncated"] and "truncated or corrupt" in reasons["e_truncated"]
    # once the recorder lets go, that recording is tried again (a locked file is not cached as broken)
    again = convert_mcap(cfg)
    assert again["episodes"] == 3 and again["converted"] == 1 and again["reused"] == 5


def test_unknown_rosbag2_storage_and_bad_metadata_are_named(tmp_path):
    rec = write_rosbag2_sqlite(tmp_path / "rec" / "x", duration=1.0)
    meta = rec / "metadata.yaml"
    meta.write_text(meta.read_text().replace("storage_identifier: sqlite3", "storage_identifier: leveldb"))
    with pytest.raises(DataError, match="rosbag2 storage 'leveldb'"):
        align_recording(rec, load_mcap_config(config(tmp_path, rec)))
    meta.write_text("not: [yaml")
    with pytest.raises(DataError, match="unreadable rosbag2 metadata"):
        align_recording(rec, load_mcap_config(config(tmp_path, rec)))


def test_rosbag2_mcap_folder_with_a_missing_file_is_named(tmp_path):
    rec = write_rosbag2_sqlite(tmp_path / "rec" / "m", duration=1.0, storage="mcap")
    for f in rec.glob("*.mcap"):
        f.unlink()
    with pytest.raises(DataError, match=r"file .*m: recording cannot be read \(FileNotFoundError"):
        align_recording(rec, load_mcap_config(config(tmp_path, rec)))
