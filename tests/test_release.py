"""Releases: determinism, immutability, verify and its corruption cases, loaders."""

import json
import os
import pickle
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from focal_prep.config import load_run_config
from focal_prep.engine import build_plan, run_plan
from focal_prep.errors import ReleaseError
from focal_prep.hashing import sha256_file
from focal_prep.release import ReleaseReader
from focal_prep.release.reader import torch_dataset
from focal_prep.release.verify import manifest_digest, verify_release
from focal_prep.release.writer import parquet_bytes, write_release

from .conftest import copy_demo


def release_files(rel: Path) -> dict[str, bytes]:
    return {str(p.relative_to(rel)): p.read_bytes() for p in sorted(rel.rglob("*")) if p.is_file()}


def writable_copy(rel: Path, dst: Path) -> Path:
    shutil.copytree(rel, dst)
    for p in [dst, *dst.rglob("*")]:
        os.chmod(p, 0o755 if p.is_dir() else 0o644)
    return dst


def failed(rep) -> list[str]:
    return [f"{c.name}: {c.detail}" for c in rep.failures()]


def rewrite_manifest(rel: Path, edit) -> None:
    m = json.loads((rel / "manifest.json").read_text())
    edit(m)
    m["manifest_digest"] = manifest_digest(m)  # a consistent (but wrong) writer
    (rel / "manifest.json").write_text(json.dumps(m, indent=2, sort_keys=True))


def rehash(rel: Path, name: str, m: dict) -> None:
    entry = m["rows"] if name == "rows.parquet" else m["episodes"] if name == "episodes.parquet" else m["statistics_file"] if name == "stats.npz" else next(s for s in m["shards"] if s["path"] == name)
    entry["bytes"], entry["sha256"] = (rel / name).stat().st_size, sha256_file(rel / name)


def test_verify_passes_on_the_demo_release(demo_release):
    cfg_path, rel = demo_release
    rep = verify_release(rel, config=cfg_path)
    assert rep.ok, rep.describe()
    assert len(rep.checks) > 40
    assert verify_release(rel / "manifest.json").ok


def test_same_inputs_give_byte_identical_releases(demo_release, demo_src, tmp_path):
    cfg_path, rel = demo_release
    other = load_run_config(copy_demo(demo_src, tmp_path / "again", **{"stages.geometry.audit.rows": [[0, 5], [1, 0]], "stages.motion.audit.rows": [[0, 5]]}))
    assert run_plan(build_plan(other), progress=False).ok
    rel2 = other.path(other.output_root) / "releases/synthetic-demo/1"
    assert release_files(rel2) == release_files(rel)


def test_release_is_immutable(demo_release):
    _, rel = demo_release
    man = json.loads((rel / "manifest.json").read_text())
    with pytest.raises(ReleaseError, match="releases are immutable: bump stages.release.version"):
        write_release(rel, "0" * 64, [], rel, {}, 10)
    assert write_release(rel, man["release_fingerprint"], [], rel, {}, 10)["written"] is False
    assert all(not os.access(p, os.W_OK) or os.geteuid() == 0 for p in rel.rglob("*.npy"))
    assert oct(os.stat(rel / "manifest.json").st_mode & 0o777) == "0o444"


@pytest.fixture()
def rel_copy(demo_release, tmp_path):
    return writable_copy(demo_release[1], tmp_path / "rel")


def test_flipped_byte(rel_copy):
    p = rel_copy / "shards/geometry_subtask-00000.npy"
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0x01
    p.write_bytes(bytes(data))
    assert failed(verify_release(rel_copy)) == [
        f"file shards/geometry_subtask-00000.npy: SHA-256 {sha256_file(p)[:12]} != manifest {json.loads((rel_copy / 'manifest.json').read_text())['shards'][0]['sha256'][:12]} (corrupted, or from another release)"]


def test_truncated_shard(rel_copy):
    p = rel_copy / "shards/motion_full-00000.npy"
    p.write_bytes(p.read_bytes()[:-100])
    f = failed(verify_release(rel_copy))
    assert len(f) == 1 and "motion_full-00000.npy" in f[0] and "truncated or replaced" in f[0]


def test_shard_from_another_release(rel_copy, demo_copy):
    cfg = load_run_config(demo_copy(**{"stages.geometry.teacher.seed": 1, "stages.release": {"name": "other", "version": "1"}}))
    assert run_plan(build_plan(cfg), progress=False).ok
    other = cfg.path(cfg.output_root) / "releases/other/1"
    shutil.copyfile(other / "shards/geometry_full-00000.npy", rel_copy / "shards/geometry_full-00000.npy")
    f = failed(verify_release(rel_copy))
    assert len(f) == 1 and "geometry_full-00000.npy" in f[0] and "from another release" in f[0]


