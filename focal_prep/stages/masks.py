"""masks: per-(frame, view, entity) binary masks of one episode, plus QA figures.

Masks are made for every entity of the episode's task (the task manifest's list), not only
the entities an annotation names: annotations change often (VLM runs, human review) and must
never invalidate masks or, through them, the teachers' cached sums.

QA per (view, entity): the fraction of frames where the mask is empty, the mean area, and
the frames where it covers nearly the whole image (a lost track often becomes one); plus
whatever the mask source reports itself (``EpisodeMasks.source_qa``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..atomic import write_json_atomic
from ..components import require_installed
from ..config import MASK_SOURCES, RunConfig
from ..engine import UnitContext
from ..masks import EpisodeMasks, make_mask_source
from ..math.atoms import MAX_ENTITIES
from ..errors import DataError
from .common import MASKS_FILE, BackendStage, TaskLookup, episode_entities, task_manifest, task_spec_for


class MasksStage(BackendStage):
    name = "masks"
    version = "2"
    registry = MASK_SOURCES
    field_path = "stages.masks"
    reads = {"ingest": ()}

    def component(self, config: RunConfig):
        return config.stages.masks

    def views(self, config: RunConfig) -> list[str]:
        return list(dict.fromkeys([*config.views.geometry, config.views.motion]))

    def params(self, config: RunConfig) -> dict[str, Any]:
        p = config.stages.masks
        return {"source": make_mask_source(p, config).identity(), "views": self.views(config), "near_full_fraction": p.near_full_fraction}

    def check(self, config: RunConfig, episodes) -> None:
        task_manifest(config)  # plan time: a missing or malformed manifest is named before any unit runs
        p = config.stages.masks
        require_installed("stages.masks.source", MASK_SOURCES, p)  # before the source's module is imported
        make_mask_source(p, config).check(episodes)

    def unit_inputs(self, config: RunConfig, episode) -> dict[str, Any]:
        p = config.stages.masks
        if "_tasks" not in self.__dict__:
            self._tasks = TaskLookup(config)
        try:
            entities = self._tasks.entities(episode)
        except DataError:
            entities = None  # the unit fails with the named error when it runs
        out: dict[str, Any] = {"entities": entities}
        if "_source" not in self.__dict__:  # one source object for the whole plan
            self._source = make_mask_source(p, config)
        if getattr(self._source, "makes_masks", True):
            try:
                task = self._tasks.spec(episode) if config.tasks is not None else None
            except DataError:
                task = None
            out |= self._source.episode_inputs(episode, task)
        return out

    def run(self, ctx: UnitContext) -> dict[str, Any]:
        ep, cfg = ctx.episode, ctx.config
        assert ep is not None
        entities = episode_entities(cfg, ep)
        if len(entities) > MAX_ENTITIES:
            raise DataError(f"the task has {len(entities)} entities; at most {MAX_ENTITIES} are supported", episode=ep.episode_index, field="entities")
        views = ctx.params["views"]
        p = cfg.stages.masks
        source = make_mask_source(p, cfg)
        if not getattr(source, "makes_masks", True) or not entities:
            masks = EpisodeMasks(ep.length, {v: (ep.cameras[v].height, ep.cameras[v].width) for v in views})
        else:
            task = task_spec_for(cfg, ep) if cfg.tasks is not None else None  # detection phrases for open-vocabulary sources
            masks = source.episode_masks(ctx.source, ep, views, entities, task)
        masks.entities = list(entities)
        masks.save(ctx.out_dir / MASKS_FILE)
        qa = mask_qa(masks, views, entities, p.near_full_fraction)
        for v, per in masks.source_qa.items():
            for e, q in per.items():
                qa.setdefault(v, {}).setdefault(e, {})["source"] = q
        write_json_atomic(ctx.out_dir / "qa.json", qa)
        never = [f"{v}/{e}" for v, per in qa.items() for e, q in per.items() if q.get("empty_rate") == 1.0]
        if never and getattr(source, "makes_masks", True):
            ctx.log.warning("entities never visible: %s (their masks are empty in every frame of that view)", ", ".join(never))
        return {"entities": entities, "flags": sum(len(q.get("near_full_frames", [])) for v in qa.values() for q in v.values()), "never_visible": never}


def mask_qa(masks: EpisodeMasks, views: list[str], entities: list[str], near_full: float) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for v in views:
        out[v] = {}
        for e in entities:
            m = masks.get(v, e)
            area = m.reshape(m.shape[0], -1).mean(axis=1)
            out[v][e] = {
                "empty_rate": float(np.mean(area == 0)),
                "mean_area": float(area.mean()),
                "near_full_frames": np.nonzero(area >= near_full)[0].tolist(),
                "never_visible": bool((area == 0).all()),
            }
    return out
