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
import os
import xml.etree.ElementTree as ET
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from ..errors import ConfigError, DataError
from ..hashing import FileHashCache
from ..sources import DatasetSource, EpisodeInfo
from .replay_match import AlignmentReport, EpisodeMatch, frame_alignment, match_one
from .replay_readers import RawEpisode, RawEpisodeReader, open_reader
from .sim import ORIENTATIONS
from .storage import EpisodeMasks

ASSET_TAGS = ("mesh", "texture", "hfield", "skin")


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


def body_entity(model, entities: dict[str, list[str]]) -> tuple[np.ndarray, dict[str, int]]:
    """Per body: entity index + 1 (0: none). A body belongs to the entity whose prefix matches
    the body itself or its deepest matching ancestor. Also returns bodies matched per entity."""
    mujoco = _mujoco()
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or "" for b in range(model.nbody)]
    own = np.zeros(model.nbody, np.int64)  # entity + 1 whose prefix matches this body's own name
    counts = {e: 0 for e in entities}
    for b, name in enumerate(names):
        for i, (e, prefixes) in enumerate(entities.items()):
            if any(name.startswith(p) for p in prefixes):
                if own[b]:
                    other = list(entities)[own[b] - 1]
                    raise ConfigError(f"stages.masks.entities: body {name!r} matches both {other!r} and {e!r}")
                own[b] = i + 1
                counts[e] += 1
    label = np.zeros(model.nbody, np.int64)
    for b in range(model.nbody):  # parents come before children in MuJoCo's body order
        parent = int(model.body_parentid[b])
        label[b] = own[b] if own[b] else (label[parent] if b > 0 else 0)
    return label, counts


def entity_lut(model, entities: dict[str, list[str]], *, file: str, episode: int | None) -> np.ndarray:
    """geom id + 1 -> entity index + 1 (uint8; index 0 is "no geom")."""
    if len(entities) > 255:
        raise ConfigError("stages.masks.entities: at most 255 entities")
    label, counts = body_entity(model, entities)
    empty = [e for e, n in counts.items() if n == 0]
    if empty:
        raise DataError(f"entity {empty[0]!r}: no body name starts with {entities[empty[0]]}", file=file, episode=episode, field=f"entities.{empty[0]}")
    lut = np.zeros(model.ngeom + 1, np.uint8)
    lut[1:] = label[model.geom_bodyid]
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
        self.previous_substep = kinematics == "previous-substep"
        self.geom_type = int(mujoco.mjtObj.mjOBJ_GEOM)  # a plain int: numpy compares an enum object element by element

    def set_state(self, state: np.ndarray) -> None:
        d = self.data
        d.time = state[0]
        d.qpos[:] = state[1 : 1 + self.nq]
        d.qvel[:] = state[1 + self.nq : 1 + self.nq + self.nv]
        if self.previous_substep:  # undo the last position integration: qpos_prev = qpos - dt * qvel (on the manifold)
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

    def rgb(self, camera: str, hw: tuple[int, int]) -> np.ndarray:
        r = self.renderers[hw]
        r.update_scene(self.data, camera=camera, scene_option=self.opt)
        return r.render()[::-1].copy()

    def close(self) -> None:
        for r in self.renderers.values():
            r.close()


# ----------------------------------------------------------------------------- source


