"""Loaders: a NumPy reader (picklable, opens shards lazily per process; usable from JAX/grain)
and a PyTorch ``Dataset``. Rows are looked up by ``(episode_index, frame_index)`` or by the
source's global ``index``; targets come standardized unless ``raw=True``.

Needs only numpy and pyarrow: a trainer can also read a release without focal-prep
(docs/release-format.md).
"""

from __future__ import annotations

import json
from bisect import bisect_right
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from .layout import BRANCH_DIMS, EPISODES, MANIFEST, ROWS, SCOPES, STATS


def _release_dir(path: str | Path) -> Path:
    p = Path(path)
    return p.parent if p.name == MANIFEST else p


class _Rows:
    """The per-row fields of rows.parquet as NumPy arrays, built once per process: keys in the
    narrowest integer type that holds them, validity as bool, subtask text and entities
    through a dictionary (codes per row, each distinct value one Python object). Row reads
    then index arrays; no Arrow scalar and no Python object per row is made."""

    def __init__(self, root: Path, scopes: tuple[str, ...]) -> None:
        import pyarrow as pa
        import pyarrow.compute as pc

        valid = [f"{b}_valid_{s}" for s in scopes for b in BRANCH_DIMS]
        names = pq.ParquetFile(root / ROWS).schema_arrow.names
        idle = ["idle"] if "idle" in names else []  # layout @3: the qc stage's per-frame idle mask
        t = _read(root / ROWS, ["episode_index", "frame_index", "index", "subtask_index", "subtask_text", "entities", *valid, *idle])
        self.n = t.num_rows
        self.episode = _narrow(t["episode_index"].to_numpy())
        self.frame = _narrow(t["frame_index"].to_numpy())
        self.index = _narrow(t["index"].to_numpy())
        self.subtask = t["subtask_index"].to_numpy()
        self.valid = {c: t[c].to_numpy() for c in valid}
        self.idle = t["idle"].to_numpy() if idle else None
        text = pc.dictionary_encode(t["subtask_text"].combine_chunks())
        self.text_code = text.indices.to_numpy(zero_copy_only=False)
        self.texts = text.dictionary.to_pylist()
        ents = t["entities"].combine_chunks()
        self.ent_offsets = ents.offsets.to_numpy()
        flat = pc.dictionary_encode(ents.values) if len(ents.values) else pa.array([], pa.string()).dictionary_encode()
        self.ent_code = flat.indices.to_numpy(zero_copy_only=False)
        self.ent_names = flat.dictionary.to_pylist()
        # the global index: rows are in (episode, frame) order, which is the source's index
        # order for every LeRobot dataset; otherwise one argsort, once
        if self.n and np.all(np.diff(self.index) > 0):
            self.index_sorted, self.index_order = self.index, None
        else:
            self.index_order = np.argsort(self.index, kind="stable")
            self.index_sorted = self.index[self.index_order]
        del t

    def entities(self, i: int) -> list[str]:
        names = self.ent_names
        return [names[c] for c in self.ent_code[self.ent_offsets[i]:self.ent_offsets[i + 1]].tolist()]

    def by_index(self, g: int) -> int:
        if not _fits(g, self.index_sorted):
            return -1
        j = int(np.searchsorted(self.index_sorted, self.index_sorted.dtype.type(g)))
        if j < self.n and self.index_sorted[j] == g:
            return j if self.index_order is None else int(self.index_order[j])
        return -1

    def position(self, episode: int, frame: int) -> int:
        if not _fits(episode, self.episode) or frame < 0:
            return -1
        e = self.episode.dtype.type(episode)  # the array's own type: a Python int would make NumPy cast the whole array per call
        lo = int(np.searchsorted(self.episode, e, "left"))
        i = lo + frame  # rows of an episode are its frames 0..T-1 in order (verify checks it)
        if i < self.n and self.episode[i] == episode and self.frame[i] == frame:
            return i
        hi = int(np.searchsorted(self.episode, e, "right"))  # a release that breaks the rule: search
        j = lo + int(np.searchsorted(self.frame[lo:hi], self.frame.dtype.type(frame)))
        return j if j < hi and self.frame[j] == frame else -1


def _read(path: Path, columns: list[str] | None = None):
    """A parquet file's columns as an Arrow table, memory-mapped (``pq.ParquetFile``, not
    ``pq.read_table``: that goes through pyarrow.dataset, which imports pandas)."""
    return pq.ParquetFile(path, memory_map=True).read(columns=columns)


_LIMITS = {np.dtype(t): (int(np.iinfo(t).min), int(np.iinfo(t).max)) for t in (np.int32, np.int64)}