def _rewrite_rows(rel: Path, fn) -> None:
    t = pq.read_table(rel / "rows.parquet")
    t = fn(t)
    os.chmod(rel / "rows.parquet", 0o644)
    (rel / "rows.parquet").write_bytes(parquet_bytes(t))
    rewrite_manifest(rel, lambda m: rehash(rel, "rows.parquet", m))


def test_missing_row(rel_copy):
    import pyarrow as pa

    _rewrite_rows(rel_copy, lambda t: pa.concat_tables([t.slice(0, 7), t.slice(8)]))
    f = failed(verify_release(rel_copy))
    assert any("exactly one row per source frame: 1 source frames have no row (first: episode 0 frame 7)" in x for x in f)
    assert any(x.startswith("row count") for x in f)


def test_duplicated_row(rel_copy):
    import pyarrow as pa

    _rewrite_rows(rel_copy, lambda t: pa.concat_tables([t.slice(0, 8), t.slice(7)]))
    f = failed(verify_release(rel_copy))
    assert any("1 rows are duplicated (first: episode 0 frame 7)" in x for x in f)


def _regroup_rows(rel: Path, t, group_rows: int) -> None:
    """rows.parquet rewritten from table t in small row groups (episodes span groups), manifest rehashed."""
    os.chmod(rel / "rows.parquet", 0o644)
    pq.write_table(t, rel / "rows.parquet", row_group_size=group_rows, compression="zstd")
    rewrite_manifest(rel, lambda m: rehash(rel, "rows.parquet", m))


def test_verify_reads_rows_row_group_by_row_group(rel_copy):
    """Every check holds across row groups, with episodes split between groups; a row removed at
    a group boundary and a key edited inside a later group are each named by episode and frame."""
    import pyarrow as pa

    t = pq.read_table(rel_copy / "rows.parquet")
    _regroup_rows(rel_copy, t, 7)
    assert pq.ParquetFile(rel_copy / "rows.parquet").num_row_groups > 10
    rep = verify_release(rel_copy)
    assert rep.ok, rep.describe()
    _regroup_rows(rel_copy, pa.concat_tables([t.slice(0, 14), t.slice(15)]), 7)  # frame 14 of episode 0: the first row of a group
    f = failed(verify_release(rel_copy))
    assert any("exactly one row per source frame: 1 source frames have no row (first: episode 0 frame 14)" in x for x in f), f
    ep1 = t["episode_index"].to_pylist().index(1)  # the first row of episode 1 (in a later group)
    vals = t["index"].to_pylist()
    vals[ep1 + 3] += 1000
    _regroup_rows(rel_copy, t.set_column(t.schema.get_field_index("index"), "index", pa.array(vals, pa.int64())), 7)
    f = failed(verify_release(rel_copy))
    assert f == ["global index = episode start + frame: 1 rows, first: episode 1 frame 3"], f


def _rewrite_episodes(rel: Path, column: str, episode: int, value, rehash_it: bool) -> None:
    import pyarrow as pa

    t = pq.read_table(rel / "episodes.parquet")
    vals = t[column].to_pylist()
    vals[t["episode_index"].to_pylist().index(episode)] = value
    t = t.set_column(t.schema.get_field_index(column), column, pa.array(vals, t.schema.field(column).type))
    os.chmod(rel / "episodes.parquet", 0o644)
    (rel / "episodes.parquet").write_bytes(parquet_bytes(t))
    if rehash_it:
        rewrite_manifest(rel, lambda m: rehash(rel, "episodes.parquet", m))


def test_episodes_file_holds_the_per_episode_provenance(demo_release):
    _, rel = demo_release
    man = json.loads((rel / "manifest.json").read_text())
    assert "episodes" not in man["source"] and "annotations" not in man  # the manifest does not grow with the dataset
    reader = ReleaseReader(rel)
    eps = reader.episodes
    assert eps.num_rows == man["episodes"]["count"] == sum(v["episodes"] for v in man["splits"].values())
    assert eps["episode_index"].to_pylist() == sorted(eps["episode_index"].to_pylist())
    assert sum(eps["length"].to_pylist()) == man["counts"]["rows"]
    e0 = reader.episode(0)
    assert e0["annotator"]["kind"] == man["annotator"]["kind"] and e0["subtask_starts"][0] == 0 and len(e0["fingerprint"]) == 64
    for stage, fp in man["stage_fingerprints"].items():
        if isinstance(fp, dict):
            assert all(len(x) == 64 for x in eps[fp["episodes_column"]].to_pylist())
    with pytest.raises(KeyError, match="no episode 99"):
        reader.episode(99)


