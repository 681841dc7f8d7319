"""``vlm``: a vision-language model places each manual subtask's start and names its entities.

Per episode: sample frames (``sample_fps``, ``max_frames``) from the configured views, tile them
into contact sheets with the frame number burned in, and ask for JSON (one item per manual
description: index, start frame, entities). Every answer is validated here, whatever the
backend or the server promised: think blocks and code fences stripped, JSON parsed, checked
with pydantic, then against the episode and the task manifest.

Safe repairs are applied and recorded (items listed out of order sorted by index; the first
start set to 0; a start past the end clamped; a boundary within ``snap_tolerance_frames`` of a
gripper event snapped to it; an entity written as its phrase mapped to its name; the robot or
gripper dropped when the subtask keeps another entity). Anything else is sent back once with
the validation error; a second invalid answer flags the episode: ``validation.ok`` false,
``validation.flagged`` true with the reason, ``review_state`` 'unreviewed', and fallback
boundaries (gripper events when configured, else evenly spaced) with the manifest's entities,
so downstream stages still run while the subtask scope waits for review.

Masks exist only for the task manifest's entities: an open-vocabulary phrase that names none
of them flags the episode with "no mask for entity X: add it to the task manifest".

Responses are cached by content (``response_cache``), so a rerun makes no request and writes
the same bytes; a failed request raises ``VLMRequestError`` and is never cached. Only the
sampled frames are decoded, and only when a request is actually sent.

Throughput: one episode is one annotate unit; the engine runs ``params.unit_concurrency()``
units of one worker process at once in threads (``max_concurrency`` for a served model), so
requests to the servers overlap. Everything here is thread-safe: the annotator holds no
mutable state but its counters (locked), the backend is shared per process and bounds the
requests in flight, the response cache writes each entry atomically under a unique name.
"""

from __future__ import annotations

import json
import logging
import re
import threading
from functools import cached_property
from importlib import resources
from pathlib import Path
from string import Template
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError

from ..config import TaskSpec, VLMAnnotatorParams
from ..errors import ConfigError, DataError
from ..hashing import sha256_bytes, sha256_json
from ..sources import DatasetSource, EpisodeInfo
from .base import AnnotationRecord, build_subtasks, validate_record
from .contact_sheet import make_tiles, pack_sheets, sample_frame_indices
from .response_cache import ResponseCache, cache_key

log = logging.getLogger("focal_prep")

CODE_VERSION = "1"  # bump when validation/repair changes what a record holds
ROBOT_WORDS = {"robot", "gripper", "grippers", "arm", "arms", "end-effector", "effector", "eef", "finger", "fingers", "manipulator", "hand", "hands", "panda", "claw"}


# ----------------------------------------------------------------------------- prompt


def load_prompt(name: str) -> tuple[str, str]:
    """(template text, its SHA-256) of ``prompts/<name>.txt``."""
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise ConfigError(f"stages.annotate.prompt: {name!r} is not a prompt name")
    f = resources.files(__package__) / "prompts" / f"{name}.txt"
    if not f.is_file():
        have = sorted(p.name[:-4] for p in (resources.files(__package__) / "prompts").iterdir() if p.name.endswith(".txt"))
        raise ConfigError(f"stages.annotate.prompt: no prompt template {name!r} (have {have})")
    data = f.read_bytes()
    return data.decode(), sha256_bytes(data)


def answer_schema(task: TaskSpec, vocabulary: str) -> dict[str, Any]:
    """JSON schema of the answer for one task (closed vocabulary: entities as an enum)."""
    ent: dict[str, Any] = {"type": "string", "enum": list(task.entities)} if vocabulary == "closed" else {"type": "string", "minLength": 1}
    n = len(task.subtasks)
    item = {
        "type": "object",
        "properties": {"index": {"type": "integer", "minimum": 0, "maximum": n - 1}, "start": {"type": "integer", "minimum": 0},
                       "entities": {"type": "array", "items": ent, "minItems": 1}},
        "required": ["index", "start", "entities"],
        "additionalProperties": False,
    }
    return {"type": "object", "properties": {"subtasks": {"type": "array", "items": item, "minItems": n, "maxItems": n}},
            "required": ["subtasks"], "additionalProperties": False}


