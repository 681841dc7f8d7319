"""What the page draws: the frame strip of a view and the entity masks, as bytes.

A **strip** is every frame of one view of one episode, decoded once (one batched decode, the
same reader the stages use), shrunk to at most ``MAX_SIDE`` pixels and JPEG-encoded, stored as
the JPEGs end to end (``<key>.jpgs``) plus an index (``<key>.json``: byte offsets, size). The
browser fetches the first frame alone (time to first frame), then the whole strip in one
request and scrubs from memory: no video transcoding, no request per scrub step. The key
hashes the episode's content fingerprint, the view and the encoding, so an edited dataset or a
new encoding never shows an old strip.

**Masks** go to the browser as the bit-packed planes the masks stage stores (one per entity,
frame-major, ``np.packbits`` bit order), resampled to the strip's size: the page draws the
overlays and the relevance mask of the current scope itself, from the boundaries and entities
as they are being edited.
"""

from __future__ import annotations

import json
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..atomic import write_bytes_atomic, write_json_atomic
from ..engine.store import unit_key
from ..errors import DataError
from ..hashing import sha256_json
from ..masks import EpisodeMasks
from ..sources import DatasetSource, EpisodeInfo

STRIP_FORMAT = "focal-prep/review-strip@1"
MAX_SIDE = 256  # pixels: enough to judge a boundary, small enough to hold a long episode in the page
JPEG_QUALITY = 85


@dataclass(frozen=True)
class Strip:
    data: bytes
    offsets: list[int]  # T + 1 byte offsets into data
    width: int
    height: int

    @property
    def frames(self) -> int:
        return len(self.offsets) - 1

    def frame(self, t: int) -> bytes:
        return self.data[self.offsets[t] : self.offsets[t + 1]]

    def index(self) -> dict:
        return {"format": STRIP_FORMAT, "frames": self.frames, "width": self.width, "height": self.height, "offsets": self.offsets}


def strip_size(height: int, width: int) -> tuple[int, int]:
    """(height, width) of a strip frame: the source size, shrunk to fit ``MAX_SIDE``."""
    scale = min(1.0, MAX_SIDE / max(height, width))
    return max(1, round(height * scale)), max(1, round(width * scale))


def encode_strip(frames: np.ndarray) -> Strip:
    """uint8 [T, H, W, 3] RGB -> a strip (resized with area averaging when larger than MAX_SIDE)."""
    import cv2

    T, H, W = frames.shape[:3]
    h, w = strip_size(H, W)
    parts, offsets = [], [0]
    for t in range(T):
        f = frames[t] if (h, w) == (H, W) else cv2.resize(frames[t], (w, h), interpolation=cv2.INTER_AREA)
        ok, jpg = cv2.imencode(".jpg", np.ascontiguousarray(f[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            raise DataError("cannot encode the frame as JPEG", frame=t)
        parts.append(jpg.tobytes())
        offsets.append(offsets[-1] + len(parts[-1]))
    return Strip(b"".join(parts), offsets, w, h)


class StripCache:
    """Strips on disk under ``root`` (one folder per episode) and the most recent ones in
    memory. One decode per (episode, view) even when several requests ask at once."""

    def __init__(self, root: Path, keep: int = 16) -> None:
        self.root = Path(root)
        self.keep = keep
        self._mem: OrderedDict[str, Strip] = OrderedDict()
        self._guard = threading.Lock()
        self._building: dict[str, threading.Lock] = {}

    @staticmethod
    def key(ep: EpisodeInfo, view: str) -> str:
        return sha256_json({"format": STRIP_FORMAT, "episode": ep.fingerprint, "view": view, "max_side": MAX_SIDE, "quality": JPEG_QUALITY})[:20]

    def paths(self, ep: EpisodeInfo, key: str) -> tuple[Path, Path]:
        folder = self.root / unit_key(ep.episode_index)  # no request string ever enters a path
        return folder / f"{key}.jpgs", folder / f"{key}.json"

    def get(self, source: DatasetSource, ep: EpisodeInfo, view: str) -> Strip:
        key = self.key(ep, view)
        with self._guard:
            if key in self._mem:
                self._mem.move_to_end(key)
                return self._mem[key]
            lock = self._building.setdefault(key, threading.Lock())
        with lock:
            with self._guard:
                if key in self._mem:
                    return self._mem[key]
            strip = self._load(ep, key) or self._build(source, ep, view, key)
            with self._guard:
                self._mem[key] = strip
                while len(self._mem) > self.keep:
                    self._mem.popitem(last=False)
                self._building.pop(key, None)
        return strip

    def _load(self, ep: EpisodeInfo, key: str) -> Strip | None:
        data_path, index_path = self.paths(ep, key)
        try:
            index = json.loads(index_path.read_text())
            data = data_path.read_bytes()
        except (OSError, ValueError):
            return None
        if index.get("format") != STRIP_FORMAT or index["offsets"][-1] != len(data) or index["frames"] != ep.length:
            return None  # torn or foreign: rebuilt
        return Strip(data, list(index["offsets"]), int(index["width"]), int(index["height"]))

    def _build(self, source: DatasetSource, ep: EpisodeInfo, view: str, key: str) -> Strip:
        strip = encode_strip(source.frames(ep, view))
        data_path, index_path = self.paths(ep, key)
        write_bytes_atomic(data_path, strip.data)
        write_json_atomic(index_path, strip.index())  # written last: its presence means complete
        return strip


def resample_nearest(masks: np.ndarray, height: int, width: int) -> np.ndarray:
    """bool [T, H, W] -> bool [T, height, width], nearest pixel centre (no blending of labels)."""
    T, H, W = masks.shape
    if (H, W) == (height, width):
        return masks
    rows = np.minimum(((np.arange(height) + 0.5) * H / height).astype(int), H - 1)
    cols = np.minimum(((np.arange(width) + 0.5) * W / width).astype(int), W - 1)
    return masks[:, rows][:, :, cols]


def mask_planes(masks: EpisodeMasks, view: str, entities: list[str], height: int, width: int) -> bytes:
    """The entities' masks of one view as bytes: [entity][frame][ceil(height*width/8)], each
    plane ``np.packbits`` of the frame's pixels in row-major order (most significant bit first)."""
    out = []
    for e in entities:
        m = resample_nearest(masks.get(view, e), height, width)
        out.append(np.packbits(m.reshape(m.shape[0], -1), axis=1).tobytes())
    return b"".join(out)
