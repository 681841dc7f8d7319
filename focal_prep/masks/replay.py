"""``replay`` mask source: recorded simulator states + MJCF model -> MuJoCo element
segmentation -> entity masks, for datasets whose published copies hold only images (LIBERO,
RoboCasa).

Per episode: read the raw episode (``replay_readers``), remap the asset paths of its model XML
to the configured search folders, compile it with plain ``mujoco``, and for every frame set the
state (robosuite's flattened ``[time, qpos, qvel]``), ``mj_forward`` and render each configured
camera at the dataset's image size with segmentation. Geom ids map to bodies, bodies to
entities through a uint8 lookup table (an entity is every body whose name starts with one of
its prefixes, with that body's whole subtree, so a drawer or a door inside a fixture is one
entity; the deepest matching body wins). The render is brought to the dataset's orientation as
the ``sim`` source does. Before any mask is kept, the RGB of one view is re-rendered and
compared with the dataset's frames (``replay_match.frame_alignment``); a shifted or
mismatched episode is refused.

Needs the ``replay`` extra (h5py, mujoco) and a GL backend for offscreen rendering
(``MUJOCO_GL=osmesa`` or ``egl``).
"""

from __future__ import annotations

import hashlib
import importlib.util
import logging
import os
import xml.etree.ElementTree as ET
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from ..errors import ConfigError, DataError
from ..sources import DatasetSource, EpisodeInfo
from .replay_entities import EntityResolutionError, SceneNames, default_rule, resolve
from .replay_match import AlignmentReport, frame_alignment, sample_frames, structure, structure_distance
from .replay_pairing import dataset_pairings, pairing_of
from .replay_readers import RawEpisode, RawEpisodeReader, shared_reader
from .sim import ORIENTATIONS
from .storage import EpisodeMasks

ASSET_TAGS = ("mesh", "texture", "hfield", "skin")
KINEMATICS_GAIN = 0.8  # kinematics 'auto' switches when the other setting's distance is below this fraction
log = logging.getLogger("focal_prep")


def _mujoco():
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    try:
        import mujoco
    except ImportError:
        from ..components import missing_extra_error
        from ..config import MASK_SOURCES

        raise missing_extra_error("stages.masks.source", MASK_SOURCES, "replay", ["mujoco"]) from None
    return mujoco


# ----------------------------------------------------------------------------- model


def resolve_search_folder(entry: str, base: Path | None) -> Path:
    """A configured asset folder: a path (relative to the config) or 'package:NAME/sub'."""
    if entry.startswith("package:"):
        name, _, sub = entry[len("package:"):].partition("/")
        spec = importlib.util.find_spec(name)
        if spec is None or not spec.submodule_search_locations:
            raise ConfigError(f"stages.masks.asset_paths: package {name!r} is not installed")
        return Path(list(spec.submodule_search_locations)[0]) / sub
    p = Path(entry)
    return p if p.is_absolute() or base is None else (base / p).resolve()


def find_asset(name: str, folders: list[Path]) -> Path | None:
    """An existing absolute path is kept; otherwise the longest tail of the path that exists
    under a search folder wins (an XML written on another machine keeps its layout below some
    asset root: /home/x/robosuite/models/assets/grippers/meshes/a.stl -> <folder>/grippers/meshes/a.stl)."""
    p = PurePosixPath(name.replace("\\", "/"))
    if p.is_absolute() and Path(p).is_file():
        return Path(p)
    parts = [q for q in p.parts if q not in ("/", ".")]
    for i in range(len(parts)):
        tail = Path(*parts[i:])
        for folder in folders:
            if (folder / tail).is_file():
                return folder / tail
    return None


