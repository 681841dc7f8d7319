"""Write a release directory from the cached per-episode units in one streamed pass.

Memory is bounded by one episode plus one row group, whatever the dataset's size: each
episode's targets go straight into the open shard files (hashed as they are written), its
rows and its provenance into row groups of ``rows.parquet`` and ``episodes.parquet``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..atomic import dumps_json, fsync_dir, make_tmp_dir, tmp_owner_alive, write_bytes_atomic
from ..errors import ReleaseError
from ..hashing import sha256_file
from .layout import (BRANCH_DIMS, EPISODE_GROUP_ROWS, EPISODES, MANIFEST, ROW_GROUP_ROWS, ROWS, SCHEMA_VERSION, SCOPES, STATS,
                     episode_fingerprints_digest, fingerprint_column, shard_name)

BRANCH_FILES = {"geometry": "geometry.npz", "motion": "motion.npz"}


class ShardStream:
    """The ``.npy`` shards of one branch and scope, written row by row as episodes arrive.

    Every shard's size is known in advance (``shard_rows`` rows, the last one the rest), so
    its header goes first and the rows follow; the bytes equal ``np.save`` of the whole
    array, and the SHA-256 is taken while writing (no shard is ever held in memory)."""

    def __init__(self, root: Path, branch: str, scope: str, n_rows: int, shard_rows: int) -> None:
        self.root, self.branch, self.scope, self.dim = root, branch, scope, BRANCH_DIMS[branch]
        self.n_rows, self.shard_rows = n_rows, max(1, int(shard_rows))
        self.entries: list[dict[str, Any]] = []
        self._fh: BinaryIO | None = None
        self._row0 = self._filled = self._size = 0
        self._hash = hashlib.sha256()

    def _open(self) -> None:
        self._size = min(self.shard_rows, self.n_rows - self._row0)
        rel = shard_name(self.branch, self.scope, len(self.entries))
        (self.root / rel).parent.mkdir(parents=True, exist_ok=True)
        self._rel, self._fh, self._filled, self._hash = rel, open(self.root / rel, "wb"), 0, hashlib.sha256()
        self._put(_npy_header((self._size, self.dim)))

    def _put(self, data: bytes) -> None:
        self._fh.write(data)
        self._hash.update(data)

    def _close(self) -> None:
        self._fh.flush()
        os.fsync(self._fh.fileno())
        n_bytes = self._fh.tell()
        self._fh.close()
        self._fh = None
        self.entries.append({"path": self._rel, "branch": self.branch, "scope": self.scope, "row_start": self._row0,
                             "row_stop": self._row0 + self._size, "shape": [self._size, self.dim], "dtype": "float32",
                             "bytes": n_bytes, "sha256": self._hash.hexdigest()})
        self._row0 += self._size

    def write(self, x: np.ndarray) -> None:
        x = np.ascontiguousarray(x, dtype="<f4")
        while len(x):
            if self._fh is None:
                if self._row0 >= self.n_rows:
                    raise ReleaseError(f"{self.branch}/{self.scope}: more target rows than the {self.n_rows} planned")
                self._open()
            take = min(len(x), self._size - self._filled)
            self._put(x[:take].tobytes())
            self._filled += take
            x = x[take:]
            if self._filled == self._size:
                self._close()

    def finish(self) -> list[dict[str, Any]]:
        if self._fh is not None or self._row0 != self.n_rows:
            raise ReleaseError(f"{self.branch}/{self.scope}: {self._row0 + self._filled} target rows written, {self.n_rows} planned")
        if not self.entries:  # no rows at all: one empty shard, so every branch and scope has a file
            self._open()
            self._close()
        return self.entries


def _npy_header(shape: tuple[int, int]) -> bytes:
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": np.lib.format.dtype_to_descr(np.dtype("<f4")), "fortran_order": False, "shape": shape})
    return buf.getvalue()


ROW_TYPES = {
    "episode_index": pa.int64(), "frame_index": pa.int64(), "index": pa.int64(), "split": pa.string(), "excluded": pa.bool_(),
    "task": pa.string(), "subtask_index": pa.int32(), "subtask_text": pa.string(), "entities": pa.list_(pa.string()),
    "motion_clip_complete": pa.bool_(), "motion_crosses_boundary": pa.bool_(),
}
for _s in SCOPES:
    ROW_TYPES |= {f"geometry_valid_{_s}": pa.bool_(), f"geometry_view_valid_{_s}": pa.list_(pa.bool_()), f"geometry_view_mass_{_s}": pa.list_(pa.float32()),
                  f"motion_valid_{_s}": pa.bool_(), f"motion_mass_{_s}": pa.float32()}
ROW_SCHEMA = pa.schema([(k, t) for k, t in ROW_TYPES.items()])


def episode_rows(e: dict[str, Any], geo: dict[str, np.ndarray] | None, mot: dict[str, np.ndarray] | None) -> dict[str, Any]:
    """One episode's rows of rows.parquet, as a column -> values mapping (numpy where it can be)."""
    info, ann = e["info"], e["annotation"]
    T, V = info["length"], len(e["views"])
    zeros_b, zeros_f = np.zeros(T, bool), np.zeros(T, np.float32)
    c: dict[str, Any] = {
        "episode_index": np.full(T, info["episode_index"], np.int64), "frame_index": np.arange(T, dtype=np.int64),
        "index": np.arange(info["global_from"], info["global_from"] + T, dtype=np.int64),
        "split": [e["split"]] * T, "excluded": np.full(T, ann is None), "task": [info["task"]] * T,
    }
    if ann is None:
        c |= {"subtask_index": np.full(T, -1, np.int32), "subtask_text": [""] * T, "entities": [[]] * T}
    else:
        from ..math.schedule import subtask_of_frames

        sub = subtask_of_frames(ann.starts, T)
        c |= {"subtask_index": np.asarray(sub, np.int32), "subtask_text": [ann.subtasks[i].description for i in sub],
              "entities": [list(ann.subtasks[i].entities) for i in sub]}
    c["motion_clip_complete"] = np.asarray(mot["clip_complete"], bool) if mot is not None else zeros_b
    c["motion_crosses_boundary"] = np.asarray(mot["crosses_boundary"], bool) if mot is not None else zeros_b
    for s in SCOPES:
        c[f"geometry_valid_{s}"] = np.asarray(geo[f"valid|{s}"], bool) if geo is not None else zeros_b
        c[f"geometry_view_valid_{s}"] = np.asarray(geo[f"view_valid|{s}"], bool).reshape(T, V) if geo is not None else np.zeros((T, V), bool)
        c[f"geometry_view_mass_{s}"] = np.asarray(geo[f"view_mass|{s}"], np.float32).reshape(T, V) if geo is not None else np.zeros((T, V), np.float32)
        c[f"motion_valid_{s}"] = np.asarray(mot[f"valid|{s}"], bool) if mot is not None else zeros_b
        c[f"motion_mass_{s}"] = np.asarray(mot[f"mass|{s}"], np.float32) if mot is not None else zeros_f
    return c