def test_tampered_episodes_file_names_the_file_and_the_episode(rel_copy):
    _rewrite_episodes(rel_copy, "split", 1, "tampered", rehash_it=False)
    f = failed(verify_release(rel_copy))
    assert any(x.startswith("file episodes.parquet: ") for x in f)  # its size or SHA-256 differs from the manifest's
    assert any(x.startswith("episodes.parquet: agrees with rows.parquet") and "episode 1: split 'tampered', rows.parquet says" in x for x in f), f


def test_consistently_tampered_episodes_file(rel_copy):
    """A rewritten episodes.parquet with a matching manifest entry still fails on its content."""
    _rewrite_episodes(rel_copy, "global_from", 1, 12345, rehash_it=True)
    f = failed(verify_release(rel_copy))
    assert any(x.startswith("episodes.parquet: agrees with rows.parquet") and "episode 1: global_from 12345" in x for x in f), f
    assert not any(x.startswith("file ") for x in f)


def test_tampered_episode_fingerprint(rel_copy):
    _rewrite_episodes(rel_copy, "fingerprint_pool", 0, "0" * 64, rehash_it=True)
    f = failed(verify_release(rel_copy))
    assert f == ["episodes.parquet: per-episode stage fingerprints: pool: column differs from the manifest's digest"]


def test_older_schema_is_named(rel_copy):
    rewrite_manifest(rel_copy, lambda m: m.update(schema_version="focal-prep/release@1"))
    f = failed(verify_release(rel_copy))
    assert len(f) == 1 and f[0].startswith("manifest schema version: focal-prep/release@1 is an older release layout")


def test_tampered_statistics(rel_copy):
    with np.load(rel_copy / "stats.npz") as z:
        d = {k: z[k] for k in z.files}
    d["motion|subtask|std"] = d["motion|subtask|std"] * 1.01
    from focal_prep.atomic import write_npz_atomic

    os.chmod(rel_copy / "stats.npz", 0o644)
    write_npz_atomic(rel_copy / "stats.npz", d)
    rewrite_manifest(rel_copy, lambda m: rehash(rel_copy, "stats.npz", m))
    f = failed(verify_release(rel_copy))
    assert len(f) == 1 and f[0].startswith("statistics motion/subtask re-derived: mean off by")
    assert float(f[0].split("std off by ")[1].split(",")[0]) > 1e-3


def test_edited_manifest(rel_copy):
    m = json.loads((rel_copy / "manifest.json").read_text())
    m["counts"]["geometry"]["full"] += 1
    (rel_copy / "manifest.json").write_text(json.dumps(m))
    f = failed(verify_release(rel_copy))
    assert any(x.startswith("manifest digest: the manifest was edited") for x in f)
    assert any(x.startswith("geometry/full: valid count") for x in f)
    m.pop("teachers")
    (rel_copy / "manifest.json").write_text(json.dumps(m))
    f = failed(verify_release(rel_copy))
    assert f == ["manifest matches schema: (root): 'teachers' is a required property"]


def test_validity_rule_violation(rel_copy):
    """A non-zero target on an invalid row, written by a consistent but wrong writer."""
    t = pq.read_table(rel_copy / "rows.parquet").to_pydict()
    i = next(i for i, v in enumerate(t["motion_valid_full"]) if not v)
    p = rel_copy / "shards/motion_full-00000.npy"
    arr = np.load(p)
    arr[i, 0] = 1.0
    os.chmod(p, 0o644)
    np.save(p, arr)
    rewrite_manifest(rel_copy, lambda m: rehash(rel_copy, "shards/motion_full-00000.npy", m))
    f = failed(verify_release(rel_copy))
    assert any(x.startswith("motion/full: invalid rows are exact zeros: 1 rows, first: episode") for x in f)


def test_fingerprints_checked_against_config(demo_release, demo_src, tmp_path):
    cfg_path, rel = demo_release
    # the same output root (its caches hold the upstream outputs later stages are keyed on)
    changed = copy_demo(demo_src, tmp_path / "changed", **{"stages.geometry.audit.rows": [[0, 5], [1, 0]], "stages.motion.audit.rows": [[0, 5]],
                                                           "horizon": 12, "output_root": str(cfg_path.parent / "out")})
    f = failed(verify_release(rel, config=changed))
    assert "config matches the release's: the config differs from the one recorded in the manifest" in f
    # motion's own inputs changed; what reads motion's output waits for it to be computed
    assert any(x.startswith("stage fingerprints match the config and dataset: differ for: motion; cannot be checked for: pool, stats, release") for x in f), f
    # a fresh output root: fingerprints keyed on upstream outputs cannot be known, and verify says so
    fresh = copy_demo(demo_src, tmp_path / "fresh")
    f = failed(verify_release(rel, config=fresh))
    assert any(x.startswith("stage fingerprints match the config and dataset: cannot be checked for: annotate") and "run `focal-prep run`" in x for x in f), f
    assert verify_release(rel, config=cfg_path).ok  # the config that built it, with its cache


