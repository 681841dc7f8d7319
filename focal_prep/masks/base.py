"""The mask-source interface: per-(frame, view, entity) masks in the dataset's orientation."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

from ..config import MASK_SOURCES
from .storage import EpisodeMasks

if TYPE_CHECKING:
    from ..sources import DatasetSource, EpisodeInfo


class MaskSource(Protocol):
    """Masks are made for every entity of the episode's task (the task manifest's entity list),
    not only those an annotation names, so that re-annotating never re-runs masks or teachers.
    ``identity`` is what all episodes' masks depend on (kind, models' checkpoint hashes,
    thresholds), ``episode_inputs`` what one episode's depends on besides its own content
    (e.g. its sidecar file's hash); ``check`` runs at plan time, before any unit."""

    makes_masks: bool = True  # False for `source: none` (empty masks, nothing per episode)

    def identity(self) -> dict[str, Any]:
        """What produced the masks (kind, model or sidecar hash) for provenance and fingerprints."""
        ...

    def episode_inputs(self, episode: EpisodeInfo, task: Any = None) -> dict[str, Any]:
        """``task``: the episode's TaskSpec (detection phrases for open-vocabulary sources)."""
        ...

    def check(self, episodes: list[EpisodeInfo]) -> None:
        """Plan-time checks (files exist, episode counts match); raise a FocalPrepError."""
        ...

    def episode_masks(self, source: DatasetSource, episode: EpisodeInfo, views: list[str], entities: list[str], task: Any = None) -> EpisodeMasks:
        """Binary masks of the whole visible entity for every frame, already in the dataset's
        image orientation. A view where an entity is never visible simply has an empty mask."""
        ...


# The registry (name -> config class + "module:Class") is ``focal_prep.config.MASK_SOURCES``:
# a new mask source is one module with a class built by ``from_params(its params, run
# config)``, one config class and one registry line there.


def make_mask_source(params: Any, config: Any) -> MaskSource:
    """The configured mask source (its module is imported now)."""
    return MASK_SOURCES.implementation(params).from_params(params, config)