def rows_table(parts: list[dict[str, Any]]) -> pa.Table:
    """The rows of some episodes (``episode_rows`` outputs, in order) as one Arrow table."""
    cols = {}
    for k, typ in ROW_TYPES.items():
        vals = [p[k] for p in parts]
        if k == "entities":
            cols[k] = pa.array([x for v in vals for x in v], type=typ)
        elif isinstance(typ, pa.ListType):  # [T, V] per episode -> one list of V values per row
            flat = np.concatenate([v.reshape(-1) for v in vals]) if vals else np.zeros(0)
            widths = np.concatenate([np.full(v.shape[0], v.shape[1], np.int32) for v in vals]) if vals else np.zeros(0, np.int32)
            offsets = np.concatenate([[0], np.cumsum(widths)]).astype(np.int32)
            cols[k] = pa.ListArray.from_arrays(pa.array(offsets, pa.int32()), pa.array(flat.astype(typ.value_type.to_pandas_dtype()), typ.value_type))
        elif isinstance(vals[0] if vals else None, list) or typ == pa.string():
            cols[k] = pa.array([x for v in vals for x in v], type=typ)
        else:
            cols[k] = pa.array(np.concatenate(vals) if vals else np.zeros(0, typ.to_pandas_dtype()), type=typ)
    return pa.table(cols, schema=ROW_SCHEMA)