def remap_assets(xml: str, folders: list[Path], *, file: str, episode: int | None) -> str:
    """The model XML with every asset file attribute made an absolute, existing path."""
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as e:
        raise DataError(f"model XML is not well-formed: {e}", file=file, episode=episode, field="model_file") from None
    dirs = {"mesh": "", "texture": "", "hfield": "", "skin": ""}
    for comp in root.iter("compiler"):
        asset_dir = comp.attrib.pop("assetdir", "")
        for tag, attr in (("mesh", "meshdir"), ("skin", "meshdir"), ("hfield", "meshdir"), ("texture", "texturedir")):
            dirs[tag] = comp.attrib.get(attr, asset_dir) or dirs[tag]
        comp.attrib.pop("meshdir", None)
        comp.attrib.pop("texturedir", None)
    missing: list[str] = []
    for tag in ASSET_TAGS:
        for el in root.iter(tag):
            name = el.attrib.get("file")
            if not name:
                continue
            full = name if PurePosixPath(name).is_absolute() or not dirs[tag] else str(PurePosixPath(dirs[tag]) / name)
            found = find_asset(full, folders)
            if found is None:
                missing.append(name)
            else:
                el.attrib["file"] = str(found)
    if missing:
        raise DataError(
            f"asset {missing[0]!r} not found in the search folders {[str(f) for f in folders]}"
            + (f" ({len(missing) - 1} more missing)" if len(missing) > 1 else "") + "; add its folder to stages.masks.asset_paths",
            file=file, episode=episode, field="model_file",
        )
    return ET.tostring(root, encoding="unicode")


_COMPILED: dict[str, Any] = {}  # sha256 of the remapped XML -> MjModel: compiling meshes takes seconds


def compile_model(xml: str, *, file: str, episode: int | None):
    """The compiled model (cached per process: one per distinct scene, however many episodes)."""
    mujoco = _mujoco()
    key = hashlib.sha256(xml.encode()).hexdigest()
    if key not in _COMPILED:
        try:
            model = mujoco.MjModel.from_xml_string(xml)
        except ValueError as e:
            raise DataError(f"MuJoCo rejects the model XML: {e}", file=file, episode=episode, field="model_file") from None
        if len(_COMPILED) >= 8:
            _COMPILED.pop(next(iter(_COMPILED)))
        _COMPILED[key] = model
    return _COMPILED[key]


def body_entity(model, entities: dict[str, list[str]], aliases: dict[str, str] | None = None) -> tuple[np.ndarray, dict[str, int]]:
    """Per body: entity index + 1 (0: none), and the bodies each entity won. ``entities``:
    entity -> configured prefixes (an empty list: the default rule of ``replay_entities``).
    Kept for callers of the earlier API; ``replay_entities.resolve`` is the rule itself."""
    names = list(entities)
    try:
        label, how = resolve(SceneNames.from_model(model), names, {e: p for e, p in entities.items() if p}, aliases)
    except EntityResolutionError as e:
        raise ConfigError(f"stages.masks.entities: {e}") from None
    return label, {e: len(how[e]["bodies"]) for e in names}


def entity_lut(model, labels, *, file: str | None = None, episode: int | None = None) -> np.ndarray:
    """geom id + 1 -> entity index + 1 (uint8; index 0 is "no geom"), from per-body labels
    (``replay_entities.resolve``), or from an entity -> prefixes map as ``body_entity`` takes."""
    if isinstance(labels, dict):
        labels = body_entity(model, labels)[0]
    lut = np.zeros(model.ngeom + 1, np.uint8)
    lut[1:] = np.asarray(labels)[model.geom_bodyid]
    return lut


def check_state_width(model, states: np.ndarray, *, file: str, episode: int | None) -> None:
    want = 1 + model.nq + model.nv
    if states.shape[1] != want:
        raise DataError(
            f"state vectors have {states.shape[1]} values, the model needs 1 + nq + nv = 1 + {model.nq} + {model.nv} = {want}",
            file=file, episode=episode, field="states",
        )


def camera_id(model, name: str, *, file: str, episode: int | None) -> int:
    mujoco = _mujoco()
    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if cid < 0:
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in range(model.ncam)]
        raise DataError(f"the model has no camera {name!r} (cameras: {names})", file=file, episode=episode, field=f"cameras.{name}")
    return cid


