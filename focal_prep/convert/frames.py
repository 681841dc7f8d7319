"""The chosen camera frames of one aligned recording, on disk, one at a time.

Conversion never holds a recording's frames in memory: the alignment picks one message per
(slot, camera) from timestamps alone, a second read of the recording copies those messages'
image payloads here (as recorded: the compressed bytes of a ``CompressedImage``, the RGB
pixels of a raw ``Image``), and the dataset writer decodes them one frame at a time. The
store is one binary file of payloads plus a small index (offset, length, kind, shape per
slot), kept in the aligned-episode cache so that converting again reads no recording.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator

import numpy as np

COMPRESSED, RGB = 0, 1


def decode_payload(kind: int, shape: tuple[int, int], payload: bytes) -> np.ndarray:
    """RGB uint8 [H, W, 3] from a stored payload (the same pixels ``decode_image`` gave)."""
    if kind == RGB:
        return np.frombuffer(payload, np.uint8).reshape(shape[0], shape[1], 3)
    import cv2

    img = cv2.imdecode(np.frombuffer(payload, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"stored compressed frame cannot be decoded ({len(payload)} bytes)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


class FrameWriter:
    """Appends payloads; a message picked for several slots is written once."""

    def __init__(self, path: Path, views: list[str], n_slots: int) -> None:
        self.path = path
        self._f = open(path, "wb")
        self.index = {v: {"offset": np.full(n_slots, -1, np.int64), "length": np.zeros(n_slots, np.int64),
                          "kind": np.zeros(n_slots, np.uint8), "shape": np.zeros((n_slots, 2), np.int32)} for v in views}
        self._written: dict[tuple[str, int], tuple[int, int]] = {}

    def put(self, view: str, slots: list[int], key: int, kind: int, shape: tuple[int, int], payload: bytes) -> None:
        if (view, key) not in self._written:
            self._written[(view, key)] = (self._f.tell(), len(payload))
            self._f.write(payload)
        off, n = self._written[(view, key)]
        ix = self.index[view]
        for s in slots:
            ix["offset"][s], ix["length"][s], ix["kind"][s], ix["shape"][s] = off, n, kind, shape

    def close(self) -> None:
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()

    def arrays(self, keep: np.ndarray) -> dict[str, np.ndarray]:
        """The index of the kept slots, as ``frames|<view>|<field>`` arrays for the episode cache."""
        return {f"frames|{v}|{k}": a[keep] for v, ix in self.index.items() for k, a in ix.items()}


class Frames:
    """Reads a store back: ``frame(view, i)`` decodes kept frame i of a camera."""

    def __init__(self, path: Path, arrays, owned: bool = False) -> None:
        self.path, self.owned = Path(path), owned  # owned: a temporary store, removed with this reader
        self.views = sorted({k.split("|")[1] for k in arrays.keys() if k.startswith("frames|")})
        self.index = {v: {f: np.asarray(arrays[f"frames|{v}|{f}"]) for f in ("offset", "length", "kind", "shape")} for v in self.views}

    def __del__(self) -> None:
        if getattr(self, "owned", False):
            self.path.unlink(missing_ok=True)

    def __len__(self) -> int:
        return len(next(iter(self.index.values()))["offset"]) if self.index else 0

    def shape(self, view: str) -> tuple[int, int]:
        h, w = self.index[view]["shape"][0]
        return int(h), int(w)

    def frame(self, view: str, i: int, f=None) -> np.ndarray:
        ix = self.index[view]
        off, n = int(ix["offset"][i]), int(ix["length"][i])
        if f is None:
            with open(self.path, "rb") as fh:
                fh.seek(off)
                payload = fh.read(n)
        else:
            f.seek(off)
            payload = f.read(n)
        h, w = ix["shape"][i]
        return decode_payload(int(ix["kind"][i]), (int(h), int(w)), payload)

    def iter(self, views: list[str]) -> Iterator[dict[str, np.ndarray]]:
        """Every kept slot's frames, in order, one slot in memory at a time."""
        with open(self.path, "rb") as f:
            for i in range(len(self)):
                yield {v: self.frame(v, i, f) for v in views}

    def array(self, view: str) -> np.ndarray:
        """All of one camera's frames stacked (tests and small recordings only)."""
        return np.stack([s[view] for s in self.iter([view])])