def render_prompt(template: str, task: TaskSpec, length: int, frames: list[int], views: list[str], vocabulary: str, schema: dict[str, Any]) -> str:
    if vocabulary == "closed":
        vocab = "Use only these entity names: " + ", ".join(task.entities) + "."
    else:
        vocab = "Name each entity with a short noun phrase (for example: " + ", ".join(task.phrase(e) for e in task.entities) + ")."
    return Template(template).substitute(
        task=task.task, last_frame=length - 1, frames=", ".join(map(str, frames)),
        views_text=" and ".join(views) if len(views) > 1 else f"the {views[0]} view",
        descriptions="\n".join(f"{i}. {s.description}" for i, s in enumerate(task.subtasks)),
        vocabulary_text=vocab, schema=json.dumps(schema, sort_keys=True),
    )


# ----------------------------------------------------------------------------- parsing


class AnswerItem(BaseModel):
    model_config = ConfigDict(extra="ignore")
    index: int
    start: int
    entities: list[str]


class Answer(BaseModel):
    model_config = ConfigDict(extra="ignore")
    subtasks: list[AnswerItem]


_THINK = re.compile(r"<think>.*?</think>", re.S | re.I)
_FENCE = re.compile(r"```(?:json|JSON)?\s*(.*?)```", re.S)


def parse_answer(text: str) -> tuple[Answer | None, str | None]:
    """(answer, None) or (None, why it is not a valid answer). Think blocks (also one left
    open before its ``</think>``) and code fences are stripped; the first JSON object is read."""
    t = _THINK.sub("", text)
    if "</think>" in t:
        t = t.split("</think>", 1)[1]
    m = _FENCE.search(t)
    if m:
        t = m.group(1)
    start = t.find("{")
    if start < 0:
        return None, "the answer contains no JSON object"
    try:
        obj, _ = json.JSONDecoder().raw_decode(t[start:])
    except json.JSONDecodeError as e:
        return None, f"the answer is not valid JSON ({e.msg} at character {e.pos}; truncated?)"
    try:
        return Answer.model_validate(obj), None
    except ValidationError as e:
        errs = "; ".join(f"{'.'.join(map(str, x['loc'])) or 'answer'}: {x['msg']}" for x in e.errors()[:5])
        return None, f"the JSON does not match the schema: {errs}"


# ----------------------------------------------------------------------------- validation


def _norm(s: str) -> str:
    return re.sub(r"[\s_\-]+", " ", s.strip().lower())


def is_robot_phrase(phrase: str) -> bool:
    return bool(set(re.split(r"[\s_]+", phrase.strip().lower())) & ROBOT_WORDS)