def test_numpy_reader(demo_release):
    _, rel = demo_release
    raw = ReleaseReader(rel, scopes=("subtask", "full"), raw=True)
    std = ReleaseReader(rel, scopes=("subtask", "full"))
    assert len(raw) == json.loads((rel / "manifest.json").read_text())["counts"]["rows"]
    r, s = raw.get(1, 3), std.get(1, 3)
    assert r["episode_index"] == 1 and r["frame_index"] == 3 and r["subtask_text"]
    st = raw.stats
    assert np.allclose(s["geometry_subtask"], (r["geometry_subtask"] - st["geometry|subtask|mean"]) / st["geometry|subtask|std"], atol=1e-5)
    assert raw.by_index(r["index"])["frame_index"] == 3
    with pytest.raises(KeyError, match="no row for episode 9, frame 0"):
        raw.get(9, 0)
    _ = raw[0]
    clone = pickle.loads(pickle.dumps(raw))  # picklable for grain / DataLoader workers
    assert clone._open == {} and np.array_equal(clone.get(1, 3)["motion_full"], r["motion_full"])
    # an invalid row is exact zeros raw
    last = raw.get(0, raw.episode(0)["length"] - 1)
    assert not last["motion_valid_full"] and not last["motion_full"].any()
    # a batch read gives the same values as row reads; columns come as NumPy (numbers, per-view lists) or Arrow (text)
    pos = [len(std) - 1, 0, 5, 5, 17]
    b = std.batch(pos)
    for j, i in enumerate(pos):
        row = std[i]
        for k, v in row.items():
            assert np.array_equal(v, b[k][j]) if isinstance(v, np.ndarray) else v == b[k][j], k
    assert b["geometry_subtask"].dtype == np.float32 and b["index"].dtype == np.int64 and b["geometry_valid_full"].dtype == bool
    with pytest.raises(IndexError):
        std.batch([0, len(std)])
    assert isinstance(std.column("index"), np.ndarray) and std.column("geometry_view_mass_full").shape == (len(std), 2)
    assert std.column("subtask_text").to_pylist()[pos[2]] == std[pos[2]]["subtask_text"]
    for i in range(0, len(std), 7):  # every key lookup agrees with the row position
        r = std[i]
        assert std.position(r["episode_index"], r["frame_index"]) == i and std.by_index(r["index"])["frame_index"] == r["frame_index"]
    with pytest.raises(KeyError):
        std.by_index(10**12)


def test_torch_dataset_and_lerobot_join(demo_release, demo_src):
    import torch
    from torch.utils.data import DataLoader

    _, rel = demo_release
    ds = torch_dataset(rel)
    batch = next(iter(DataLoader(ds, batch_size=4)))
    assert batch["geometry_subtask"].shape == (4, 2048) and batch["motion_subtask"].dtype == torch.float32
    from examples.attach_targets import attach_targets

    rows = attach_targets(demo_src / "dataset", rel, indices=[0, 60])
    for sample, target in rows:
        assert int(sample["episode_index"]) == target["episode_index"] and int(sample["frame_index"]) == target["frame_index"]
        assert sample["observation_image_shape"] == (3, 64, 64)


def test_shard_stream_writes_what_np_save_writes(tmp_path):
    """Shards are streamed episode by episode; the files equal np.save of each slice, sized by shard_rows."""
    from focal_prep.atomic import npy_bytes
    from focal_prep.release.writer import ShardStream

    x = np.random.default_rng(0).standard_normal((23, 256)).astype(np.float32)
    st = ShardStream(tmp_path, "motion", "full", n_rows=23, shard_rows=10)
    for a, b in ((0, 4), (4, 4), (4, 17), (17, 23)):  # episodes of 4, 0, 13 and 6 rows
        st.write(x[a:b])
    entries = st.finish()
    assert [(e["row_start"], e["row_stop"]) for e in entries] == [(0, 10), (10, 20), (20, 23)]
    for e in entries:
        assert (tmp_path / e["path"]).read_bytes() == npy_bytes(x[e["row_start"]:e["row_stop"]])
        assert e["sha256"] == sha256_file(tmp_path / e["path"]) and e["bytes"] == (tmp_path / e["path"]).stat().st_size
    with pytest.raises(ReleaseError, match="more target rows than the 23 planned"):
        st.write(x[:1])