class StateRenderer:
    """Set a flattened state, forward, render segmentation (entity labels) and RGB per camera.
    Output is as MuJoCo renders it (OpenGL bottom-up), like robosuite's observations."""

    def __init__(self, model, lut: np.ndarray, sizes: dict[str, tuple[int, int]], geom_groups: list[int] = (1, 2), kinematics: str = "state") -> None:
        mujoco = _mujoco()
        self.mujoco, self.model, self.lut = mujoco, model, lut
        self.data = mujoco.MjData(model)
        h = max(s[0] for s in sizes.values())
        w = max(s[1] for s in sizes.values())
        # the offscreen buffer exactly as large as needed: reading back a 640x480 multisampled
        # buffer (MJCF's default) for a 128 px image cost 10x the read itself
        model.vis.global_.offwidth, model.vis.global_.offheight = w, h
        self.renderers = {hw: mujoco.Renderer(model, hw[0], hw[1]) for hw in set(sizes.values())}
        self.opt = mujoco.MjvOption()
        self.opt.sitegroup[:] = 0  # robosuite hides sites (shrinks them) whenever it renders segmentation
        self.opt.geomgroup[:] = 0
        for g in geom_groups:  # robosuite: collision geoms (group 0) hidden unless render_collision_mesh
            self.opt.geomgroup[g] = 1
        self.nq, self.nv = model.nq, model.nv
        self.kinematics = kinematics
        self.geom_type = int(mujoco.mjtObj.mjOBJ_GEOM)  # a plain int: numpy compares an enum object element by element

    def set_state(self, state: np.ndarray, kinematics: str | None = None) -> None:
        """Pose the model as recorded (``kinematics``: this call's setting, default the renderer's)."""
        d = self.data
        d.time = state[0]
        d.qpos[:] = state[1 : 1 + self.nq]
        d.qvel[:] = state[1 + self.nq : 1 + self.nq + self.nv]
        if (kinematics or self.kinematics) == "previous-substep":  # undo the last position integration: qpos_prev = qpos - dt * qvel (on the manifold)
            self.mujoco.mj_integratePos(self.model, d.qpos, d.qvel, -self.model.opt.timestep)
        self.mujoco.mj_forward(self.model, d)

    def labels(self, camera: str, hw: tuple[int, int]) -> np.ndarray:
        r = self.renderers[hw]
        r.enable_segmentation_rendering()
        r.update_scene(self.data, camera=camera, scene_option=self.opt)
        shadow = self.mujoco.mjtRndFlag.mjRND_SHADOW
        was = r.scene.flags[shadow]
        r.scene.flags[shadow] = 0  # flat id colours do not depend on shadows; their pass is most of the cost
        seg = r.render()
        r.scene.flags[shadow] = was
        r.disable_segmentation_rendering()
        ids = np.where(seg[..., 1] == self.geom_type, seg[..., 0], -1)
        return self.lut[ids[::-1] + 1]  # mujoco.Renderer returns top-down; back to GL order

    def rgb(self, camera: str, hw: tuple[int, int], shadows: bool = True) -> np.ndarray:
        """The colour image (``shadows=False``: without the shadow pass, most of a software
        renderer's cost; edges of objects and the robot stay where they are)."""
        r = self.renderers[hw]
        r.update_scene(self.data, camera=camera, scene_option=self.opt)
        flag = self.mujoco.mjtRndFlag.mjRND_SHADOW
        was = r.scene.flags[flag]
        if not shadows:
            r.scene.flags[flag] = 0
        img = r.render()[::-1].copy()
        r.scene.flags[flag] = was
        return img

    def close(self) -> None:
        for r in self.renderers.values():
            r.close()


# ----------------------------------------------------------------------------- source


def aliases_of(ep_meta: dict[str, Any]) -> dict[str, str]:
    """Entity -> instance name from an episode's metadata: RoboCasa's ``fixture_refs`` (the
    task's reference names, ``cab``, ``sink``, to the kitchen's fixture names)."""
    refs = ep_meta.get("fixture_refs") if isinstance(ep_meta, dict) else None
    return {str(k): str(v) for k, v in refs.items() if isinstance(v, str)} if isinstance(refs, dict) else {}