def episode_schema(episode_stages: list[str]) -> pa.Schema:
    """episodes.parquet: one row per source episode (docs/release-format.md)."""
    return pa.schema([
        ("episode_index", pa.int64()), ("length", pa.int64()), ("global_from", pa.int64()), ("fingerprint", pa.string()),
        ("split", pa.string()), ("task", pa.string()), ("excluded", pa.string()),
        *[(fingerprint_column(s), pa.string()) for s in episode_stages],
        ("annotator", pa.string()), ("raw_response", pa.string()), ("validation", pa.string()), ("repairs", pa.list_(pa.string())),
        ("review_state", pa.string()), ("subtask_starts", pa.list_(pa.int64())),
    ])


def episode_record(e: dict[str, Any], episode_stages: list[str]) -> dict[str, Any]:
    """One episode's row of episodes.parquet: identity, split, exclusion, per-stage
    fingerprints and the annotation's provenance (JSON text where the value is free-form)."""
    info, a = e["info"], e["annotation"]
    canon = lambda x: json.dumps(x, sort_keys=True, separators=(",", ":"), ensure_ascii=False)  # noqa: E731
    rec = {"episode_index": info["episode_index"], "length": info["length"], "global_from": info["global_from"], "fingerprint": info["fingerprint"],
           "split": e["split"], "task": info["task"], "excluded": e["excluded"]}
    rec |= {fingerprint_column(s): e["stage_fingerprints"].get(s) for s in episode_stages}
    if a is None:
        return rec | {"annotator": None, "raw_response": None, "validation": None, "repairs": None, "review_state": None, "subtask_starts": None}
    return rec | {"annotator": canon(a.annotator), "raw_response": canon(a.raw_response), "validation": canon(a.validation),
                  "repairs": list(a.repairs), "review_state": a.review_state, "subtask_starts": list(a.starts)}


class GroupedParquet:
    """A parquet file written a row group at a time, at fixed boundaries (``flush_at`` rows,
    whole items only), without timestamps: the same items give the same bytes."""

    def __init__(self, path: Path, schema: pa.Schema, build, flush_at: int) -> None:
        self.path, self.schema, self.build, self.flush_at = path, schema, build, flush_at
        self.items: list[Any] = []
        self.pending = self.count = 0
        self.writer = pq.ParquetWriter(str(path), schema, compression="zstd", write_statistics=True)

    def add(self, item: Any, rows: int) -> None:
        self.items.append(item)
        self.pending += rows
        if self.pending >= self.flush_at:
            self.flush()

    def flush(self) -> None:
        if self.items:
            t = self.build(self.items)
            self.writer.write_table(t, row_group_size=max(1, t.num_rows))
            self.count += t.num_rows
        self.items, self.pending = [], 0

    def close(self) -> int:
        self.flush()
        if self.count == 0:  # no rows: one empty row group with the schema
            self.writer.write_table(self.schema.empty_table())
        self.writer.close()
        return self.count


def parquet_bytes(table: pa.Table) -> bytes:
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="zstd", write_statistics=True)
    return sink.getvalue().to_pybytes()


def _file_entry(tmp: Path, name: str, **extra: Any) -> dict[str, Any]:
    return {"path": name, **extra, "bytes": (tmp / name).stat().st_size, "sha256": sha256_file(tmp / name)}


