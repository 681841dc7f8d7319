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

from .layout import BRANCH_DIMS, MANIFEST, ROWS, SCOPES, STATS


def _release_dir(path: str | Path) -> Path:
    p = Path(path)
    return p.parent if p.name == MANIFEST else p


class ReleaseReader:
    """Random access to the rows of one release.

    ``reader[i]`` is row i (0-based position in the release, ordered by episode then frame);
    ``reader.get(episode, frame)`` and ``reader.by_index(global_index)`` join on the keys.
    """

    def __init__(self, path: str | Path, scopes: tuple[str, ...] = ("subtask",), raw: bool = False) -> None:
        self.root = _release_dir(path)
        self.manifest = json.loads((self.root / MANIFEST).read_text())
        self.scopes = tuple(scopes)
        unknown = [s for s in self.scopes if s not in SCOPES]
        if unknown:
            raise ValueError(f"unknown scopes {unknown}; a release has {SCOPES}")
        self.raw = raw
        t = pq.read_table(self.root / ROWS)
        self._keys = {c: t[c].to_numpy() for c in ("episode_index", "frame_index", "index")}
        self._cols = t.to_pydict()
        self._pos = {(int(e), int(f)): i for i, (e, f) in enumerate(zip(self._keys["episode_index"], self._keys["frame_index"]))}
        self._by_index = {int(g): i for i, g in enumerate(self._keys["index"])}
        with np.load(self.root / STATS) as z:
            self.stats = {k: z[k] for k in z.files}
        self._shards: dict[tuple[str, str], list[tuple[int, int, str]]] = {}
        for s in self.manifest["shards"]:
            self._shards.setdefault((s["branch"], s["scope"]), []).append((s["row_start"], s["row_stop"], s["path"]))
        self._open: dict[str, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self._keys["index"])

    def column(self, name: str) -> list:
        """A column of rows.parquet (validity, masses, subtask text, ...), in row order."""
        return self._cols[name]

    # pickling drops open memmaps: each worker process reopens its own lazily
    def __getstate__(self) -> dict[str, Any]:
        d = self.__dict__.copy()
        d["_open"] = {}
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
        if not 0 <= i < len(self):
            raise IndexError(i)
        c = self._cols
        out: dict[str, Any] = {
            "episode_index": int(self._keys["episode_index"][i]),
            "frame_index": int(self._keys["frame_index"][i]),
            "index": int(self._keys["index"][i]),
            "subtask_index": c["subtask_index"][i],
            "subtask_text": c["subtask_text"][i],
            "entities": c["entities"][i],
        }
        for s in self.scopes:
            for b in BRANCH_DIMS:
                out[f"{b}_{s}"] = self.target(b, s, i)
                out[f"{b}_valid_{s}"] = bool(c[f"{b}_valid_{s}"][i])
        return out

    def position(self, episode_index: int, frame_index: int) -> int:
        try:
            return self._pos[(int(episode_index), int(frame_index))]
        except KeyError:
            raise KeyError(f"release {self.root} has no row for episode {episode_index}, frame {frame_index}") from None

    def get(self, episode_index: int, frame_index: int) -> dict[str, Any]:
        return self[self.position(episode_index, frame_index)]

    def by_index(self, global_index: int) -> dict[str, Any]:
        try:
            return self[self._by_index[int(global_index)]]
        except KeyError:
            raise KeyError(f"release {self.root} has no row with index {global_index}") from None


def torch_dataset(path: str | Path, scopes: tuple[str, ...] = ("subtask",), raw: bool = False):
    """A ``torch.utils.data.Dataset`` over a release (tensors for targets)."""
    import torch
    from torch.utils.data import Dataset

    class ReleaseTorchDataset(Dataset):
        def __init__(self) -> None:
            self.reader = ReleaseReader(path, scopes, raw)

        def __len__(self) -> int:
            return len(self.reader)

        def __getitem__(self, i: int) -> dict[str, Any]:
            row = self.reader[i]
            return {k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in row.items()}

        def get(self, episode_index: int, frame_index: int) -> dict[str, Any]:
            return self[self.reader.position(episode_index, frame_index)]

    return ReleaseTorchDataset()
