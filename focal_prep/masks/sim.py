"""``sim`` mask source: simulator element segmentation saved in a lossless sidecar.

Sidecar layout (written by ``focal_prep.demo``; a LIBERO/RoboCasa replay source would write
the same from replayed states -> element segmentation -> entity lookup table):

    <sidecar>/meta.json               {"format": "focal-prep/sim-sidecar@1", "entities": [...],
                                       "views": {view: {"height", "width", "orientation"}},
                                       "episodes": {"<index>": {"length": T}}}
    <sidecar>/episode_<index:06d>.npz  seg|<view>: uint8 [T, H, W] (0 = no entity, i+1 =
                                       entities[i]), as rendered

``orientation`` says how the renderer's image relates to the dataset's: "none", "flipud"
(OpenGL bottom-up), "rot180". Masks are brought into the dataset's orientation first.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic import load_npz
from ..errors import DataError
from ..hashing import FileHashCache
from ..sources import DatasetSource, EpisodeInfo
from .storage import EpisodeMasks

FORMAT = "focal-prep/sim-sidecar@1"
ORIENTATIONS = {
    "none": lambda a: a,
    "flipud": lambda a: a[:, ::-1, :],
    "rot180": lambda a: a[:, ::-1, ::-1],
}


class SimSidecarSource:
    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        meta_path = self.root / "meta.json"
        if not meta_path.exists():
            raise DataError("mask sidecar has no meta.json", file=str(meta_path))
        try:
            self.meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DataError(f"invalid JSON: {e}", file=str(meta_path)) from None
        if not isinstance(self.meta, dict):
            raise DataError("expected a JSON object", file=str(meta_path))
        if self.meta.get("format") != FORMAT:
            raise DataError(f"unknown sidecar format {self.meta.get('format')!r} (expected {FORMAT!r})", file=str(meta_path), field="format")
        if not isinstance(self.meta.get("entities"), list) or not all(isinstance(e, str) for e in self.meta["entities"]):
            raise DataError("`entities` must be a list of entity names", file=str(meta_path), field="entities")
        self.entities: list[str] = list(self.meta["entities"])
        self._hash = FileHashCache()

    @classmethod
    def from_params(cls, params: Any, config: Any) -> "SimSidecarSource":
        return cls(config.path(params.sidecar))

    def identity(self) -> dict[str, Any]:
        """What every episode's masks depend on: the entity table and the views' declared
        geometry. Per-episode files and lengths are ``episode_inputs`` (appending episodes to a
        sidecar invalidates nothing)."""
        return {"kind": "sim", "format": FORMAT, "entities": self.entities, "views": self.meta.get("views", {})}

    def episode_inputs(self, episode: EpisodeInfo, task: Any = None) -> dict[str, Any]:
        ep = episode.episode_index
        return {"sidecar_episode_sha256": self.episode_fingerprint(ep), "sidecar_episode_meta": self.meta.get("episodes", {}).get(str(ep))}

    def check(self, episodes: list[EpisodeInfo]) -> None:
        self.check_dataset(len(episodes))

    def episode_file(self, episode_index: int) -> Path:
        return self.root / f"episode_{episode_index:06d}.npz"

    def episode_fingerprint(self, episode_index: int) -> str:
        p = self.episode_file(episode_index)
        return self._hash(p) if p.exists() else "missing"

    def check_dataset(self, n_episodes: int) -> None:
        n = len(self.meta.get("episodes", {}))
        if n != n_episodes:
            raise DataError(f"sidecar describes {n} episodes but the dataset has {n_episodes}", file=str(self.root / "meta.json"))

    def episode_masks(self, source: DatasetSource, episode: EpisodeInfo, views: list[str], entities: list[str], task: Any = None) -> EpisodeMasks:
        ep = episode.episode_index
        path = self.episode_file(ep)
        meta_ep = self.meta.get("episodes", {}).get(str(ep))
        if meta_ep is None or not path.exists():
            raise DataError("the mask sidecar has no such episode", file=str(path), episode=ep)
        unknown = [e for e in entities if e not in self.entities]
        if unknown:
            raise DataError(f"entities {unknown} are not in the sidecar's entity table {self.entities}", file=str(self.root / "meta.json"), episode=ep)
        z = load_npz(path)
        shapes = {v: (episode.cameras[v].height, episode.cameras[v].width) for v in views}
        out = EpisodeMasks(episode.length, shapes)
        for view in views:
            key = f"seg|{view}"
            vmeta = self.meta["views"].get(view)
            if key not in z or vmeta is None:
                raise DataError(f"the sidecar has no segmentation for view {view!r}", file=str(path), episode=ep, field=view)
            seg = z[key]
            if seg.shape[0] != episode.length:
                raise DataError(f"sidecar has {seg.shape[0]} frames, the dataset episode has {episode.length}", file=str(path), episode=ep, field=view)
            orient = vmeta.get("orientation", "none")
            if orient not in ORIENTATIONS:
                raise DataError(f"unknown orientation {orient!r}", file=str(self.root / "meta.json"), field=f"views.{view}.orientation")
            seg = ORIENTATIONS[orient](seg)
            if seg.shape[1:] != shapes[view]:
                raise DataError(
                    f"sidecar masks are {seg.shape[2]}x{seg.shape[1]}, the dataset's images are {shapes[view][1]}x{shapes[view][0]}",
                    file=str(path), episode=ep, field=view,
                )
            if not np.issubdtype(seg.dtype, np.integer):
                raise DataError(f"masks must be integer entity ids (0: none), not {seg.dtype}", file=str(path), episode=ep, field=key)
            if seg.size and int(seg.min()) < 0:
                f = int(np.nonzero((seg < 0).reshape(len(seg), -1).any(axis=1))[0][0])
                raise DataError(f"mask id {int(seg.min())} is negative (ids are 0: none, 1..{len(self.entities)}: entities)", file=str(path), episode=ep, frame=f, field=key)
            top = int(seg.max()) if seg.size else 0
            if top > len(self.entities):
                f = int(np.nonzero((seg > len(self.entities)).reshape(len(seg), -1).any(axis=1))[0][0])
                raise DataError(f"mask id {top} is outside the sidecar's entity table ({len(self.entities)} entities)", file=str(path), episode=ep, frame=f, field=key)
            for e in entities:
                out.masks[(view, e)] = np.ascontiguousarray(seg == self.entities.index(e) + 1)
        return out
