"""``manual``: import annotations a person wrote (or the demo's ground truth).

File format (JSON; docs/annotations.md)::

    {"format": "focal-prep/manual-annotations@1",
     "episodes": {"0": [{"start": 0, "description": "pick up the bowl", "entities": ["bowl"]},
                        {"start": 23, "description": "place the bowl on the plate"}]}}

``entities`` may be left out: the task manifest's entities of that subtask are used.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..config import TaskSpec
from ..errors import DataError
from ..hashing import sha256_json
from ..sources import DatasetSource, EpisodeInfo
from .base import AnnotationRecord, Subtask, validate_record

FORMAT = "focal-prep/manual-annotations@1"


class ManualAnnotator:
    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise DataError("manual annotation file not found", file=str(self.path))
        if self.path.is_dir():
            raise DataError("is a folder, not a manual annotation file (JSON)", file=str(self.path))
        try:
            self.data = json.loads(self.path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DataError(f"invalid JSON: {e}", file=str(self.path)) from None
        if not isinstance(self.data, dict) or self.data.get("format") != FORMAT:
            raise DataError(f"format must be {FORMAT!r}", file=str(self.path), field="format")
        if not isinstance(self.data.get("episodes", {}), dict):
            raise DataError("`episodes` must map episode indices to lists of subtasks", file=str(self.path), field="episodes")

    @classmethod
    def from_params(cls, params: Any, config: Any) -> "ManualAnnotator":
        """Parsed once per process and file version (planning asks for every episode)."""
        from ..engine.models import shared_model

        path = config.path(params.path)
        try:
            st = path.stat()
        except OSError:
            return cls(path)  # raises the named "not found" error
        return shared_model({"annotator": "manual", "path": str(path), "size": st.st_size, "mtime_ns": st.st_mtime_ns}, lambda: cls(path))

    def check(self, episodes: list[EpisodeInfo]) -> None:
        """Plan time: every episode the file names is an index the dataset has (a typo'd or
        stale key would otherwise be ignored in silence)."""
        known = {e.episode_index for e in episodes}
        for key in self.data.get("episodes", {}):
            try:
                ep = int(key)
            except ValueError:
                raise DataError(f"episode key {key!r} is not an episode index", file=str(self.path), field=f"episodes.{key}") from None
            if ep not in known:
                raise DataError(f"names episode {ep}, which the dataset does not have (it has {len(known)} episodes)", file=str(self.path), field=f"episodes.{key}")

    def identity(self) -> dict[str, Any]:
        """Nothing file-wide: each episode's unit depends on its own entry (``episode_inputs``),
        so editing one episode's boundaries re-runs that episode only."""
        return {"kind": "manual", "model": None, "prompt_version": None, "format": FORMAT}

    def episode_inputs(self, episode: EpisodeInfo, task: TaskSpec) -> dict[str, Any]:
        rows = self.data.get("episodes", {}).get(str(episode.episode_index))
        return {"entry_sha256": None if rows is None else sha256_json(rows)}

    def annotate(self, source: DatasetSource, episode: EpisodeInfo, task: TaskSpec) -> AnnotationRecord:
        ep = episode.episode_index
        rows = self.data.get("episodes", {}).get(str(ep))
        if rows is None:
            raise DataError("no annotation for this episode", file=str(self.path), episode=ep)
        if not isinstance(rows, list):
            raise DataError("an episode's entry must be a list of subtasks", file=str(self.path), episode=ep)
        starts = []
        for i, r in enumerate(rows):
            if not isinstance(r, dict):
                raise DataError(f"subtask {i} must be an object {{'start': frame, 'description': ...}}, got {r!r}", file=str(self.path), episode=ep)
            start = r.get("start")
            if not isinstance(start, int) or isinstance(start, bool):
                raise DataError(f"subtask {i}: 'start' must be a frame index (an integer), got {start!r}", file=str(self.path), episode=ep, field="start")
            starts.append(start)
        subtasks = []
        for i, r in enumerate(rows):
            spec_ents = task.subtasks[i].entities if i < len(task.subtasks) else []
            end = (starts[i + 1] - 1) if i + 1 < len(starts) else episode.length - 1
            subtasks.append(Subtask(i, r.get("description", ""), starts[i], end, list(r.get("entities", spec_ents))))
        rec = AnnotationRecord(ep, task.task, episode.length, subtasks, self.identity(), raw_response=rows)
        validate_record(rec, task, file=str(self.path))
        return rec
