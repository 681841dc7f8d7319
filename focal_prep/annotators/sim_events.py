"""``sim-events``: subtask boundaries from what the simulator knows, for datasets whose states
can be replayed (robosuite demos, LIBERO, RoboCasa: the ``replay`` readers' layouts).

Per frame the recorded MuJoCo state is set and forwarded (no rendering); from its contacts,
body poses and joint positions come per-frame *relations*, and their onsets are *events*
(rules in docs/annotations.md, "sim-events"):

* ``grasp(x)``: both fingers touch x's geoms and x is lifted (touches nothing but the gripper
  and has risen ``lift_height_m`` since the fingers closed on it; an articulated or fixed x,
  which cannot be lifted, counts from the first two-finger touch);
  ``release(x)``: the first frame after a grasp where fewer than two fingers touch x;
* ``on(a, b)``: a touches b, and a's centre and bottom are above b's; ``in(a, b)``: a touches
  b, a's centre lies inside b's bounding box and a's box is the smaller;
* ``open(x)`` / ``close(x)``: x's articulation joint moves past ``open_fraction`` of its range
  away from its model (closed) position / back within ``close_fraction`` of it;
* ``approach(x)``: the first frame of the last stretch before the gripper's next event with x
  during which the gripper-to-x distance does not grow (the gripper heading for x).

A relation must hold (or stop holding) ``min_frames`` frames to count. A task manifest subtask
may say which event starts it (``starts_when: grasp(red_cube)``; the first occurrence after
the previous subtask's start). Without one, subtask i starts at the first grasp / release
(movable entities) or open / close (articulated entities) of subtask i-1's entities after
i-1's start, and when that event leaves the hand free (anything but a grasp), at the onset of
the gripper's approach to subtask i's first entity. LIBERO's BDDL goal predicates are the same
relations: ``(On a b)`` -> on(a, b), ``(In a b)`` -> in(a, b), ``(Open x)`` -> open(x),
``(Close x)`` -> close(x) (``BDDL_EVENTS``). A subtask whose event never happens is flagged
for review and its start spread evenly, as the gripper-events heuristic does.

The pure part (``relations``, ``derive_events``, ``subtask_starts``) works on ``SceneFacts``
arrays; ``replay_facts`` fills them with MuJoCo. The states are read with the replay
readers; index pairing is checked against the raw actions whenever both sides have them.
"""

from __future__ import annotations

import hashlib
import importlib.util
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from ..config import SimEventsAnnotatorParams, TaskSpec, parse_event
from ..errors import ConfigError, DataError
from ..sources import DatasetSource, EpisodeInfo
from .base import AnnotationRecord, build_subtasks, validate_record

BDDL_EVENTS = {"on": "on", "in": "in", "open": "open", "close": "close"}  # BDDL goal predicate -> event kind
_KIND_ORDER = {"release": 0, "open": 1, "close": 2, "on": 3, "in": 4, "grasp": 5, "approach": 6}


@dataclass(frozen=True, order=True)
class Event:
    frame: int
    kind: str
    args: tuple[str, ...]

    def __str__(self) -> str:
        return f"{self.kind}({', '.join(self.args)})"

    def as_dict(self) -> dict[str, Any]:
        return {"frame": self.frame, "event": str(self)}


def bddl_event(predicate: str, args: Sequence[str]) -> str:
    """A BDDL goal predicate as a ``starts_when`` event: ``("On", ["a", "b"])`` -> ``"on(a, b)"``."""
    kind = BDDL_EVENTS.get(predicate.lower())
    if kind is None:
        raise ValueError(f"no sim-events rule for BDDL predicate {predicate!r} (known: {', '.join(sorted(BDDL_EVENTS))})")
    return f"{kind}({', '.join(args)})"


# ----------------------------------------------------------------------------- facts (arrays)


