"""annotate: the ordered subtasks of one episode, with start/end frames, entities and provenance.

Without an ``annotate`` config the episode is one subtask (the task text) with no entities:
only the ``full`` scope can then be valid, and the release says so.

Fingerprints are per episode: the annotator's identity (kind, model, prompt), the episode's
own content, its task's manifest entry and the annotator's per-episode inputs (e.g. its entry
of the annotation file). Editing one episode's boundaries re-runs that episode only.
"""

from __future__ import annotations

from typing import Any

from ..annotators import AnnotationRecord, make_annotator
from ..annotators.base import Subtask
from ..atomic import write_json_atomic
from ..components import require_installed
from ..config import ANNOTATORS, RunConfig
from ..engine import UnitContext
from ..errors import DataError
from ..hashing import sha256_json
from .annotation_files import ANNOTATION_FILE
from .common import BackendStage, TaskLookup, task_manifest, task_spec_for


class AnnotateStage(BackendStage):
    name = "annotate"
    version = "2"
    registry = ANNOTATORS
    field_path = "stages.annotate"
    reads = {"ingest": ()}

    def component(self, config: RunConfig):
        return config.stages.annotate

    def params(self, config: RunConfig) -> dict[str, Any]:
        p = config.stages.annotate
        if p is None:
            return {"annotator": {"kind": "none"}}
        return {"annotator": make_annotator(p, config).identity(), "review_state": p.review_state}

    def check(self, config: RunConfig, episodes) -> None:
        """Plan time: the task manifest parses and what the annotator's config names exists
        (e.g. the VLM's views); units are keyed on ingest's output, so nothing else reads the
        manifest before a unit runs."""
        task_manifest(config)  # the named error for a missing or malformed manifest
        p = config.stages.annotate
        if p is not None:
            require_installed("stages.annotate.annotator", ANNOTATORS, p)  # before the annotator's module is imported
            ann = make_annotator(p, config)
            if hasattr(ann, "check"):
                ann.check(episodes)
            if p.review is not None:  # a decision for an episode the dataset lacks is a typo
                from ..annotators.review import read_review

                path = config.path(p.review)
                known = {e.episode_index for e in episodes}
                stray = sorted(int(k) for k in read_review(path)["episodes"] if int(k) not in known)
                if stray:
                    raise DataError(f"decisions for episodes {stray[:10]}, which the dataset does not have (it has {len(known)} episodes)", file=str(path), field="episodes")

    def unit_inputs(self, config: RunConfig, episode) -> dict[str, Any]:
        """This episode's own inputs only: its task's manifest entry, what the annotator says
        its annotation depends on (e.g. its entry of the annotation file, its sampled frames)
        and its review entry, so reviewing or re-annotating episode 3 re-runs episode 3 alone."""
        p = config.stages.annotate
        if p is None:
            return {}
        from ..annotators.review import review_entry

        if "_tasks" not in self.__dict__:  # one manifest lookup and one annotator per plan
            self._tasks, self._annotator, self._task_sha = TaskLookup(config), make_annotator(p, config), {}
        out: dict[str, Any] = {"review": review_entry(config.path(p.review), episode.episode_index) if p.review else None}
        try:
            task = self._tasks.spec(episode)
        except DataError:  # a task missing from the manifest: the unit itself reports it
            return out | {"task_entry_sha256": None}
        if id(task) not in self._task_sha:  # one hash per task, not per episode
            self._task_sha[id(task)] = (task, sha256_json(task.model_dump(mode="json")))
        return out | {"task_entry_sha256": self._task_sha[id(task)][1], **self._annotator.episode_inputs(episode, task)}

    def run(self, ctx: UnitContext) -> dict[str, Any]:
        ep, cfg = ctx.episode, ctx.config
        assert ep is not None
        p = cfg.stages.annotate
        if p is None:
            rec = AnnotationRecord(ep.episode_index, ep.task, ep.length, [Subtask(0, ep.task, 0, ep.length - 1, [])], {"kind": "none", "model": None, "prompt_version": None})
        else:
            rec = make_annotator(p, cfg).annotate(ctx.source, ep, task_spec_for(cfg, ep))
            if not rec.validation.get("flagged"):  # a flagged episode stays 'unreviewed' until reviewed
                rec.review_state = p.review_state
            if p.review is not None:  # the reviewer's decision for this episode
                from ..annotators.review import apply_review, review_entry

                rec = apply_review(rec, review_entry(cfg.path(p.review), ep.episode_index), task_spec_for(cfg, ep), file=str(cfg.path(p.review)))
        write_json_atomic(ctx.out_dir / ANNOTATION_FILE, rec.to_json())
        return {"starts": rec.starts, "repairs": len(rec.repairs), "flagged": bool(rec.validation.get("flagged")), "review_state": rec.review_state}
