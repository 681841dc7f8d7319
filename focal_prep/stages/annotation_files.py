"""Reading an annotate unit's output, and the relevance masks it defines with the masks.

Apart from ``common.py`` so that only the stages that read annotations (annotate, pool,
release) carry the annotators' code in their fingerprints.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..annotators.base import AnnotationRecord
from ..masks.storage import EpisodeMasks

ANNOTATION_FILE = "annotation.json"


def read_annotation(unit_dir: Path) -> AnnotationRecord:
    return AnnotationRecord.from_json(json.loads((unit_dir / ANNOTATION_FILE).read_text()))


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