def _fits(x: int, a: np.ndarray) -> bool:
    """x can be looked up in a as a value of a's own type (searching a NumPy array for a value of
    another type casts the whole array first: O(n) per lookup)."""
    lo, hi = _LIMITS[a.dtype]
    return lo <= x <= hi


def _narrow(a: np.ndarray) -> np.ndarray:
    """int64 keys as int32 when they fit (half the memory of every worker process)."""
    if a.size and a.dtype == np.int64 and a.min() >= np.iinfo(np.int32).min and a.max() <= np.iinfo(np.int32).max:
        return a.astype(np.int32)
    return a


class ReleaseReader:
    """Random access to the rows of one release.

    ``reader[i]`` is row i (0-based position in the release, ordered by episode then frame);
    ``reader.get(episode, frame)`` and ``reader.by_index(global_index)`` join on the keys
    (O(log n) searches in arrays made once per process). ``reader.column(name)`` is one
    column of rows.parquet as NumPy (numbers, flags; per-view lists as [rows, views]) or as
    Arrow (text, entity lists).

    ``where="not idle and success"`` (``focal_prep.release.predicate``) keeps the rows it selects:
    ``len``, ``reader[i]`` (the i-th selected row), ``column`` and ``get``/``by_index`` (a row left
    out is a KeyError) see only them; ``position`` and ``target`` keep the release's row positions.
    The release itself is unchanged.
    """

    def __init__(self, path: str | Path, scopes: tuple[str, ...] = ("subtask",), raw: bool = False, where: str | None = None) -> None:
        self.root = _release_dir(path)
        self.manifest = json.loads((self.root / MANIFEST).read_text())
        self.scopes = tuple(scopes)
        unknown = [s for s in self.scopes if s not in SCOPES]
        if unknown:
            raise ValueError(f"unknown scopes {unknown}; a release has {SCOPES}")
        self.raw = raw
        with np.load(self.root / STATS) as z:
            self.stats = {k: z[k] for k in z.files}
        self._shards: dict[tuple[str, str], list[tuple[int, int, str]]] = {}
        for s in self.manifest["shards"]:
            self._shards.setdefault((s["branch"], s["scope"]), []).append((s["row_start"], s["row_stop"], s["path"]))
        for v in self._shards.values():
            v.sort()
        self._starts = {k: [a for a, _, _ in v] for k, v in self._shards.items()}
        self._n = int(self.manifest["rows"]["count"])
        self._open: dict[str, np.ndarray] = {}
        self._rows: _Rows | None = None  # per-row arrays, built on first use in each process
        self._table = None  # rows.parquet as Arrow, only when asked for
        self._episodes = None  # episodes.parquet likewise
        self.where = where
        self._selection: np.ndarray | None = None  # selected row positions (with `where`), computed on first use
        if where is not None:
            from .predicate import parse

            self._predicate = parse(where)  # a bad filter is named now, not at the first row
        self._plan: list[tuple] | None = None

    # ------------------------------------------------------------------ the row table, lazily
    @property
    def rows(self) -> _Rows:
        if self._rows is None:
            self._rows = _Rows(self.root, self.scopes)
        return self._rows

    @property
    def table(self):
        """rows.parquet as an Arrow table (columnar, memory-mapped: no Python objects per row)."""
        if self._table is None:
            self._table = _read(self.root / ROWS)
        return self._table

    @property
    def episodes(self):
        """episodes.parquet as an Arrow table: one row per source episode (length, global
        start, content fingerprint, split, task, exclusion, stage fingerprints, annotation
        provenance), sorted by ``episode_index``."""
        if self._episodes is None:
            self._episodes = _read(self.root / EPISODES)
        return self._episodes

    def episode(self, episode_index: int) -> dict[str, Any]:
        """One episode's row of episodes.parquet as a dict (JSON fields decoded)."""
        idx = self.episodes["episode_index"].to_numpy()
        j = int(np.searchsorted(idx, int(episode_index)))
        if j >= len(idx) or idx[j] != int(episode_index):
            raise KeyError(f"release {self.root} has no episode {episode_index}")
        row = self.episodes.slice(j, 1).to_pylist()[0]
        for k in ("annotator", "raw_response", "validation"):
            if row.get(k) is not None:
                row[k] = json.loads(row[k])
        return row

    def __len__(self) -> int:
        return self._n if self.where is None else len(self.selection)

    def column(self, name: str):
        """A column of rows.parquet in row order (the selected rows with ``where``): a NumPy
        array for numbers and flags (a list column of one value per geometry view as [rows,
        views]), a pyarrow ChunkedArray for text and entity lists (``.to_pylist()`` for Python
        objects)."""
        import pyarrow as pa

        col = _read(self.root / ROWS, [name])[name]
        if self.where is not None:
            col = col.take(self.selection)
        typ = col.type
        if pa.types.is_string(typ) or pa.types.is_large_string(typ) or (pa.types.is_list(typ) and pa.types.is_string(typ.value_type)):
            return col
        if pa.types.is_list(typ):
            arr = col.combine_chunks()
            lens = arr.value_lengths().to_numpy(zero_copy_only=False)
            flat = arr.flatten().to_numpy(zero_copy_only=False)
            if len(arr) and (lens == lens[0]).all():
                return flat.reshape(len(arr), int(lens[0]))
            return col
        return col.to_numpy()

    # ------------------------------------------------------------------ the selection (`where`)
    @property
    def selection(self) -> np.ndarray:
        """Row positions the filter selects (every row without one), sorted."""
        if self.where is None:
            return np.arange(self._n, dtype=np.int64)
        if self._selection is None:
            from .predicate import select_rows

            self._selection = select_rows(self._predicate, self.table, self.episodes)
        return self._selection

    def _selected(self, i: int) -> int:
        """The release row of the i-th selected row."""
        if self.where is None:
            return i
        if not 0 <= i < len(self.selection):
            raise IndexError(i)
        return int(self.selection[i])

    def _kept(self, pos: int) -> int:
        """``pos`` (a release row) if the filter keeps it, else a KeyError naming the filter."""
        if self.where is not None:
            j = int(np.searchsorted(self.selection, pos))
            if j >= len(self.selection) or self.selection[j] != pos:
                raise KeyError(f"row {pos} of release {self.root} is left out by where={self.where!r}")
        return pos

    # pickling ships paths only: each worker process reopens the table and shards lazily
    def __getstate__(self) -> dict[str, Any]:
        d = self.__dict__.copy()
        d["_open"] = {}
        d["_rows"] = None
        d["_plan"] = None
        d["_table"] = None
        d["_episodes"] = None
        d["_selection"] = None
        return d

    def _shard(self, path: str) -> np.ndarray:
        a = self._open.get(path)
        if a is None:  # a plain ndarray view of the memory map: indexing it skips np.memmap's Python layer
            a = self._open[path] = np.load(self.root / path, mmap_mode="r").view(np.ndarray)
        return a

    def _locate(self, branch: str, scope: str, i: int) -> tuple[np.ndarray, int]:
        """(shard array, row within it) of release row i."""
        starts, shards = self._starts[(branch, scope)], self._shards[(branch, scope)]
        k = bisect_right(starts, i) - 1
        if k < 0 or i >= shards[k][1]:
            raise IndexError(f"row {i} is not in any {branch}/{scope} shard")
        return self._shard(shards[k][2]), i - shards[k][0]

    def target(self, branch: str, scope: str, i: int, raw: bool | None = None) -> np.ndarray:
        a, j = self._locate(branch, scope, int(i))
        if raw if raw is not None else self.raw:
            return np.array(a[j], dtype=np.float32)
        return ((a[j] - self.stats[f"{branch}|{scope}|mean"]) / self.stats[f"{branch}|{scope}|std"]).astype(np.float32)

    def _row_plan(self) -> list[tuple]:
        """Per target field: its keys, shard starts and entries, statistics and validity
        array, looked up once so that a row read does no dictionary or string work."""
        if self._plan is None:
            r = self.rows
            self._plan = [(f"{b}_{s}", f"{b}_valid_{s}", self._starts[(b, s)], self._shards[(b, s)],
                           self.stats[f"{b}|{s}|mean"], self.stats[f"{b}|{s}|std"], r.valid[f"{b}_valid_{s}"])
                          for s in self.scopes for b in BRANCH_DIMS]
        return self._plan

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self._row(self._selected(int(i)))

    def _row(self, i: int) -> dict[str, Any]:
        """Row ``i`` of the release (its position, whatever the filter)."""
        i = int(i)
        if not 0 <= i < self._n:
            raise IndexError(i)
        r = self.rows
        out: dict[str, Any] = {
            "episode_index": int(r.episode[i]),
            "frame_index": int(r.frame[i]),
            "index": int(r.index[i]),
            "subtask_index": int(r.subtask[i]),
            "subtask_text": r.texts[r.text_code[i]],
            "entities": r.entities(i),
        }
        if r.idle is not None:  # layout @3: the qc stage's per-frame idle mask
            out["idle"] = bool(r.idle[i])
        raw, opened = self.raw, self._open
        for key, vkey, starts, shards, mean, std, valid in self._row_plan():
            k = bisect_right(starts, i) - 1
            start, stop, path = shards[k]
            if i >= stop:
                raise IndexError(f"row {i} is not in any shard of {key}")
            a = opened.get(path)
            x = (a if a is not None else self._shard(path))[i - start]
            out[key] = np.array(x, dtype=np.float32) if raw else ((x - mean) / std).astype(np.float32)
            out[vkey] = bool(valid[i])
        return out

    def batch(self, positions) -> dict[str, Any]:
        """Many rows at once, as stacked arrays: targets float32 [B, D], validity bool [B],
        keys int64 [B], subtask text as a str array [B], entities a list of lists. The same
        values as ``[self[i] for i in positions]`` (one fancy index per shard and one
        standardization per field instead of one per row: for trainers that sample a batch
        of indices, e.g. a ``BatchSampler`` or ``examples/numpy_batches.py``)."""
        pos = np.asarray(positions, dtype=np.int64).reshape(-1)
        n = len(self)
        if pos.size and (pos.min() < 0 or pos.max() >= n):
            bad = pos[(pos < 0) | (pos >= n)][0]
            raise IndexError(int(bad))
        if self.where is not None:  # the i-th selected row, as reader[i]
            pos = self.selection[pos]
        r = self.rows
        out: dict[str, Any] = {
            "episode_index": r.episode[pos].astype(np.int64), "frame_index": r.frame[pos].astype(np.int64),
            "index": r.index[pos].astype(np.int64), "subtask_index": r.subtask[pos].astype(np.int64),
            "subtask_text": np.asarray(r.texts, dtype=str)[r.text_code[pos]] if len(r.texts) else np.zeros(pos.size, str),
            "entities": [r.entities(int(i)) for i in pos],
        }
        if r.idle is not None:
            out["idle"] = r.idle[pos].astype(bool)
        for key, vkey, starts, shards, mean, std, valid in self._row_plan():
            k = np.searchsorted(np.asarray(starts), pos, "right") - 1
            groups = np.unique(k)
            for s in groups:
                if pos[k == s].max() >= shards[s][1]:
                    raise IndexError(f"row {int(pos[k == s].max())} is not in any shard of {key}")
            if len(groups) == 1:  # the common case: one gather, no scatter into a fresh buffer
                start, _, path = shards[int(groups[0])]
                x = self._shard(path)[pos - start]
            else:
                x = np.empty((pos.size, len(mean)), np.float32)
                for s in groups:
                    start, _, path = shards[int(s)]
                    sel = np.nonzero(k == s)[0]
                    x[sel] = self._shard(path)[pos[sel] - start]
            if not self.raw:  # the same operations as a row read, on the batch, in place: one float64 temporary, not two
                t = np.subtract(x, mean)
                np.divide(t, std, out=t)
                x = t.astype(np.float32)
            out[key] = x
            out[vkey] = valid[pos].astype(bool)
        return out

    def position(self, episode_index: int, frame_index: int) -> int:
        i = self.rows.position(int(episode_index), int(frame_index))
        if i < 0:
            raise KeyError(f"release {self.root} has no row for episode {episode_index}, frame {frame_index}")
        return i

    def get(self, episode_index: int, frame_index: int) -> dict[str, Any]:
        return self._row(self._kept(self.position(episode_index, frame_index)))

    def by_index(self, global_index: int) -> dict[str, Any]:
        i = self.rows.by_index(int(global_index))
        if i < 0:
            raise KeyError(f"release {self.root} has no row with index {global_index}")
        return self._row(self._kept(i))