class ReplaySource:
    def __init__(self, params, config: Any) -> None:
        self.params = params
        self.config = config
        self.path = config.path(params.path)
        base = config.source_path.parent if getattr(config, "source_path", None) is not None else None
        self.folders = [resolve_search_folder(e, base) for e in params.asset_paths]
        self._reader: RawEpisodeReader | None = None
        self._models: dict[str, Any] = {}  # model XML sha256 -> MjModel
        self._scenes: dict[str, SceneNames] = {}  # model XML sha256 -> names (plan time: from the XML)
        self._xml_sha: dict[str, str] = {}  # raw key -> model XML sha256
        self._resolved: dict[tuple, tuple[np.ndarray, dict]] = {}  # (scene, entities, overrides) -> labels, how
        self._dataset = None
        self._pairings: Any = False  # not read yet (None: the dataset has no action column)
        self._tasks = None
        self.reports: dict[int, dict[str, Any]] = {}  # episode -> {"raw", "pairing", "alignment", "entities"}

    @classmethod
    def from_params(cls, params: Any, config: Any) -> "ReplaySource":
        return cls(params, config)

    # -- fingerprints
    def identity(self) -> dict[str, Any]:
        """What every episode's masks depend on. Entity prefixes are per episode (the
        episode's task decides which apply), so they are in ``episode_inputs``."""
        from importlib import metadata

        p = self.params.own_params()  # without `source` and the masks stage's shared fields
        p.pop("entities", None)
        return {"kind": "replay", "params": p, "mujoco": metadata.version("mujoco") if importlib.util.find_spec("mujoco") else None}

    def episode_inputs(self, episode: EpisodeInfo, task: Any = None) -> dict[str, Any]:
        """The raw episode this one replays (by index or by actions) and its content: an edit
        of one raw episode invalidates the dataset episode that replays it, no other."""
        pairing = self.pairing(episode)
        out: dict[str, Any] = {"pairing": pairing.as_dict()}
        entities = list(task.entities) if task is not None else self._task_entities(episode) or []
        out["entity_prefixes"] = {e: self.params.entities.get(e, "default") for e in sorted(entities)}
        if pairing.raw is not None:
            out["raw_sha256"] = hashlib.sha256(self.reader().content_digest(pairing.raw)).hexdigest()
            out["aliases"] = {e: a for e, a in aliases_of(self.reader().ep_meta(pairing.raw)).items() if e in entities}
        return out

    # -- plan time
    def reader(self) -> RawEpisodeReader:
        if self._reader is None:
            self._reader = shared_reader(self.params.format, self.path)
        return self._reader

    def dataset(self):
        if self._dataset is None:
            from ..sources import source_for

            self._dataset = source_for(self.config)
        return self._dataset

    def pairing(self, episode: int | EpisodeInfo, source: DatasetSource | None = None) -> Pairing:
        """The raw episode a dataset episode replays (``replay_pairing``; decided once per
        process for the whole dataset)."""
        src = source if source is not None else self.dataset()
        own = getattr(episode, "data_file", None)
        index = getattr(episode, "episode_index", episode)
        if self._pairings is False:
            self._pairings = dataset_pairings(self.params, self.reader(), src, own)
        return pairing_of(self.params, self.reader(), src, index, self._pairings)

    def _task_entities(self, episode: EpisodeInfo) -> list[str] | None:
        if self.config.tasks is None:
            return []
        if self._tasks is None:
            from ..stages.common import TaskLookup

            self._tasks = TaskLookup(self.config)
        try:
            return self._tasks.entities(episode)
        except DataError:
            return None  # the unit fails with the named error

    def check(self, episodes: list[EpisodeInfo]) -> None:
        """Before any unit: the raw data opens; every episode has a raw episode long enough for
        the offset (index mode); the action column exists (actions mode); and per distinct
        scene, from its model XML (nothing compiled): the cameras exist, the assets are found,
        and every entity of every task replayed in it resolves to bodies. The first scene is
        compiled too (MuJoCo accepts it, the state width)."""
        p = self.params
        if p.format == "robocasa-extras" and p.episode_map == "actions":
            raise ConfigError("stages.masks.episode_map: 'actions' needs raw actions, and robocasa-extras keeps none (its episodes are "
                              "named by the dataset's episode index): use episode_map: index")
        reader = self.reader()
        if p.episode_map == "actions" and p.actions_key not in self.dataset().features:
            raise ConfigError(f"stages.masks.actions_key: the dataset has no column {p.actions_key!r} to match episodes by "
                              f"(its features: {sorted(self.dataset().features)})")
        pairing = {e.episode_index: self.pairing(e.episode_index) for e in episodes}
        missing = [pr for pr in pairing.values() if pr.actions == "no raw episode"]
        if missing:  # too few raw episodes for the dataset: nothing to exclude one by one
            raise DataError(missing[0].error or "no raw episode", file=str(self.path), episode=missing[0].episode)
        refused = [pr for pr in pairing.values() if pr.error]
        if refused:
            log.warning("replay: %d of %d episodes will be refused; first: episode %d: %s", len(refused), len(pairing), refused[0].episode, refused[0].error)
        off = p.alignment.offset
        first = True
        for ep in episodes:
            pr = pairing[ep.episode_index]
            if pr.raw is None:
                continue
            if p.episode_map == "index":
                n = reader.length(pr.raw)
                if off < 0 or ep.length + off > n:
                    raise DataError(f"{n} recorded states for {ep.length} frames with offset {off}: frames without a state",
                                    file=reader.file_of(pr.raw), episode=ep.episode_index, field="states")
            if first:  # one scene compiled (the XML checks below do not see what only MuJoCo checks)
                raw = reader.read(pr.raw)
                check_state_width(self.model_for(raw, ep.episode_index), raw.states, file=raw.file, episode=ep.episode_index)
                first = False
            sha = self._scene_sha(pr.raw)
            scene = self._scene_from_xml(pr.raw, sha, ep.episode_index)
            for cam in p.cameras.values():
                if cam not in scene.cameras:
                    raise DataError(f"the model has no camera {cam!r} (cameras: {list(scene.cameras)})", file=reader.file_of(pr.raw),
                                    episode=ep.episode_index, field=f"cameras.{cam}")
            entities = self._task_entities(ep)
            if entities:
                self.resolve(scene, sha, entities, pr.raw, ep, aliases_of(reader.ep_meta(pr.raw)))

    def _scene_sha(self, key: str) -> str:
        if key not in self._xml_sha:
            self._xml_sha[key] = hashlib.sha256(self.reader().model_xml(key).encode()).hexdigest()
        return self._xml_sha[key]

    def _scene_from_xml(self, key: str, sha: str, episode: int) -> SceneNames:
        if sha not in self._scenes:
            xml = self.reader().model_xml(key)
            remap_assets(xml, self.folders, file=self.reader().file_of(key), episode=episode)  # every asset is found
            try:
                self._scenes[sha] = SceneNames.from_xml(xml)
            except ET.ParseError as e:
                raise DataError(f"model XML is not well-formed: {e}", file=self.reader().file_of(key), episode=episode, field="model_file") from None
        return self._scenes[sha]

    def resolve(self, scene: SceneNames, sha: str, entities: list[str], key: str, ep: EpisodeInfo, aliases: dict[str, str]) -> tuple[np.ndarray, dict]:
        """Per-body entity labels of one scene for one task's entities (cached per scene,
        entity set and aliases: one resolution per distinct scene, however many episodes)."""
        overrides = {e: self.params.entities[e] for e in entities if e in self.params.entities}
        aliases = {e: a for e, a in aliases.items() if e in entities}
        ck = (sha, tuple(entities), tuple(sorted((e, tuple(v)) for e, v in overrides.items())), tuple(sorted(aliases.items())))
        if ck not in self._resolved:
            if len(entities) > 255:
                raise ConfigError("stages.masks: at most 255 entities per task")
            try:
                self._resolved[ck] = resolve(scene, entities, overrides, aliases)
            except EntityResolutionError as e:
                hint = "" if e.entity in self.params.entities else f" (rule: {default_rule(e.entity, aliases.get(e.entity))}); map it with stages.masks.entities.{e.entity}: [<body-name prefix>]"
                raise DataError(f"task {ep.task!r}: {e} in the scene of raw episode {key}{hint}", file=self.reader().file_of(key),
                                episode=ep.episode_index, field=f"entities.{e.entity}") from None
        return self._resolved[ck]

    def model_for(self, raw: RawEpisode, episode: int | None):
        """The compiled MjModel, once per distinct XML."""
        h = hashlib.sha256(raw.model_xml.encode()).hexdigest()
        if h not in self._models:
            xml = remap_assets(raw.model_xml, self.folders, file=raw.file, episode=episode)
            self._models[h] = compile_model(xml, file=raw.file, episode=episode)
        return self._models[h]

    # -- masks
    def episode_masks(self, source: DatasetSource, episode: EpisodeInfo, views: list[str], entities: list[str], task: Any = None) -> EpisodeMasks:
        ep, p = episode.episode_index, self.params
        pairing = self.pairing(episode, source)
        report: dict[str, Any] = {"pairing": pairing.as_dict()}
        self.reports[ep] = report
        if pairing.raw is None:
            raise DataError(pairing.error or "no raw episode", file=str(self.path), episode=ep, field="stages.masks.episode_map")
        key = pairing.raw
        report["raw"] = key
        raw = self.reader().read(key)
        model = self.model_for(raw, ep)
        check_state_width(model, raw.states, file=raw.file, episode=ep)
        unknown_views = [v for v in views if v not in p.cameras]
        if unknown_views:
            raise ConfigError(f"stages.masks.cameras names no MuJoCo camera for view {unknown_views[0]!r}")
        for v in views:
            camera_id(model, p.cameras[v], file=raw.file, episode=ep)
        sha = hashlib.sha256(raw.model_xml.encode()).hexdigest()
        if sha not in self._scenes:
            self._scenes[sha] = SceneNames.from_model(model)
        labels_by_body, how = self.resolve(self._scenes[sha], sha, list(entities), key, episode, aliases_of(raw.ep_meta))
        report["entities"] = how
        lut = entity_lut(model, labels_by_body)
        T, S, off = episode.length, len(raw.states), p.alignment.offset
        lo, hi = off, T + off  # states used for frames 0..T-1
        if lo < 0 or hi > S:
            bad = [t for t in range(T) if not 0 <= t + off < S]
            raise DataError(f"{S} states, {T} frames, offset {off}: frames {bad[0]}..{bad[-1]} have no state", file=raw.file, episode=ep, field="states")
        sizes = {v: (episode.cameras[v].height, episode.cameras[v].width) for v in views}
        align_view = p.alignment.view or (views[0] if views else None)
        do_align = p.alignment.enabled and align_view is not None
        if do_align and align_view not in episode.cameras:
            raise ConfigError(f"stages.masks.alignment.view {align_view!r} is not a camera of the dataset")
        if do_align and align_view not in sizes:
            sizes[align_view] = (episode.cameras[align_view].height, episode.cameras[align_view].width)
            if align_view not in p.cameras:
                raise ConfigError(f"stages.masks.cameras names no MuJoCo camera for the alignment view {align_view!r}")
        orient = ORIENTATIONS[p.orientation]
        kinematics = p.kinematics if p.kinematics != "auto" else "state"
        renderer = StateRenderer(model, lut, sizes, p.geom_groups, kinematics)
        labels = {v: np.zeros((T, *sizes[v]), np.uint8) for v in views}
        try:
            if do_align:  # first, so that a misaligned episode is refused before its masks are rendered
                a, kinematics = self._align(source, episode, raw, renderer, align_view, sizes[align_view], orient)
                report["alignment"] = {"view": align_view, "kinematics_used": kinematics, **a.as_dict()}
                self._refuse_misaligned(a, raw, ep)
            for s in range(lo, hi):
                self._set_state(renderer, raw, s, ep, off, kinematics)
                for v in views:
                    labels[v][s - off] = renderer.labels(p.cameras[v], sizes[v])
        finally:
            renderer.close()
        report["kinematics"] = kinematics
        out = EpisodeMasks(T, {v: sizes[v] for v in views})
        for v in views:
            seg = orient(labels[v])
            for e in entities:
                out.masks[(v, e)] = np.ascontiguousarray(seg == list(entities).index(e) + 1)
            out.source_qa[v] = {e: {"replay": report} for e in entities}
        return out

    @staticmethod
    def _set_state(renderer: "StateRenderer", raw: RawEpisode, s: int, ep: int, off: int, kinematics: str | None = None) -> None:
        try:
            renderer.set_state(raw.states[s], kinematics)
        except ValueError as e:
            raise DataError(f"cannot set state: {e}", file=raw.file, episode=ep, frame=s - off, field="states") from None

    def _align(self, source: DatasetSource, episode: EpisodeInfo, raw: RawEpisode, renderer: "StateRenderer", view: str, hw: tuple[int, int], orient):
        """Render the sampled frames' states at every searched shift (and, at the offset, with
        the other kinematics setting) and compare them with the stored frames."""
        p = self.params.alignment
        T, S, off = episode.length, len(raw.states), p.offset
        q = raw.states[:, 1:]  # qpos and qvel: the state moves where these change
        motion = np.zeros(T)
        for t in range(T):
            s0, s1 = max(0, t + off - 1), min(S - 1, t + off + 1)
            motion[t] = float(np.abs(q[s1] - q[s0]).sum())
        frames = sample_frames(T, motion, p.frames)
        cam = self.params.cameras[view]
        stored_all = source.frames(episode, view)
        stored = {t: stored_all[t] for t in frames}
        configured = self.params.kinematics if self.params.kinematics != "auto" else "state"
        other = "previous-substep" if configured == "state" else "state"
        rendered: dict[int, np.ndarray] = {}
        for t in frames:
            for k in range(off - p.max_offset, off + p.max_offset + 1):
                s = t + k
                if 0 <= s < S and s not in rendered:
                    self._set_state(renderer, raw, s, episode.episode_index, off, configured)
                    rendered[s] = orient(renderer.rgb(cam, hw, p.shadows)[None])[0]
        a = frame_alignment(rendered, stored, off, p.max_offset)
        alt: dict[int, np.ndarray] = {}
        for t in a.frames:
            self._set_state(renderer, raw, t + off, episode.episode_index, off, other)
            alt[t + off] = orient(renderer.rgb(cam, hw, p.shadows)[None])[0]
        d_alt = structure_distance(structure(np.stack([stored[t] for t in a.frames])), structure(np.stack([alt[t + off] for t in a.frames])))
        a.kinematics = {configured: float(np.median(a.distance)), other: float(np.median(d_alt))}
        used = configured
        if self.params.kinematics == "auto" and a.kinematics[other] < KINEMATICS_GAIN * a.kinematics[configured]:
            used = other
        return a, used

    def _refuse_misaligned(self, a: AlignmentReport, raw: RawEpisode, ep: int) -> None:
        p = self.params.alignment
        d = a.as_dict()
        if a.offset != p.offset:
            raise DataError(
                f"states and images are shifted: frame t matches the render of state t{a.offset:+d} (structure distance by shift "
                f"{d['distance_by_offset']}); set stages.masks.alignment.offset: {a.offset} if this is known",
                file=raw.file, episode=ep, field="alignment",
            )
        if d["distance"] is not None and d["distance"] > p.max_distance:
            worst = a.frames[int(np.argmax(a.distance))]
            raise DataError(
                f"re-rendered frames do not look like the dataset's: structure distance {d['distance']} > max_distance {p.max_distance} "
                f"(worst sampled frame {worst}: {max(a.distance):.3f}; mean |diff| {d['mean_abs_diff']}): wrong model, camera, "
                f"orientation or episode (raw {raw.key})",
                file=raw.file, episode=ep, frame=worst, field="alignment",
            )
        if a.sharpness is not None and a.moving_frames >= 3 and a.sharpness < p.min_sharpness:
            raise DataError(
                f"the images do not follow the states of raw {raw.key}: sharpness {a.sharpness:.2f} < min_sharpness {p.min_sharpness} "
                f"(structure distance by shift {d['distance_by_offset']}, flat where the right pairing has a sharp optimum): "
                "probably the wrong raw episode (check stages.masks.episode_map)",
                file=raw.file, episode=ep, field="alignment",
            )
        if p.max_mean_abs_diff is not None and d["mean_abs_diff"] is not None and d["mean_abs_diff"] > p.max_mean_abs_diff:
            raise DataError(f"re-rendered colours differ: mean |diff| {d['mean_abs_diff']} > max_mean_abs_diff {p.max_mean_abs_diff}",
                            file=raw.file, episode=ep, field="alignment")
