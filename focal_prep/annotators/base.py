"""Annotation records, their validation, and the annotator factory."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

from ..config import TaskSpec
from ..errors import DataError
from ..sources import DatasetSource, EpisodeInfo

RECORD_FORMAT = "focal-prep/annotation@1"


@dataclass
class Subtask:
    index: int
    description: str
    start: int
    end: int  # inclusive last frame
    entities: list[str]


@dataclass
class AnnotationRecord:
    episode_index: int
    task: str
    length: int
    subtasks: list[Subtask]
    annotator: dict[str, Any]  # kind, model, prompt_version
    raw_response: Any = None
    validation: dict[str, Any] = field(default_factory=lambda: {"ok": True, "errors": []})
    repairs: list[str] = field(default_factory=list)
    review_state: str = "unreviewed"

    @property
    def starts(self) -> list[int]:
        return [s.start for s in self.subtasks]

    def to_json(self) -> dict[str, Any]:
        return {"format": RECORD_FORMAT, **asdict(self)}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "AnnotationRecord":
        d = {k: v for k, v in d.items() if k != "format"}
        d["subtasks"] = [Subtask(**s) for s in d["subtasks"]]
        return cls(**d)


class Annotator(Protocol):
    """Fingerprints are per episode: ``identity`` is what every episode's annotation depends on
    (kind, model and checkpoint hash, prompt version, sampling parameters; never a whole
    annotation file), ``episode_inputs`` what one episode's depends on besides its own content
    and its task's manifest entry (e.g. the hash of its entry in an annotation file). Editing
    episode 3 must change episode 3's inputs only."""

    def identity(self) -> dict[str, Any]: ...

    def episode_inputs(self, episode: EpisodeInfo, task: TaskSpec) -> dict[str, Any]: ...

    def annotate(self, source: DatasetSource, episode: EpisodeInfo, task: TaskSpec) -> AnnotationRecord: ...


def build_subtasks(starts: list[int], length: int, task: TaskSpec, entities: list[list[str]] | None = None) -> list[Subtask]:
    out = []
    for i, s in enumerate(starts):
        end = (starts[i + 1] - 1) if i + 1 < len(starts) else length - 1
        ents = entities[i] if entities is not None else list(task.subtasks[i].entities)
        out.append(Subtask(i, task.subtasks[i].description, int(s), int(end), ents))
    return out


def validate_record(rec: AnnotationRecord, task: TaskSpec, file: str | None = None) -> None:
    """SPEC 2: s_1 = 0 < s_2 < ... < s_n < T, descriptions verbatim and in the manifest's
    order, entities among the task's. Raises a DataError naming the episode and frame."""
    ep = rec.episode_index
    if len(rec.subtasks) != len(task.subtasks):
        raise DataError(f"{len(rec.subtasks)} subtasks annotated, the task has {len(task.subtasks)}", file=file, episode=ep)
    prev = -1
    for i, (st, spec) in enumerate(zip(rec.subtasks, task.subtasks)):
        if st.description != spec.description:
            raise DataError(f"subtask {i} description {st.description!r} is not the manual description {spec.description!r}", file=file, episode=ep)
        if i == 0 and st.start != 0:
            raise DataError(f"the first subtask starts at frame {st.start}; annotation must cover the episode from frame 0", file=file, episode=ep, frame=st.start)
        if st.start <= prev:
            raise DataError(f"subtask {i} starts at frame {st.start}, not after subtask {i - 1} (frame {prev}): annotation goes backwards", file=file, episode=ep, frame=st.start)
        if st.start >= rec.length:
            raise DataError(f"subtask {i} starts at frame {st.start}, past the episode's last frame {rec.length - 1}", file=file, episode=ep, frame=st.start)
        unknown = [e for e in st.entities if e not in task.entities]
        if unknown:
            raise DataError(f"subtask {i} names entities {unknown} that task {task.task!r} does not have {task.entities}", file=file, episode=ep, frame=st.start)
        if not st.entities:
            raise DataError(f"subtask {i} has no entities", file=file, episode=ep, frame=st.start)
        prev = st.start
    if rec.subtasks and rec.subtasks[-1].end != rec.length - 1:
        raise DataError(f"annotation ends at frame {rec.subtasks[-1].end}, the episode at {rec.length - 1}", file=file, episode=ep)


# The registry (name -> config class + "module:Class") is ``focal_prep.config.ANNOTATORS``: a
# new annotator is one module with a class built by ``from_params(its params, run config)``,
# one config class and one registry line there.
def make_annotator(params: Any, config: Any) -> Annotator:
    """This process's annotator for ``params`` (a backend caches what is costly to build: a
    manual file is parsed once per version, a model loaded once per process)."""
    from ..config import ANNOTATORS

    return ANNOTATORS.implementation(params).from_params(params, config)