def torch_dataset(path: str | Path, scopes: tuple[str, ...] = ("subtask",), raw: bool = False, where: str | None = None):
    """A ``torch.utils.data.Dataset`` over a release (tensors for targets); ``where`` filters rows."""
    import torch
    from torch.utils.data import Dataset

    class ReleaseTorchDataset(Dataset):
        def __init__(self) -> None:
            self.reader = ReleaseReader(path, scopes, raw, where=where)

        def __len__(self) -> int:
            return len(self.reader)

        def __getitem__(self, i: int) -> dict[str, Any]:
            row = self.reader[i]
            return {k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in row.items()}

        def __getitems__(self, indices: list[int]) -> list[dict[str, Any]]:
            """A DataLoader's whole batch in one read (torch's fetcher calls this when it
            exists): the rows of ``reader.batch``, the same values as ``__getitem__``."""
            b = self.reader.batch(indices)
            cols = {k: torch.from_numpy(v) if v.ndim == 2 else v.tolist() for k, v in b.items() if isinstance(v, np.ndarray)}
            ents = b["entities"]
            return [{**{k: v[j] for k, v in cols.items()}, "entities": ents[j]} for j in range(len(ents))]

        def get(self, episode_index: int, frame_index: int) -> dict[str, Any]:
            row = self.reader.get(episode_index, frame_index)
            return {k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in row.items()}

    return ReleaseTorchDataset()