@dataclass
class SceneFacts:
    """What the simulator says about one episode, frame by frame (T frames, E entities)."""

    entities: list[str]
    finger_touch: np.ndarray  # bool [T, E, 2]: finger k touches entity e
    contact: np.ndarray  # bool [T, E, E]: entities touch (symmetric)
    supported: np.ndarray  # bool [T, E]: e touches something that is neither e nor the gripper
    lo: np.ndarray  # float [T, E, 3]: world bounding box of e's geoms
    hi: np.ndarray
    openness: np.ndarray  # float [T, E]: articulation opening in [0, 1] (NaN: e has no limited hinge/slide joint)
    movable: np.ndarray  # bool [E]: e has a free joint (can be lifted)
    gripper: np.ndarray  # float [T, 3]: midpoint of the fingers

    @property
    def length(self) -> int:
        return int(self.finger_touch.shape[0])

    @property
    def center(self) -> np.ndarray:
        return (self.lo + self.hi) / 2

    def index(self, entity: str) -> int:
        return self.entities.index(entity)


# ----------------------------------------------------------------------------- rules (pure)


def debounce(x: np.ndarray, n: int) -> np.ndarray:
    """Gaps shorter than ``n`` frames inside a run are filled, then runs shorter than ``n`` dropped."""
    x = np.asarray(x, bool).copy()
    if n <= 1 or x.size == 0:
        return x
    for value in (False, True):  # fill short False gaps, then drop short True runs
        t = 0
        while t < len(x):
            if x[t] != value:
                t += 1
                continue
            u = t
            while u < len(x) and x[u] == value:
                u += 1
            inner = t > 0 and u < len(x) if value is False else True
            if u - t < n and inner:
                x[t:u] = not value
            t = u
    return x


