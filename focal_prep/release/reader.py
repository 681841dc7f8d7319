"""Loaders: a NumPy reader (picklable, opens shards lazily per process; usable from JAX/grain)
and a PyTorch ``Dataset``. Rows are looked up by ``(episode_index, frame_index)`` or by the
source's global ``index``; targets come standardized unless ``raw=True``.

Needs only numpy and pyarrow: a trainer can also read a release without focal-prep
(docs/release-format.md).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from .layout import BRANCH_DIMS, EPISODES, MANIFEST, ROWS, SCOPES, STATS


def _release_dir(path: str | Path) -> Path:
    p = Path(path)
    return p.parent if p.name == MANIFEST else p


class ReleaseReader:
    """Random access to the rows of one release.

    ``reader[i]`` is row i (0-based position in the release, ordered by episode then frame);
    ``reader.get(episode, frame)`` and ``reader.by_index(global_index)`` join on the keys.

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
        self._n = int(self.manifest["rows"]["count"])
        self._open: dict[str, np.ndarray] = {}
        self._table = None  # rows.parquet as Arrow, loaded on first use in each process
        self._episodes = None  # episodes.parquet likewise
        self.where = where
        self._selection: np.ndarray | None = None  # selected row positions (with `where`), computed on first use
        if where is not None:
            from .predicate import parse

            self._predicate = parse(where)  # a bad filter is named now, not at the first row

    # ------------------------------------------------------------------ the row table, lazily
    @property
    def table(self):
        """rows.parquet as an Arrow table (columnar, memory-mapped: no Python objects per row)."""
        if self._table is None:
            self._table = pq.read_table(self.root / ROWS, memory_map=True)
            keys = {c: self._table[c].to_numpy() for c in ("episode_index", "frame_index", "index")}
            self._keys = keys
            # (episode, frame) -> position without a Python dict per row: rows are sorted by the key
            self._key_code = keys["episode_index"].astype(np.int64) * (1 << 32) + keys["frame_index"].astype(np.int64)
            self._index_order = np.argsort(keys["index"], kind="stable")
        return self._table

    @property
    def episodes(self):
        """episodes.parquet as an Arrow table: one row per source episode (length, global
        start, content fingerprint, split, task, exclusion, stage fingerprints, annotation
        provenance), sorted by ``episode_index``."""
        if self._episodes is None:
            self._episodes = pq.read_table(self.root / EPISODES, memory_map=True)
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

    def column(self, name: str) -> list:
        """A column of rows.parquet (validity, masses, subtask text, ...), in row order (the
        selected rows with ``where``)."""
        if self.where is not None:
            return self.table[name].take(self.selection).to_pylist()
        return self.table[name].to_pylist()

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
        d["_table"] = None
        d["_episodes"] = None
        d["_selection"] = None
        for k in ("_keys", "_key_code", "_index_order"):
            d.pop(k, None)
        return d

    def _shard(self, path: str) -> np.ndarray:
        if path not in self._open:
            self._open[path] = np.load(self.root / path, mmap_mode="r")
        return self._open[path]

    def target(self, branch: str, scope: str, i: int, raw: bool | None = None) -> np.ndarray:
        for start, stop, path in self._shards[(branch, scope)]:
            if start <= i < stop:
                x = np.array(self._shard(path)[i - start], dtype=np.float32)
                break
        else:
            raise IndexError(f"row {i} is not in any {branch}/{scope} shard")
        if raw if raw is not None else self.raw:
            return x
        mean, std = self.stats[f"{branch}|{scope}|mean"], self.stats[f"{branch}|{scope}|std"]
        return ((x - mean) / std).astype(np.float32)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self._row(self._selected(i))

    def _row(self, i: int) -> dict[str, Any]:
        """Row ``i`` of the release (its position, whatever the filter)."""
        if not 0 <= i < self._n:
            raise IndexError(i)
        t = self.table
        row = lambda c: t[c][i].as_py()  # noqa: E731
        out: dict[str, Any] = {
            "episode_index": int(self._keys["episode_index"][i]),
            "frame_index": int(self._keys["frame_index"][i]),
            "index": int(self._keys["index"][i]),
            "subtask_index": row("subtask_index"),
            "subtask_text": row("subtask_text"),
            "entities": row("entities"),
        }
        if "idle" in t.column_names:  # layout @3: the qc stage's per-frame idle mask
            out["idle"] = bool(row("idle"))
        for s in self.scopes:
            for b in BRANCH_DIMS:
                out[f"{b}_{s}"] = self.target(b, s, i)
                out[f"{b}_valid_{s}"] = bool(row(f"{b}_valid_{s}"))
        return out

    def position(self, episode_index: int, frame_index: int) -> int:
        self.table
        code = int(episode_index) * (1 << 32) + int(frame_index)
        i = int(np.searchsorted(self._key_code, code))
        if i < len(self._key_code) and self._key_code[i] == code:
            return i
        raise KeyError(f"release {self.root} has no row for episode {episode_index}, frame {frame_index}")

    def get(self, episode_index: int, frame_index: int) -> dict[str, Any]:
        return self._row(self._kept(self.position(episode_index, frame_index)))

    def by_index(self, global_index: int) -> dict[str, Any]:
        self.table
        idx = self._keys["index"]
        j = int(np.searchsorted(idx[self._index_order], int(global_index)))
        if j < len(idx) and idx[self._index_order[j]] == int(global_index):
            return self._row(self._kept(int(self._index_order[j])))
        raise KeyError(f"release {self.root} has no row with index {global_index}")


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

        def get(self, episode_index: int, frame_index: int) -> dict[str, Any]:
            row = self.reader.get(episode_index, frame_index)
            return {k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in row.items()}

    return ReleaseTorchDataset()
