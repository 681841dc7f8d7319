"""Helpers shared by stages: the task manifest, reading upstream unit outputs."""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..annotators import AnnotationRecord
from ..config import RunConfig, TaskManifest, TaskSpec, load_task_manifest
from ..errors import DataError
from ..hashing import sha256_file
from ..masks import EpisodeMasks
from ..sources import EpisodeInfo

SCOPES = ("subtask", "task", "full")
ANNOTATION_FILE = "annotation.json"
MASKS_FILE = "masks.npz"


@lru_cache(maxsize=8)
def _manifest(path: Path) -> TaskManifest:
    return load_task_manifest(path)


def task_manifest(cfg: RunConfig) -> TaskManifest | None:
    return _manifest(cfg.path(cfg.tasks)) if cfg.tasks is not None else None


def task_manifest_hash(cfg: RunConfig) -> str | None:
    return sha256_file(cfg.path(cfg.tasks)) if cfg.tasks is not None else None


def task_spec_for(cfg: RunConfig, ep: EpisodeInfo) -> TaskSpec:
    man = task_manifest(cfg)
    if man is None:
        raise DataError("the config names no task manifest (`tasks:`), but the annotate stage needs one", file=str(cfg.source_path))
    spec = man.for_task(ep.task)
    if spec is None:
        raise DataError(f"task {ep.task!r} is not in the task manifest (it has {[t.task for t in man.tasks]})", file=str(cfg.path(cfg.tasks)), episode=ep.episode_index)
    return spec


def read_annotation(unit_dir: Path) -> AnnotationRecord:
    return AnnotationRecord.from_json(json.loads((unit_dir / ANNOTATION_FILE).read_text()))


def read_masks(unit_dir: Path) -> EpisodeMasks:
    return EpisodeMasks.load(unit_dir / MASKS_FILE)


def relevance_masks(ann: AnnotationRecord, masks: EpisodeMasks, view: str) -> dict[str, np.ndarray]:
    """SPEC 3: the relevance mask of each scope, [T, H, W] bool."""
    from ..math.schedule import subtask_of_frames

    T = ann.length
    h, w = masks.shapes[view]
    sub = subtask_of_frames(ann.starts, T)
    per_frame = [ann.subtasks[i].entities for i in sub]
    task_ents = sorted({e for st in ann.subtasks for e in st.entities})
    return {
        "subtask": masks.union(view, per_frame),
        "task": masks.union(view, task_ents) if task_ents else np.zeros((T, h, w), bool),
        "full": np.ones((T, h, w), bool),
    }


def check_finite(arr: np.ndarray, what: str, episode: int, frames: list[int] | np.ndarray) -> None:
    if np.isfinite(arr.sum()):  # one pass: a NaN or Inf anywhere makes the sum non-finite
        return
    bad = ~np.isfinite(arr)
    if bad.any():
        first = int(np.nonzero(bad.reshape(bad.shape[0], -1).any(axis=1))[0][0])
        raise DataError(f"{what} contain NaN or Inf", episode=episode, frame=int(frames[first]))