def check_answer(answer: Answer, task: TaskSpec, length: int, vocabulary: str, events: list[int], tolerance: int) -> tuple[list[int], list[list[str]], list[str], list[str]]:
    """Validate and safely repair one parsed answer. Returns (starts, entities, repairs, errors);
    the answer is usable when ``errors`` is empty."""
    n = len(task.subtasks)
    repairs: list[str] = []
    errors: list[str] = []
    items = list(answer.subtasks)
    idx = [it.index for it in items]
    missing = [i for i in range(n) if i not in idx]
    if missing:
        errors += [f"subtask {i} ({task.subtasks[i].description!r}) is missing" for i in missing]
    extra = sorted({i for i in idx if not 0 <= i < n})
    if extra:
        errors.append(f"subtask indices {extra} do not exist (the task has subtasks 0 to {n - 1})")
    dup = sorted({i for i in idx if idx.count(i) > 1})
    if dup:
        errors.append(f"subtasks {dup} are given more than once")
    if errors:
        return [], [], repairs, errors
    if idx != sorted(idx):
        items.sort(key=lambda it: it.index)
        repairs.append(f"sorted the items by index (listed as {idx})")
    starts = [it.start for it in items]
    if starts[0] != 0:
        repairs.append(f"first start {starts[0]} set to 0 (the first subtask covers the episode from frame 0)")
        starts[0] = 0
    for i in range(1, n):
        if starts[i] > length - 1:
            repairs.append(f"subtask {i} start {starts[i]} clamped to the last frame {length - 1}")
            starts[i] = length - 1
        elif starts[i] < 0:
            errors.append(f"subtask {i} starts at frame {starts[i]}, before the episode")
    if tolerance > 0 and events:
        for i in range(1, n):
            near = min(events, key=lambda e: (abs(e - starts[i]), e))
            lo, hi = starts[i - 1], starts[i + 1] if i + 1 < n else length
            if near != starts[i] and abs(near - starts[i]) <= tolerance and lo < near < hi:
                repairs.append(f"subtask {i} start {starts[i]} snapped to the gripper event at frame {near}")
                starts[i] = near
    for i in range(1, n):
        if starts[i] <= starts[i - 1]:
            errors.append(f"subtask {i} ({task.subtasks[i].description!r}) starts at frame {starts[i]}, not after subtask {i - 1} at frame {starts[i - 1]}: starts must strictly increase")
    entities: list[list[str]] = []
    by_name = {_norm(e): e for e in task.entities}
    by_phrase = {_norm(task.phrase(e)): e for e in task.entities}
    for i, it in enumerate(items):
        ents: list[str] = []
        for raw in it.entities:
            if not raw.strip():
                errors.append(f"subtask {i} has an empty entity")
                continue
            if is_robot_phrase(raw):
                repairs.append(f"subtask {i}: dropped {raw!r} (the robot and gripper are never entities)")
                continue
            if raw in task.entities:
                name = raw
            elif _norm(raw) in by_name or _norm(raw) in by_phrase:
                name = by_name.get(_norm(raw)) or by_phrase[_norm(raw)]
                repairs.append(f"subtask {i}: entity {raw!r} read as {name!r}")
            elif vocabulary == "closed":
                errors.append(f"subtask {i}: entity {raw!r} is not in the vocabulary {list(task.entities)}")
                continue
            else:
                errors.append(f"subtask {i}: no mask for entity {raw!r}: add it to the task manifest")
                continue
            if name not in ents:
                ents.append(name)
        if not ents and not any(e.startswith(f"subtask {i}:") for e in errors):
            errors.append(f"subtask {i} ({task.subtasks[i].description!r}) names no entity besides the robot or gripper")
        entities.append(ents)
    return starts, entities, repairs, errors


def even_starts(n: int, length: int) -> list[int]:
    return [int(round(i * length / n)) for i in range(n)]


# ----------------------------------------------------------------------------- annotator


class RequestCounter:
    """Requests made / answered from cache / failed (progress bar, reports). Each annotator has
    one; ``TOTALS`` adds up every annotator of this process (the engine makes one per unit)."""

    def __init__(self, parent: "RequestCounter | None" = None) -> None:
        self._lock = threading.Lock()
        self.parent = parent
        self.requests = self.cached = self.failed = 0

    def add(self, what: str) -> None:
        with self._lock:
            setattr(self, what, getattr(self, what) + 1)
        if self.parent is not None:
            self.parent.add(what)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return {"requests": self.requests, "cached": self.cached, "failed": self.failed}


TOTALS = RequestCounter()