def runs(x: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of every run of True."""
    d = np.diff(np.concatenate([[0], np.asarray(x, np.int8), [0]]))
    return list(zip(np.nonzero(d == 1)[0].tolist(), np.nonzero(d == -1)[0].tolist()))


def onsets(x: np.ndarray) -> list[int]:
    """Frames where a relation starts to hold (never frame 0: what holds there is the initial state)."""
    return [a for a, _ in runs(x) if a > 0]


def relations(f: SceneFacts, p: SimEventsAnnotatorParams) -> dict[str, np.ndarray]:
    """Per-frame truth of every relation, keyed like events (``"on(a, b)"``), debounced."""
    n = p.min_frames
    c = f.center
    volume = np.prod(f.hi - f.lo, axis=2)  # [T, E]
    out: dict[str, np.ndarray] = {}
    for i, a in enumerate(f.entities):
        out[f"touch2({a})"] = debounce(f.finger_touch[:, i, 0] & f.finger_touch[:, i, 1], n)
        if not np.isnan(f.openness[:, i]).all():
            out[f"open({a})"] = debounce(f.openness[:, i] >= p.open_fraction, n)
            out[f"close({a})"] = debounce(f.openness[:, i] <= p.close_fraction, n)
        for j, b in enumerate(f.entities):
            if i == j:
                continue
            touch = f.contact[:, i, j]
            above = (c[:, i, 2] > c[:, j, 2]) & (f.lo[:, i, 2] > f.lo[:, j, 2])
            out[f"on({a}, {b})"] = debounce(touch & above, n)
            inside = np.all((c[:, i] >= f.lo[:, j]) & (c[:, i] <= f.hi[:, j]), axis=1) & (volume[:, i] < volume[:, j])
            out[f"in({a}, {b})"] = debounce(touch & inside, n)
    return out


def derive_events(f: SceneFacts, p: SimEventsAnnotatorParams) -> list[Event]:
    """Every grasp, release, on, in, open and close event of the episode, in frame order."""
    rel = relations(f, p)
    events: list[Event] = []
    bottom = f.lo[:, :, 2]
    for i, a in enumerate(f.entities):
        for s, e in runs(rel[f"touch2({a})"]):
            if f.movable[i]:  # lifted: off every support and risen since the fingers closed on it
                up = np.nonzero(~f.supported[s:e, i] & (bottom[s:e, i] >= bottom[s, i] + p.lift_height_m))[0]
                if up.size == 0:
                    continue  # touched or pushed, never carried: no grasp
                events.append(Event(s + int(up[0]), "grasp", (a,)))
            else:
                events.append(Event(s, "grasp", (a,)))
            if e < f.length:
                events.append(Event(e, "release", (a,)))
    for key, x in rel.items():
        if key.startswith("touch2("):
            continue
        kind, args = parse_event(key)
        events += [Event(t, kind, args) for t in onsets(x)]
    return sorted(events, key=lambda ev: (ev.frame, _KIND_ORDER[ev.kind], ev.args))


def approach_onset(f: SceneFacts, entity: str, lo: int, hi: int, tolerance: float) -> int:
    """The first frame of the stretch ending at ``hi`` (and not before ``lo``) over which the
    gripper-to-entity distance never grows by more than ``tolerance`` from one frame to the next."""
    d = np.linalg.norm(f.gripper - f.center[:, f.index(entity)], axis=1)
    t = hi
    while t > lo and d[t - 1] >= d[t] - tolerance:
        t -= 1
    return t


@dataclass
class Boundary:
    subtask: int
    frame: int | None
    rule: str


def _involves(ev: Event, entity: str) -> bool:
    return entity in ev.args


def subtask_starts(task: TaskSpec, events: list[Event], f: SceneFacts, p: SimEventsAnnotatorParams) -> list[Boundary]:
    """Where each subtask starts (module docstring): ``frame`` None where its event never happened."""
    out = [Boundary(0, 0, "first subtask")]
    cursor = 0
    for i in range(1, len(task.subtasks)):
        spec, prev = task.subtasks[i], task.subtasks[i - 1]
        frame, rule = None, ""
        if spec.starts_when is not None:
            kind, args = parse_event(spec.starts_when)
            rule = f"starts_when {spec.starts_when}"
            if kind == "approach":
                nxt = next((ev for ev in events if ev.frame > cursor and _involves(ev, args[0])), None)
                if nxt is not None:
                    frame = approach_onset(f, args[0], cursor + 1, nxt.frame, p.approach_tolerance_m)
            else:
                frame = next((ev.frame for ev in events if ev.frame > cursor and ev.kind == kind and ev.args == args), None)
        else:
            ending = next((ev for ev in events if ev.frame > cursor and ev.args[0] in prev.entities
                           and ((ev.kind in ("grasp", "release") and f.movable[f.index(ev.args[0])])
                                or (ev.kind in ("open", "close") and not f.movable[f.index(ev.args[0])]))), None)
            if ending is not None:
                frame, rule = ending.frame, f"{ending}"
                if ending.kind != "grasp":  # the hand is free: subtask i starts when the gripper heads for its object
                    target = spec.entities[0]
                    nxt = next((ev for ev in events if ev.frame > frame and _involves(ev, target) and ev.kind in ("grasp", "open", "close")), None)
                    if nxt is not None:
                        frame = approach_onset(f, target, frame, nxt.frame, p.approach_tolerance_m)
                        rule += f", then approach({target}) from {nxt}"
            else:
                rule = f"no grasp/release/open/close of {prev.entities} after frame {cursor}"
        out.append(Boundary(i, frame, rule))
        if frame is not None:
            cursor = frame
    return out


def fill_missing(boundaries: list[Boundary], length: int) -> tuple[list[int], list[str]]:
    """Starts with the missing ones spread evenly between their known neighbours, and what was filled."""
    starts: list[int | None] = [b.frame for b in boundaries]
    repairs = []
    i = 0
    while i < len(starts):
        if starts[i] is not None:
            i += 1
            continue
        j = i
        while j < len(starts) and starts[j] is None:
            j += 1
        lo = starts[i - 1]
        hi = starts[j] if j < len(starts) else length
        fill = np.linspace(lo, hi, j - i + 2)[1:-1].round().astype(int).tolist()
        for k, v in zip(range(i, j), fill):
            starts[k] = int(v)
            repairs.append(f"subtask {k}: {boundaries[k].rule}: start spread evenly to frame {v}")
        i = j
    out = [int(s) for s in starts]  # type: ignore[arg-type]
    for k in range(1, len(out)):  # keep starts strictly increasing
        if out[k] <= out[k - 1]:
            out[k] = out[k - 1] + 1
            repairs.append(f"moved boundary {k} to frame {out[k]} to keep starts increasing")
    return out, repairs


# ----------------------------------------------------------------------------- MuJoCo


@dataclass
class SceneIndex:
    """Per compiled model: which geoms belong to which entity, finger or the gripper."""

    entities: list[str]
    geom_entity: np.ndarray  # int [ngeom]: entity index, -1 none
    geom_finger: np.ndarray  # int [ngeom]: finger 0/1, -1 none
    geom_gripper: np.ndarray  # bool [ngeom]
    entity_geoms: list[np.ndarray]  # per entity: its collision geoms (all its geoms when it has none)
    finger_bodies: np.ndarray  # body ids of the fingers
    joints: list[list[tuple[int, float, float]]]  # per entity: (qpos address, closed position, farthest range distance)
    movable: np.ndarray  # bool [E]: the entity has a free joint


def _subtree_labels(model, own: np.ndarray) -> np.ndarray:
    label = own.copy()
    for b in range(1, model.nbody):  # parents come before children
        if label[b] < 0:
            label[b] = label[int(model.body_parentid[b])]
    return label


def scene_index(model, entities: dict[str, list[str]], fingers: list[list[str]], gripper: list[str], *, file: str, episode: int | None) -> SceneIndex:
    import mujoco

    from ..masks.replay import body_entity

    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or "" for b in range(model.nbody)]
    ent_label, counts = body_entity(model, entities)
    empty = [e for e, n in counts.items() if n == 0]
    if empty:
        raise DataError(f"entity {empty[0]!r}: no body name starts with {entities[empty[0]]}", file=file, episode=episode, field=f"entities.{empty[0]}")
    body_ent = ent_label - 1
    own_finger = np.full(model.nbody, -1)
    for k, subs in enumerate(fingers):
        for b, n in enumerate(names):
            if any(s in n for s in subs):
                own_finger[b] = k
    body_finger = _subtree_labels(model, own_finger)
    for k, subs in enumerate(fingers):
        if not (body_finger == k).any():
            raise DataError(f"no body name contains any of {subs} (finger {k}; set stages.annotate.fingers)", file=file, episode=episode, field="fingers")
    own_grip = np.array([0 if any(s in n for s in gripper) else -1 for n in names])
    body_grip = _subtree_labels(model, own_grip) == 0
    gb = model.geom_bodyid
    collide = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    geom_entity = body_ent[gb]
    entity_geoms = []
    for i in range(len(entities)):
        mine = np.nonzero(geom_entity == i)[0]
        col = mine[collide[mine]]
        entity_geoms.append(col if col.size else mine)
    joints: list[list[tuple[int, float, float]]] = [[] for _ in entities]
    movable = np.zeros(len(entities), bool)
    for j in range(model.njnt):
        e = body_ent[int(model.jnt_bodyid[j])]
        if e < 0:
            continue
        jt = int(model.jnt_type[j])
        if jt == int(mujoco.mjtJoint.mjJNT_FREE):
            movable[e] = True
        elif jt in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)) and model.jnt_limited[j]:
            adr = int(model.jnt_qposadr[j])
            q0 = float(model.qpos0[adr])
            lo, hi = (float(v) for v in model.jnt_range[j])
            span = max(abs(lo - q0), abs(hi - q0))
            if span > 0:
                joints[e].append((adr, q0, span))
    finger_bodies = np.nonzero(own_finger >= 0)[0]
    return SceneIndex(list(entities), geom_entity, body_finger[gb], body_grip[gb], entity_geoms, finger_bodies, joints, movable)


def replay_facts(model, states: np.ndarray, idx: SceneIndex, *, file: str, episode: int) -> SceneFacts:
    """Set each recorded state (robosuite's flattened ``[time, qpos, qvel]``), forward, and read
    contacts, bounding boxes, joint openings and the gripper position."""
    import mujoco

    T, E = len(states), len(idx.entities)
    d = mujoco.MjData(model)
    nq, nv = model.nq, model.nv
    if states.shape[1] != 1 + nq + nv:
        raise DataError(f"state vectors have {states.shape[1]} values, the model needs 1 + nq + nv = {1 + nq + nv}", file=file, episode=episode, field="states")
    touch = np.zeros((T, E, 2), bool)
    contact = np.zeros((T, E, E), bool)
    supported = np.zeros((T, E), bool)
    lo = np.zeros((T, E, 3))
    hi = np.zeros((T, E, 3))
    openness = np.full((T, E), np.nan)
    grip = np.zeros((T, 3))
    aabb = model.geom_aabb.reshape(-1, 6)
    for t, s in enumerate(states):
        d.time = s[0]
        d.qpos[:] = s[1 : 1 + nq]
        d.qvel[:] = s[1 + nq :]
        try:
            mujoco.mj_forward(model, d)
        except ValueError as e:
            raise DataError(f"cannot set state: {e}", file=file, episode=episode, frame=t, field="states") from None
        if d.ncon:
            g = d.contact.geom[: d.ncon]
            ea, eb = idx.geom_entity[g[:, 0]], idx.geom_entity[g[:, 1]]
            fa, fb = idx.geom_finger[g[:, 0]], idx.geom_finger[g[:, 1]]
            ga, gb = idx.geom_gripper[g[:, 0]], idx.geom_gripper[g[:, 1]]
            for x, y, fy, gy in ((ea, eb, fb, gb), (eb, ea, fa, ga)):
                for k in range(len(x)):
                    if x[k] < 0:
                        continue
                    if fy[k] >= 0:
                        touch[t, x[k], fy[k]] = True
                    if y[k] >= 0 and y[k] != x[k]:
                        contact[t, x[k], y[k]] = True
                    if y[k] != x[k] and not gy[k]:
                        supported[t, x[k]] = True
        R = d.geom_xmat.reshape(-1, 3, 3)
        for i, geoms in enumerate(idx.entity_geoms):
            c = d.geom_xpos[geoms] + np.einsum("gij,gj->gi", R[geoms], aabb[geoms, :3])
            h = np.einsum("gij,gj->gi", np.abs(R[geoms]), aabb[geoms, 3:])
            lo[t, i], hi[t, i] = (c - h).min(axis=0), (c + h).max(axis=0)
            if idx.joints[i]:
                openness[t, i] = max(min(1.0, abs(d.qpos[adr] - q0) / span) for adr, q0, span in idx.joints[i])
        grip[t] = d.xpos[idx.finger_bodies].mean(axis=0)
    return SceneFacts(list(idx.entities), touch, contact, supported, lo, hi, openness, idx.movable.copy(), grip)


# ----------------------------------------------------------------------------- the annotator

INHERITED = ("format", "path", "entities", "asset_paths", "episode_map")


def resolve_params(params: SimEventsAnnotatorParams, config: Any) -> SimEventsAnnotatorParams:
    """Raw-state fields left unset come from a ``replay`` mask source's config."""
    masks = getattr(getattr(config, "stages", None), "masks", None)
    update: dict[str, Any] = {}
    if masks is not None and getattr(masks, "source", None) == "replay":
        for k in INHERITED:
            if getattr(params, k) is None:
                update[k] = getattr(masks, k)
        if "offset" not in params.model_fields_set:
            update["offset"] = masks.alignment.offset
        if "actions_key" not in params.model_fields_set:
            update["actions_key"] = masks.actions_key
    p = params.model_copy(update=update)
    missing = [k for k in ("format", "path", "entities") if getattr(p, k) is None]
    if missing:
        raise ConfigError(f"stages.annotate.{missing[0]}: annotator 'sim-events' needs the recorded states' {', '.join(missing)} "
                          "(set them, or use a `replay` mask source, whose settings it then shares)")
    return p.model_copy(update={"asset_paths": p.asset_paths or [], "episode_map": p.episode_map or "index"})


class SimEventsAnnotator:
    def __init__(self, params: SimEventsAnnotatorParams, config: Any) -> None:
        self.p = resolve_params(params, config)
        self.config = config
        self.path = config.path(self.p.path)
        base = config.source_path.parent if getattr(config, "source_path", None) is not None else None
        from ..masks.replay import resolve_search_folder

        self.folders = [resolve_search_folder(e, base) for e in self.p.asset_paths]
        self._reader = None
        self._models: dict[str, tuple[Any, SceneIndex]] = {}
        self._raw_actions: dict[str, np.ndarray | None] | None = None

    @classmethod
    def from_params(cls, params: SimEventsAnnotatorParams, config: Any) -> "SimEventsAnnotator":
        return cls(params, config)

    # -- fingerprints
    def identity(self) -> dict[str, Any]:
        from importlib import metadata

        return {"kind": "sim-events", "model": None, "prompt_version": None, "params": self.p.own_params(),
                "mujoco": metadata.version("mujoco") if importlib.util.find_spec("mujoco") else None}

    def episode_inputs(self, episode: EpisodeInfo, task: TaskSpec) -> dict[str, Any]:
        """The recorded states it reads: the raw episode's own bytes in index mode; in actions
        mode any raw episode may be the match, so the whole file."""
        if self.p.episode_map == "actions":
            from ..hashing import sha256_file

            return {"raw_file_sha256": sha256_file(self.path) if self.path.is_file() else "missing"}
        key = self._index_key(episode)
        return {"raw": key, "raw_sha256": hashlib.sha256(self.reader().content_digest(key)).hexdigest()}

    # -- plan time
    def reader(self):
        if self._reader is None:
            from ..masks.replay_readers import open_reader

            self._reader = open_reader(self.p.format, self.path)
        return self._reader

    def check(self, episodes: list[EpisodeInfo]) -> None:
        """The raw file opens, holds a raw episode per dataset episode (index mode) with enough
        states, and its first model compiles with the entities and fingers."""
        reader = self.reader()
        if self.p.episode_map == "index":
            for ep in episodes:
                key = self._index_key(ep)
                n = reader.length(key)
                if self.p.offset < 0 or ep.length + self.p.offset > n:
                    raise DataError(f"{n} recorded states ({key}) for {ep.length} frames with offset {self.p.offset}: frames without a state",
                                    file=str(self.path), episode=ep.episode_index, field="states")
        keys = reader.keys()
        if keys:
            self.model_for(reader.read(keys[0]), episodes[0].episode_index if episodes else None)

    def _index_key(self, episode: EpisodeInfo) -> str:
        keys = self.reader().keys()
        i = episode.episode_index
        if self.p.format == "robocasa-extras":
            key = f"episode_{i:06d}"
            if key not in keys:
                raise DataError(f"no raw episode for dataset episode {i}", file=str(self.path / "extras" / key), episode=i)
            return key
        if i >= len(keys):
            raise DataError(f"no raw episode for dataset episode {i}: the file has {len(keys)}", file=str(self.path), episode=i)
        return keys[i]

    def model_for(self, raw, episode: int | None):
        h = hashlib.sha256(raw.model_xml.encode()).hexdigest()
        if h not in self._models:
            from ..masks.replay import compile_model, remap_assets

            model = compile_model(remap_assets(raw.model_xml, self.folders, file=raw.file, episode=episode), file=raw.file, episode=episode)
            self._models[h] = (model, scene_index(model, self.p.entities, self.p.fingers, self.p.gripper, file=raw.file, episode=episode))
        return self._models[h]

    # -- pairing: never a silently wrong raw demo
    def _raw_actions_all(self) -> dict[str, np.ndarray | None]:
        if self._raw_actions is None:
            reader = self.reader()
            self._raw_actions = {k: reader.actions(k) for k in reader.keys()}
        return self._raw_actions

    def raw_key(self, source: DatasetSource, episode: EpisodeInfo) -> tuple[str, dict[str, Any]]:
        """The raw episode of a dataset episode and how it was paired. Index pairing is checked
        against the actions whenever the raw file and the dataset both have them; a mismatch is
        refused with the raw episode the actions point to."""
        from ..masks.replay_match import action_distance, match_one

        ep = episode.episode_index
        try:
            acts = source.column(episode, self.p.actions_key)
        except (KeyError, DataError):
            acts = None
        raw_acts = self._raw_actions_all()
        if self.p.episode_map == "actions":
            if acts is None:
                raise DataError(f"episode_map 'actions' needs the dataset's {self.p.actions_key!r} column", episode=ep, field="stages.annotate.actions_key")
            usable = {k: a for k, a in raw_acts.items() if a is not None}
            if not usable:
                raise DataError("episode_map 'actions' needs actions in the raw file; it has none", file=str(self.path), field="actions")
            m = match_one(ep, acts, usable, self.p.match_threshold)
            if m.raw is None:
                raise DataError(f"no raw episode matches by actions ({m.how}, distance {m.distance:.3g}, candidates {m.candidates})", file=str(self.path), episode=ep, field="actions")
            return m.raw, {"by": "actions", **m.as_dict()}
        key = self._index_key(episode)
        a = raw_acts.get(key)
        if acts is None or a is None:
            return key, {"by": "index", "checked": False}
        seg = a[self.p.offset : self.p.offset + len(acts)]  # the raw actions of the frames the dataset holds
        dist = action_distance(acts, seg) if len(seg) == len(acts) else float("inf")
        if not dist <= self.p.match_threshold:
            usable = {k: v for k, v in raw_acts.items() if v is not None}
            m = match_one(ep, acts, usable, self.p.match_threshold)
            hint = f"its actions match raw episode {m.raw!r} ({m.how})" if m.raw else f"no raw episode's actions match it ({m.how})"
            raise DataError(f"paired by index with raw episode {key!r}, whose actions differ (mean |diff| {dist:.3g} > match_threshold "
                            f"{self.p.match_threshold}); {hint}: set stages.annotate.episode_map: actions", file=str(self.path), episode=ep, field="episode_map")
        return key, {"by": "index", "checked": True, "action_distance": dist}

    # -- annotation
    def facts(self, source: DatasetSource, episode: EpisodeInfo) -> tuple[SceneFacts, dict[str, Any]]:
        ep = episode.episode_index
        key, pairing = self.raw_key(source, episode)
        raw = self.reader().read(key)
        model, idx = self.model_for(raw, ep)
        off, T = self.p.offset, episode.length
        if off < 0 or T + off > len(raw.states):
            raise DataError(f"{len(raw.states)} recorded states ({key}) for {T} frames with offset {off}: frames without a state", file=raw.file, episode=ep, field="states")
        task_entities = list(self.p.entities)
        facts = replay_facts(model, raw.states[off : off + T], idx, file=raw.file, episode=ep)
        return facts, {"raw": key, "pairing": pairing, "entities": task_entities}

    def annotate(self, source: DatasetSource, episode: EpisodeInfo, task: TaskSpec) -> AnnotationRecord:
        ep, T = episode.episode_index, episode.length
        unknown = [e for e in task.entities if e not in (self.p.entities or {})]
        if unknown:
            raise ConfigError(f"stages.annotate.entities has no body prefixes for entity {unknown[0]!r} (the task manifest names it)")
        facts, info = self.facts(source, episode)
        events = derive_events(facts, self.p)
        bounds = subtask_starts(task, events, facts, self.p)
        starts, repairs = fill_missing(bounds, T)
        missing = [b for b in bounds if b.frame is None]
        rec = AnnotationRecord(
            ep, task.task, T, build_subtasks(starts, T, task), self.identity(),
            raw_response={**info, "events": [e.as_dict() for e in events],
                          "boundaries": [{"subtask": b.subtask, "frame": b.frame, "rule": b.rule} for b in bounds]},
            repairs=repairs,
        )
        rec.validation = {"ok": True, "errors": []}
        if missing:
            rec.validation |= {"flagged": True, "reason": "; ".join(f"subtask {b.subtask} ({task.subtasks[b.subtask].description!r}): {b.rule}" for b in missing)}
        validate_record(rec, task)
        return rec