class ReplaySource:
    def __init__(self, params, config: Any) -> None:
        self.params = params
        self.path = config.path(params.path)
        base = config.source_path.parent if getattr(config, "source_path", None) is not None else None
        self.folders = [resolve_search_folder(e, base) for e in params.asset_paths]
        self._reader: RawEpisodeReader | None = None
        self._models: dict[str, Any] = {}
        self._raw_actions: dict[str, np.ndarray] | None = None
        self._hash = FileHashCache()
        self.reports: dict[int, dict[str, Any]] = {}  # episode -> {"raw", "match", "alignment"}

    @classmethod
    def from_params(cls, params: Any, config: Any) -> "ReplaySource":
        return cls(params, config)

    # -- fingerprints
    def identity(self) -> dict[str, Any]:
        from importlib import metadata

        p = self.params.own_params()  # without `source` and the masks stage's shared fields
        return {"kind": "replay", "params": p, "mujoco": metadata.version("mujoco") if importlib.util.find_spec("mujoco") else None}

    def episode_inputs(self, episode: EpisodeInfo, task: Any = None) -> dict[str, Any]:
        if self.params.episode_map == "actions":  # any raw episode may be the match
            return {"raw_file_sha256": self._hash(self.path) if self.path.is_file() else "missing"}
        reader = self.reader()
        key = self._index_key(episode)
        return {"raw": key, "raw_sha256": hashlib.sha256(reader.content_digest(key)).hexdigest()}

    # -- plan time
    def reader(self) -> RawEpisodeReader:
        if self._reader is None:
            self._reader = open_reader(self.params.format, self.path)
        return self._reader

    def check(self, episodes: list[EpisodeInfo]) -> None:
        """The raw file opens; with ``episode_map: index`` there is a raw episode per dataset
        episode, long enough for the offset; the first raw episode's model compiles, has the
        cameras, the entities and the state width."""
        reader = self.reader()
        keys = reader.keys()
        off = self.params.alignment.offset
        if self.params.episode_map == "index":
            for ep in episodes:
                n = reader.length(self._index_key(ep))
                if off < 0 or ep.length + off > n:
                    raise DataError(f"{n} recorded states for {ep.length} frames with offset {off}: frames without a state",
                                    file=str(self.path), episode=ep.episode_index, field="states")
        if not keys:
            return
        raw = reader.read(keys[0])
        ep0 = episodes[0].episode_index if episodes else None
        model, lut = self.model_for(raw, ep0)
        check_state_width(model, raw.states, file=raw.file, episode=ep0)
        for cam in self.params.cameras.values():
            camera_id(model, cam, file=raw.file, episode=ep0)

    def _index_key(self, episode: EpisodeInfo) -> str:
        keys = self.reader().keys()
        i = episode.episode_index
        if self.params.format == "robocasa-extras":  # named by the dataset's episode index
            if f"episode_{i:06d}" not in keys:
                raise DataError(f"no raw episode for dataset episode {i}", file=str(self.path / "extras" / f"episode_{i:06d}"), episode=i)
            return f"episode_{i:06d}"
        if i >= len(keys):
            raise DataError(f"no raw episode for dataset episode {i}: the file has {len(keys)} ({keys[0]}..{keys[-1]})", file=str(self.path), episode=i)
        return keys[i]

    def model_for(self, raw: RawEpisode, episode: int | None):
        """(MjModel, entity LUT), compiled once per distinct XML."""
        h = hashlib.sha256(raw.model_xml.encode()).hexdigest()
        if h not in self._models:
            xml = remap_assets(raw.model_xml, self.folders, file=raw.file, episode=episode)
            model = compile_model(xml, file=raw.file, episode=episode)
            self._models[h] = (model, entity_lut(model, self.params.entities, file=raw.file, episode=episode))
        return self._models[h]

    # -- matching
    def raw_actions(self) -> dict[str, np.ndarray]:
        if self._raw_actions is None:
            reader = self.reader()
            acts = {k: reader.actions(k) for k in reader.keys()}
            missing = [k for k, a in acts.items() if a is None]
            if missing:
                raise DataError(f"episode_map 'actions' needs actions in the raw file; {missing[0]} has none", file=str(self.path), field="actions")
            self._raw_actions = acts  # type: ignore[assignment]
        return self._raw_actions  # type: ignore[return-value]

    def match(self, source: DatasetSource, episode: EpisodeInfo) -> EpisodeMatch:
        actions_key = self.params.actions_key
        try:
            acts = source.column(episode, actions_key)
        except (KeyError, DataError) as e:
            raise DataError(f"episode matching needs the dataset's {actions_key!r} column: {e}", episode=episode.episode_index, field=actions_key) from None
        return match_one(episode.episode_index, acts, self.raw_actions(), self.params.match_threshold)

    # -- masks
    def episode_masks(self, source: DatasetSource, episode: EpisodeInfo, views: list[str], entities: list[str], task: Any = None) -> EpisodeMasks:
        ep, p = episode.episode_index, self.params
        report: dict[str, Any] = {}
        if p.episode_map == "actions":
            m = self.match(source, episode)
            report["match"] = m.as_dict()
            if m.raw is None:
                raise DataError(f"no raw episode matches by actions ({m.how}, distance {m.distance:.3g}, candidates {m.candidates})", file=str(self.path), episode=ep, field="actions")
            key = m.raw
        else:
            key = self._index_key(episode)
        report["raw"] = key
        raw = self.reader().read(key)
        model, lut = self.model_for(raw, ep)
        check_state_width(model, raw.states, file=raw.file, episode=ep)
        unknown_views = [v for v in views if v not in p.cameras]
        if unknown_views:
            raise ConfigError(f"stages.masks.cameras names no MuJoCo camera for view {unknown_views[0]!r}")
        unknown = [e for e in entities if e not in p.entities]
        if unknown:
            raise ConfigError(f"stages.masks.entities has no body prefixes for entity {unknown[0]!r} (the task manifest names it)")
        for v in views:
            camera_id(model, p.cameras[v], file=raw.file, episode=ep)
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
        r_lo, r_hi = (max(0, lo - p.alignment.max_offset), min(S, hi + p.alignment.max_offset)) if do_align else (lo, hi)
        labels = {v: np.zeros((T, *sizes[v]), np.uint8) for v in views}
        orient = ORIENTATIONS[p.orientation]
        renderer = StateRenderer(model, lut, sizes, p.geom_groups, p.kinematics)

        def set_state(s: int) -> None:
            try:
                renderer.set_state(raw.states[s])
            except ValueError as e:
                raise DataError(f"cannot set state: {e}", file=raw.file, episode=ep, frame=s - off, field="states") from None

        try:
            if do_align:  # first, so that a misaligned episode is refused before its masks are rendered
                rgb = []
                for s in range(r_lo, r_hi):
                    set_state(s)
                    rgb.append(renderer.rgb(p.cameras[align_view], sizes[align_view]))
                a = frame_alignment(orient(np.stack(rgb)), source.frames(episode, align_view), off, p.alignment.max_offset, first_state=r_lo)
                report["alignment"] = {"view": align_view, **a.as_dict()}
                self.reports[ep] = report
                self._refuse_misaligned(a, raw, ep)
            for s in range(lo, hi):
                set_state(s)
                for v in views:
                    labels[v][s - off] = renderer.labels(p.cameras[v], sizes[v])
        finally:
            renderer.close()
        self.reports[ep] = report
        out = EpisodeMasks(T, {v: sizes[v] for v in views})
        for v in views:
            seg = orient(labels[v])
            for e in entities:
                out.masks[(v, e)] = np.ascontiguousarray(seg == list(p.entities).index(e) + 1)
            out.source_qa[v] = {e: {"replay": report} for e in entities}
        return out

    def _refuse_misaligned(self, a: AlignmentReport, raw: RawEpisode, ep: int) -> None:
        p = self.params.alignment
        d = a.as_dict()
        if a.offset != p.offset:
            raise DataError(
                f"states and images are shifted: frame t matches the render of state t{a.offset:+d} (mean |diff| by shift "
                f"{d['mean_abs_diff_by_offset']}); set replay.alignment.offset: {a.offset} if this is known",
                file=raw.file, episode=ep, field="alignment",
            )
        if d["mean_abs_diff"] is not None and d["mean_abs_diff"] > p.max_mean_abs_diff:
            worst = int(np.argmax(a.per_frame_mad))
            raise DataError(
                f"re-rendered frames differ from the dataset's: mean |diff| {d['mean_abs_diff']} > {p.max_mean_abs_diff} "
                f"(worst frame {worst}: {a.per_frame_mad[worst]:.2f}, PSNR {a.per_frame_psnr[worst]:.1f} dB)",
                file=raw.file, episode=ep, frame=worst, field="alignment",
            )