class VLMAnnotator:
    @classmethod
    def from_params(cls, params: VLMAnnotatorParams, config: Any) -> "VLMAnnotator":
        return cls(params, config)

    def __init__(self, params: VLMAnnotatorParams, config: Any = None, cache_root: Path | None = None, backend: Any = None) -> None:
        self.p = params
        self.config = config
        self.template, self.template_sha256 = load_prompt(params.prompt)
        if cache_root is None and config is not None:
            cache_root = config.path(config.output_root) / "cache" / "vlm_responses"
        self.cache = ResponseCache(cache_root) if cache_root is not None else None
        self._backend = backend
        self.counter = RequestCounter(TOTALS)
        if params.backend == "openai" and backend is None:
            self.backend  # fail at construction (plan time) on a missing key variable or URL

    @cached_property
    def backend(self):
        if self._backend is None:
            from .vlm_backends import make_backend

            self._backend = make_backend(self.p, self.config)
        return self._backend

    # -- fingerprints -------------------------------------------------------------------

    def identity(self) -> dict[str, Any]:
        p = self.p
        return {
            "kind": "vlm", **self.backend.identity(), "code_version": CODE_VERSION,
            "prompt_version": p.prompt, "prompt_sha256": self.template_sha256,
            "sampling": p.sampling.model_dump(), "structured_output": p.structured_output,
            "sample_fps": p.sample_fps, "max_frames": p.max_frames, "views": list(p.views),
            "tile_size": p.tile_size, "tiles_per_sheet": p.tiles_per_sheet, "sheet_columns": p.sheet_columns,
            "vocabulary": p.vocabulary, "snap_tolerance_frames": p.snap_tolerance_frames,
            "gripper": p.gripper.model_dump() if p.gripper else None,
        }

    def check(self, episodes: list[EpisodeInfo]) -> None:
        """Plan time: the configured views are cameras of every episode; what ``spawn`` names
        (server program, model folder, GPUs) exists."""
        if self.p.spawn is not None:
            from .vlm_spawn import check_spawn

            check_spawn(self.p, self.config)
        for ep in episodes:
            missing = [v for v in self.p.views if v not in ep.cameras]
            if missing:
                raise ConfigError(f"stages.annotate.views: {missing} are not cameras of the dataset (episode {ep.episode_index} has {sorted(ep.cameras)})")

    def sampled_frames(self, episode: EpisodeInfo) -> list[int]:
        return sample_frame_indices(episode.length, episode.fps, self.p.sample_fps, self.p.max_frames)

    def episode_inputs(self, episode: EpisodeInfo, task: TaskSpec) -> dict[str, Any]:
        """What this episode's request depends on beyond its content fingerprint: the sampled
        frames and its task's manifest entry (not the whole manifest)."""
        return {"frames": self.sampled_frames(episode), "task_sha256": sha256_json(task.model_dump(mode="json"))}

    # -- one episode ----------------------------------------------------------------------

    def _gripper_events(self, source: DatasetSource, episode: EpisodeInfo) -> list[int]:
        g = self.p.gripper
        if g is None or self.p.snap_tolerance_frames == 0:
            return []
        from .gripper_events import gripper_events

        state = source.column(episode, g.state_key)
        try:
            x = state[:, g.gripper_dims]
        except IndexError:
            raise DataError(f"gripper_dims {g.gripper_dims} are out of range for a state of {state.shape[1]} dims", episode=episode.episode_index, field=g.state_key) from None
        signal = x.max(axis=1) - x.min(axis=1) if g.reduce == "spread" and x.shape[1] > 1 else x.mean(axis=1)
        return sorted({end for _, end, _ in gripper_events(signal, g.closing, g.smooth_frames, g.min_gap_frames) if 0 < end < episode.length})

    def _fallback_starts(self, source: DatasetSource, episode: EpisodeInfo, task: TaskSpec) -> tuple[list[int], str]:
        if self.p.gripper is not None:
            from .gripper_events import GripperEventsAnnotator

            try:
                return GripperEventsAnnotator(self.p.gripper).annotate(source, episode, task).starts, "gripper-events"
            except DataError:
                pass
        return even_starts(len(task.subtasks), episode.length), "even"

    def contact_sheets(self, source: DatasetSource, episode: EpisodeInfo, frames: list[int]):
        """(tiles, sheets) of the sampled ``frames``; only those frames are decoded."""
        missing = [v for v in self.p.views if v not in episode.cameras]
        if missing:
            raise DataError(f"views {missing} (stages.annotate.views) are not cameras of the dataset (it has {sorted(episode.cameras)})", episode=episode.episode_index)
        views = {v: source.frames(episode, v, indices=frames) for v in self.p.views}
        tiles = make_tiles(views, frames, self.p.tile_size, sampled=True)
        return tiles, pack_sheets(tiles, self.p.tiles_per_sheet, self.p.sheet_columns)

    def _ask(self, key_parts: dict[str, Any], request) -> str:
        """The answer for ``request`` from the cache, else from the backend (then cached)."""
        key = cache_key(key_parts)
        if self.cache is not None and (hit := self.cache.get(key)) is not None:
            self.counter.add("cached")
            return hit["response"]["text"]
        try:
            resp = self.backend.complete(request)
        except Exception:
            self.counter.add("failed")
            raise
        self.counter.add("requests")
        if self.cache is not None:
            self.cache.put(key, key_parts, resp)
        return resp["text"]

    def annotate(self, source: DatasetSource, episode: EpisodeInfo, task: TaskSpec) -> AnnotationRecord:
        from .vlm_backends import ChatRequest, Sheets

        ep, T, n = episode.episode_index, episode.length, len(task.subtasks)
        if T < n:
            raise DataError(f"the episode has {T} frames, fewer than its {n} subtasks", episode=ep)
        frames = self.sampled_frames(episode)
        ident = self.identity()
        if len(frames) < n:
            return self._flagged(source, episode, task, ident, [], [f"sampling at {self.p.sample_fps} fps gives {len(frames)} frames for {n} subtasks: raise sample_fps"])
        schema = answer_schema(task, self.p.vocabulary)
        text = render_prompt(self.template, task, T, frames, self.p.views, self.p.vocabulary, schema)
        sheets = Sheets(lambda: self.contact_sheets(source, episode, frames)[1])  # rendered only for a request
        events = self._gripper_events(source, episode)
        base_key = {"episode": episode.fingerprint, "frames": frames, "prompt": [self.p.prompt, self.template_sha256], "text_sha256": sha256_bytes(text.encode()),
                    "model": {k: ident[k] for k in ident if k in ("backend", "model", "checkpoint_sha256", "server")}, "sampling": ident["sampling"],
                    "structured_output": ident["structured_output"], "sheets": [self.p.tile_size, self.p.tiles_per_sheet, self.p.sheet_columns, list(self.p.views)]}
        request = ChatRequest(sheets, text, schema)
        attempts: list[dict[str, Any]] = []
        for attempt in range(2):
            parts = {**base_key, "followups": [list(f) for f in request.followups]}
            answer_text = self._ask(parts, request)
            answer, why = parse_answer(answer_text)
            if answer is None:
                errors, repairs = [why], []
            else:
                starts, entities, repairs, errors = check_answer(answer, task, T, self.p.vocabulary, events, self.p.snap_tolerance_frames)
            attempts.append({"key": cache_key(parts), "text": answer_text, "errors": errors, "repairs": repairs})
            if not errors:
                rec = AnnotationRecord(ep, task.task, T, build_subtasks(starts, T, task, entities), ident,
                                       raw_response={"frames": frames, "attempts": attempts}, repairs=repairs)
                rec.validation = {"ok": True, "errors": [], "flagged": False, "attempts": attempt + 1}
                validate_record(rec, task)
                return rec
            if attempt == 0:
                correction = ("Your answer is invalid: " + "; ".join(errors) + ". Answer again with JSON only, one item per subtask "
                              f"(indices 0 to {n - 1}, in order), matching the schema.")
                request = ChatRequest(sheets, text, schema, followups=[(answer_text, correction)])
        return self._flagged(source, episode, task, ident, attempts, attempts[-1]["errors"], frames)

    def _flagged(self, source, episode, task, ident, attempts, errors, frames=None) -> AnnotationRecord:
        starts, how = self._fallback_starts(source, episode, task)
        rec = AnnotationRecord(episode.episode_index, task.task, episode.length, build_subtasks(starts, episode.length, task), ident,
                               raw_response={"frames": frames or self.sampled_frames(episode), "attempts": attempts},
                               repairs=[f"flagged: fallback boundaries from {how} with the manifest's entities"])
        rec.validation = {"ok": False, "errors": list(errors), "flagged": True, "reason": errors[0] if errors else "", "attempts": len(attempts), "fallback": how}
        validate_record(rec, task)
        log.warning("episode %d flagged for review: %s", episode.episode_index, rec.validation["reason"], extra={"stage": "annotate", "episode": episode.episode_index})
        return rec
