"""Reading LeRobot v3.0 (through lerobot), v2.1 and v2.0 datasets, and rejecting bad ones."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from focal_prep.errors import DataError
from focal_prep.sources import open_source

from .lerobot_layouts import write_layout


def tree_digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


@pytest.mark.parametrize("version", ["v2.0", "v2.1"])
def test_v2_layouts(version, tmp_path, layout_episodes):
    root = write_layout(tmp_path / version, version, layout_episodes)
    before = tree_digest(root)
    src = open_source(root)
    assert src.version == version
    eps = src.episodes()
    assert [e.episode_index for e in eps] == [0, 1]
    assert [e.length for e in eps] == [len(e["state"]) for e in layout_episodes]
    assert eps[0].task == layout_episodes[0]["task"]
    assert eps[1].global_from == eps[0].length
    assert set(eps[0].cameras) == {"image", "wrist_image"} and eps[0].cameras["image"].height == 32
    for ep, truth in zip(eps, layout_episodes):
        src.check_rows(ep)
        for key in ("image", "wrist_image"):
            frames = src.frames(ep, key)
            assert frames.shape == truth[key].shape and frames.dtype == np.uint8
            err = np.abs(frames.astype(int) - truth[key]).mean()
            assert err == 0 if version == "v2.0" else err < 4  # PNG is exact, h264 close
        assert np.allclose(src.column(ep, "state"), truth["state"])
    assert len({e.fingerprint for e in eps}) == 2
    assert tree_digest(root) == before  # the dataset is never modified


def test_v3_through_lerobot(demo_src):
    root = demo_src / "dataset"
    before = tree_digest(root)
    src = open_source(root)
    assert src.version == "v3.0"
    eps = src.episodes()
    assert len(eps) == 2
    from focal_prep.demo import synthetic

    truth = synthetic.generate(1, seed=3)
    for ep, (task, frames, _) in zip(eps, truth):
        assert ep.task == task and ep.length == len(frames)
        r = synthetic.render_episode(frames, 64)
        got = src.frames(ep, "image")
        assert got.shape == r["image"].shape
        assert np.abs(got.astype(int) - r["image"]).mean() < 6  # AV1 is lossy
    assert eps[1].global_from == eps[0].length
    assert tree_digest(root) == before


def test_fingerprint_follows_content(tmp_path, layout_episodes):
    a = write_layout(tmp_path / "a", "v2.0", layout_episodes)
    changed = [dict(e) for e in layout_episodes]
    changed[1] = dict(changed[1], state=changed[1]["state"] + 1)
    b = write_layout(tmp_path / "b", "v2.0", changed)
    fa, fb = [e.fingerprint for e in open_source(a).episodes()], [e.fingerprint for e in open_source(b).episodes()]
    assert fa[0] == fb[0] and fa[1] != fb[1]


def test_missing_folder_and_unknown_version(tmp_path, v20_dataset):
    with pytest.raises(DataError, match="does not exist"):
        open_source(tmp_path / "nope")
    info = json.loads((v20_dataset / "meta/info.json").read_text())
    info["codebase_version"] = "v1.6"
    (v20_dataset / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DataError, match="unknown codebase_version 'v1.6'") as e:
        open_source(v20_dataset)
    assert "info.json" in str(e.value)


def test_missing_camera_key(v20_dataset):
    src = open_source(v20_dataset)
    with pytest.raises(DataError, match="camera key 'agentview_rgb' is not in the dataset"):
        src.camera("agentview_rgb")


def _rewrite(path: Path, fn) -> None:
    t = pq.read_table(path)
    pq.write_table(fn(t), path)


def test_corrupt_png_names_episode_and_frame(v20_dataset):
    p = v20_dataset / "data/chunk-000/episode_000001.parquet"

    def corrupt(t: pa.Table) -> pa.Table:
        cells = t["image"].to_pylist()
        cells[4] = {"bytes": cells[4]["bytes"][:40], "path": None}
        return t.set_column(t.schema.get_field_index("image"), "image", pa.array(cells, type=t.schema.field("image").type))

    _rewrite(p, corrupt)
    src = open_source(v20_dataset)
    with pytest.raises(DataError) as e:
        src.frames(src.episodes()[1], "image")
    msg = str(e.value)
    assert "episode 1" in msg and "frame 4" in msg and "episode_000001.parquet" in msg and "'image'" in msg


def test_timestamps_disagreeing_with_fps(v20_dataset):
    p = v20_dataset / "data/chunk-000/episode_000000.parquet"

    def shift(t: pa.Table) -> pa.Table:
        ts = t["timestamp"].to_numpy().copy()
        ts[7] += 0.05
        return t.set_column(t.schema.get_field_index("timestamp"), "timestamp", pa.array(ts))

    _rewrite(p, shift)
    src = open_source(v20_dataset)
    with pytest.raises(DataError, match="frame 7.*timestamp 0.75"):
        src.check_rows(src.episodes()[0])


def test_zero_frame_episode(tmp_path, layout_episodes):
    eps = [dict(layout_episodes[0]), {k: (v[:0] if k != "task" else v) for k, v in layout_episodes[1].items()}]
    root = write_layout(tmp_path / "z", "v2.0", eps)
    src = open_source(root)
    with pytest.raises(DataError, match="episode 1.*zero frames"):
        src.check_rows(src.episodes()[1])


def test_corrupt_video_frame(v21_dataset):
    vid = v21_dataset / "videos/chunk-000/image/episode_000000.mp4"
    data = bytearray(vid.read_bytes())
    vid.write_bytes(bytes(data[: len(data) // 2]))  # truncated: later frames are gone
    src = open_source(v21_dataset)
    with pytest.raises(DataError) as e:
        src.frames(src.episodes()[0], "image")
    assert "episode_000000.mp4" in str(e.value) and "episode 0" in str(e.value) and "frame" in str(e.value)


def test_torchcodec_backend_matches_pyav_or_is_refused(demo_src):
    from focal_prep.sources.decode import torchcodec_available

    pyav = open_source(demo_src / "dataset")
    ep = pyav.episodes()[0]
    ref = pyav.frames(ep, "image")
    auto = open_source(demo_src / "dataset", video_backend="auto")
    if torchcodec_available():  # a system FFmpeg is present
        tc = open_source(demo_src / "dataset", video_backend="torchcodec")
        got = tc.frames(ep, "image")
        assert got.shape == ref.shape and np.abs(got.astype(int) - ref).max() <= 2  # the same frames, decoder rounding aside
        assert auto.video_backend == "torchcodec"
    else:
        assert auto.video_backend == "pyav"
        with pytest.raises(DataError, match="torchcodec does not load"):
            open_source(demo_src / "dataset", video_backend="torchcodec").frames(ep, "image")


def test_file_hashes_persist_between_scans(tmp_path, v20_dataset, monkeypatch):
    import focal_prep.hashing as H

    cache = tmp_path / "hashes.json"
    first = open_source(v20_dataset, hash_cache=cache).episodes()
    calls = []
    real = H.sha256_file
    monkeypatch.setattr(H, "sha256_file", lambda p, *a: calls.append(p) or real(p, *a))
    again = open_source(v20_dataset, hash_cache=cache).episodes()
    assert calls == [] and [e.fingerprint for e in again] == [e.fingerprint for e in first]
    p = v20_dataset / "data/chunk-000/episode_000001.parquet"
    p.write_bytes(p.read_bytes())  # same content, new mtime: hashed again, same fingerprint
    third = open_source(v20_dataset, hash_cache=cache).episodes()
    assert [str(c) for c in calls] == [str(p)] and [e.fingerprint for e in third] == [e.fingerprint for e in first]
