"""``source: none``: no masks (every mask empty); only full-scope targets are valid."""

from __future__ import annotations

from typing import Any

from ..sources import DatasetSource, EpisodeInfo
from .storage import EpisodeMasks


class NoMaskSource:
    makes_masks = False

    @classmethod
    def from_params(cls, params: Any, config: Any) -> "NoMaskSource":
        return cls()

    def identity(self) -> dict[str, Any]:
        return {"kind": "none"}

    def episode_inputs(self, episode: EpisodeInfo, task: Any = None) -> dict[str, Any]:
        return {}

    def check(self, episodes: list[EpisodeInfo]) -> None:
        pass

    def episode_masks(self, source: DatasetSource, episode: EpisodeInfo, views: list[str], entities: list[str], task: Any = None) -> EpisodeMasks:
        return EpisodeMasks(episode.length, {v: (episode.cameras[v].height, episode.cameras[v].width) for v in views})