def write_release(final_dir: Path, fingerprint: str, episodes: Iterable[dict[str, Any]], stats_dir: Path, manifest: dict[str, Any],
                  shard_rows: int, n_rows: int | None = None, episode_stages: list[str] | None = None,
                  owner: str | None = None, leftover: Callable[[str], bool] | None = None) -> dict[str, Any]:
    """Write the release atomically, in one pass over ``episodes`` (an iterable, read once:
    it may load each episode on demand). An existing release is never overwritten: the same
    fingerprint is a no-op, a different one is an error.

    Each episode: ``info`` (episode_index, length, global_from, task, fingerprint), ``split``,
    ``views``, ``annotation`` (None if excluded), ``geometry``/``motion`` (paths of the pool
    archives, None if excluded), ``excluded`` (reason or None), ``stage_fingerprints``
    (per-episode stage -> fingerprint). ``n_rows``: the total frame count (needed up front to
    size the shards); ``manifest`` gets ``counts``, ``splits`` and the file list here.
    ``owner`` names the temporary folder after the writing run's lease; ``leftover(name)`` says
    whether an earlier temporary folder's writer is gone (it is then removed)."""
    def existing_or_error() -> dict[str, Any]:
        existing = final_dir / MANIFEST
        old = json.loads(existing.read_text()).get("release_fingerprint") if existing.exists() else None
        if old == fingerprint:
            return {"written": False, "path": str(final_dir)}
        raise ReleaseError(f"release {final_dir} already exists with other content (fingerprint {str(old)[:12]}, now {fingerprint[:12]}); releases are immutable: bump stages.release.version")

    if final_dir.exists():
        return existing_or_error()
    if n_rows is None:
        episodes = list(episodes)
        n_rows = sum(e["info"]["length"] for e in episodes)
    episode_stages = sorted(episode_stages or [])
    final_dir.parent.mkdir(parents=True, exist_ok=True)
    gone = leftover or (lambda name: not tmp_owner_alive(name))
    for d in final_dir.parent.glob(f".tmp-{final_dir.name}-*"):  # a killed release write's leftovers
        if gone(d.name):
            shutil.rmtree(d, ignore_errors=True)
    tmp = make_tmp_dir(final_dir.parent, final_dir.name, owner=owner)
    try:
        from ..atomic import load_npz

        streams = {(b, s): ShardStream(tmp, b, s, n_rows, shard_rows) for b in BRANCH_DIMS for s in SCOPES}
        rows = GroupedParquet(tmp / ROWS, ROW_SCHEMA, rows_table, ROW_GROUP_ROWS)
        eps = GroupedParquet(tmp / EPISODES, episode_schema(episode_stages), lambda recs: pa.Table.from_pylist(recs, schema=episode_schema(episode_stages)), EPISODE_GROUP_ROWS)
        counts: dict[str, Any] = {"rows": 0, **{b: {s: 0 for s in SCOPES} for b in BRANCH_DIMS}}
        splits: dict[str, dict[str, int]] = {}
        try:
            for e in episodes:
                T = e["info"]["length"]
                arrays = {b: (load_npz(e[b]) if e[b] is not None else None) for b in BRANCH_DIMS}  # one episode in memory
                for (b, s), st in streams.items():
                    st.write(arrays[b][f"target|{s}"] if arrays[b] is not None else np.zeros((T, BRANCH_DIMS[b]), np.float32))
                    if arrays[b] is not None:
                        counts[b][s] += int(np.asarray(arrays[b][f"valid|{s}"]).sum())
                rows.add(episode_rows(e, arrays["geometry"], arrays["motion"]), T)
                eps.add(episode_record(e, episode_stages), 1)
                counts["rows"] += T
                sp = splits.setdefault(e["split"], {"episodes": 0, "rows": 0})
                sp["episodes"] += 1
                sp["rows"] += T
                del arrays
            shards = [x for st in streams.values() for x in st.finish()]
        finally:
            n_table, n_eps = rows.close(), eps.close()
        shutil.copyfile(stats_dir / "stats.npz", tmp / STATS)
        manifest = {
            **manifest,
            "schema_version": SCHEMA_VERSION,
            "release_fingerprint": fingerprint,
            "counts": counts,
            "splits": dict(sorted(splits.items())),
            "rows": _file_entry(tmp, ROWS, count=n_table),
            "episodes": _file_entry(tmp, EPISODES, count=n_eps),
            "statistics_file": _file_entry(tmp, STATS),
            "shards": shards,
        }
        from .card import write_card
        from .schema import validate_manifest
        from .verify import DIGEST_FIELD, manifest_digest

        manifest["card"] = write_card(tmp, manifest)  # README.md, generated from the manifest

        validate_manifest(manifest, where="the manifest being written")
        manifest[DIGEST_FIELD] = manifest_digest(manifest)
        write_bytes_atomic(tmp / MANIFEST, dumps_json(manifest))
        for p in tmp.rglob("*"):
            os.chmod(p, 0o444 if p.is_file() else 0o755)
        os.chmod(tmp, 0o755)
        try:  # claim-or-fail: a plain rename never replaces a release another run committed
            os.rename(tmp, final_dir)
        except OSError:
            if not final_dir.exists():
                raise
            shutil.rmtree(tmp, ignore_errors=True)
            return existing_or_error()
        fsync_dir(final_dir.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {"written": True, "path": str(final_dir), "rows": n_rows}


__all__ = ["write_release", "rows_table", "episode_rows", "episode_record", "episode_fingerprints_digest", "parquet_bytes", "BRANCH_FILES"]
