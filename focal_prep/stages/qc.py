"""qc: evidence about one episode (issue 29): measurements, each with its name and version, the
flags the run config's thresholds make of them, and the calibration of its cameras.

Reads the dataset (actions, state, clocks, success column, the frames of the views), the
annotate unit's ``annotation.json`` and the masks unit's ``qa.json`` (declared in ``reads``: it
re-runs only when those bytes change), and, where the run has recorded simulator states, the
MuJoCo model and states (camera poses, end effector, sim-events success). Writes ``qc.json``
(measurements and flags) and ``frames.npz`` (the per-frame idle mask; with a calibration, K
[V,3,3], world_from_camera [T,V,4,4] and the end effector [T,3]). Quality problems are recorded,
never raised: a frozen camera is evidence, not a failed unit. Definitions: docs/qc.md.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic import write_json_atomic, write_npz_atomic
from ..config import RunConfig
from ..engine import Stage, UnitContext
from ..errors import ConfigError, DataError
from ..hashing import sha256_json
from ..qc.cameras import CONVENTION, camera_info_intrinsics, rigid
from ..qc.measures import (MEASUREMENTS, episode_flags, frame_levels, frames_measure, idle_mask, idle_measure, jumps_measure,
                           timing_measure)
from .common import DECODER_MODULE, decode_libraries

QC_FILE = "qc.json"
FRAMES_FILE = "frames.npz"
QC_FORMAT = "focal-prep/qc@1"
CAMERA_INFO = Path("meta") / "camera_info.json"  # written by `focal-prep convert mcap`
MUJOCO_MODULE = "focal_prep.qc.mujoco_cameras"
SIM_SUCCESS_MODULE = "focal_prep.qc.sim_success"
ACTION_KEYS, STATE_KEYS, SUCCESS_KEYS = ("action", "actions"), ("observation.state", "state"), ("next.success", "success")
CLOCK_KEY = "acquisition_time"  # the true acquisition time (convert mcap); LeRobot's timestamp is index/fps


def _import(name: str):
    """A module imported by name (not an import statement), so that the code fingerprint holds
    it only for the runs that use it (``code_modules``)."""
    import importlib

    return importlib.import_module(name)


def _pick(features: dict[str, Any], wanted: str | None, defaults: tuple[str, ...], what: str, where: str) -> str | None:
    if wanted is not None:
        if wanted == "none":
            return None
        if wanted not in features:
            raise ConfigError(f"{where}: stages.qc.{what}: the dataset has no column {wanted!r} (it has {sorted(features)})")
        return wanted
    return next((k for k in defaults if k in features), None)


class QcStage(Stage):
    name = "qc"
    version = "1"
    reads = {"ingest": (), "annotate": ("annotation.json",), "masks": ("qa.json",)}

    # -------------------------------------------------------------- what the run measures
    def _resolved(self, config: RunConfig) -> dict[str, Any]:
        """Columns, views, calibration and success sources of this run (computed once)."""
        cache = self.__dict__.setdefault("_cache", {})
        if id(config) in cache:
            return cache[id(config)]
        from ..sources import source_for

        p = config.stages.qc
        where = str(config.source_path)
        features = source_for(config).features
        views = list(dict.fromkeys([*config.views.geometry, config.views.motion]))
        out = {
            "action_key": _pick(features, p.action_key, ACTION_KEYS, "action_key", where),
            "state_key": _pick(features, p.state_key, STATE_KEYS, "state_key", where),
            "success_key": _pick(features, p.success_key, SUCCESS_KEYS, "success_key", where),
            "clock_key": CLOCK_KEY if CLOCK_KEY in features else None,
            "views": views,
            "frame_views": list(p.frames.views) if p.frames.views is not None else views,
            "calibration": resolve_calibration(config, views),
        }
        out["sim_success"] = out["success_key"] is None and _sim_states_configured(config) and _any_success_when(config)
        cache.clear()
        cache[id(config)] = out
        return out

    def params(self, config: RunConfig) -> dict[str, Any]:
        p = config.stages.qc
        r = self._resolved(config)
        cal = r["calibration"]
        return {
            "measurements": dict(MEASUREMENTS), "format": QC_FORMAT,
            "keys": {k: r[k] for k in ("action_key", "state_key", "success_key", "clock_key")},
            "sim_success": r["sim_success"],
            "idle": p.idle.model_dump(mode="json"),
            "frames": p.frames.model_dump(mode="json") | {"views": r["frame_views"]},
            "timing": p.timing.model_dump(mode="json"),
            "jumps": p.jumps.model_dump(mode="json"),
            "replay_drift": p.replay_drift.model_dump(mode="json"),
            "calibration": None if cal is None else {k: v for k, v in cal.items() if k not in ("path", "asset_paths")},  # path-free: raw content in unit_inputs
        }

    def code_modules(self, config: RunConfig) -> list[str]:
        r = self._resolved(config)
        mods = [type(self).__module__]
        if config.stages.qc.frames.check:
            mods.append(DECODER_MODULE)
        if r["calibration"] is not None and r["calibration"]["source"] == "mujoco":
            mods.append(MUJOCO_MODULE)
        if r["sim_success"]:
            mods.append(SIM_SUCCESS_MODULE)
        return mods

    def libraries(self, config: RunConfig, spec) -> list[str]:
        r = self._resolved(config)
        names = list(spec.libraries)
        if config.stages.qc.frames.check:
            names += decode_libraries(config)
        if (r["calibration"] is not None and r["calibration"]["source"] == "mujoco") or r["sim_success"]:
            names += ["mujoco", "h5py"]
        return sorted(set(names))

    def check(self, config: RunConfig, episodes) -> None:
        """Plan time: the views exist, the calibration's raw file opens and its model has the
        cameras, every success condition names known entities (the manifest validates them)."""
        from ..sources import source_for

        r = self._resolved(config)
        src = source_for(config)
        for v in r["frame_views"]:
            src.camera(v)  # a DataError naming info.json and the key
        cal = r["calibration"]
        if cal is not None and cal["source"] == "mujoco":
            try:
                import h5py  # noqa: F401
                import mujoco  # noqa: F401
            except ImportError as e:
                raise ConfigError(f"{config.source_path}: stages.qc.calibration: calibrating from MuJoCo states needs the replay extra "
                                  f"(pip install 'focal-prep[replay]'): {e}") from None
            reader = self._reader(config)
            if episodes and cal["episode_map"] == "index":
                for ep in episodes:
                    _import(MUJOCO_MODULE).index_key(reader, cal["format"], ep.episode_index, file=str(cal["path"]))
        if cal is not None and cal["source"] == "camera-info":
            _camera_info_entries(config)  # readable, or a named error

    def _reader(self, config: RunConfig):
        cal = self._resolved(config)["calibration"]
        if "_raw_reader" not in self.__dict__:
            from ..masks.replay_readers import open_reader

            self._raw_reader = open_reader(cal["format"], cal["path"])
        return self._raw_reader

    def unit_inputs(self, config: RunConfig, episode) -> dict[str, Any]:
        """This episode's own inputs: its raw simulator episode (content digest), its entry of
        meta/camera_info.json, its task's success conditions."""
        r = self._resolved(config)
        out: dict[str, Any] = {}
        cal = r["calibration"]
        if cal is not None and cal["source"] == "mujoco":
            mc = _import(MUJOCO_MODULE)
            try:
                key = self._raw_key(config, episode)
                out["raw"] = {"key": key, "sha256": mc.raw_episode_digest(self._reader(config), key)}
            except DataError:
                out["raw"] = None  # the unit reports it when it runs
        if cal is not None and cal["source"] == "camera-info":
            out["camera_info"] = sha256_json(_camera_info_entries(config).get(episode.episode_index))
        if r["sim_success"]:
            out["success_when"] = _success_when(config, episode)
        return out

    def _raw_key(self, config: RunConfig, episode) -> str:
        cal = self._resolved(config)["calibration"]
        mc = _import(MUJOCO_MODULE)
        if cal["episode_map"] == "index":
            return mc.index_key(self._reader(config), cal["format"], episode.episode_index, file=str(cal["path"]))
        from ..masks.replay_match import match_one  # episode_map: actions (as the replay source)

        reader = self._reader(config)
        acts = {k: a for k in reader.keys() if (a := reader.actions(k)) is not None}
        key = self._resolved(config)["action_key"]
        if key is None or not acts:
            raise DataError("stages.qc.calibration.episode_map 'actions' needs actions in the dataset and in the raw file", episode=episode.episode_index)
        from ..sources import source_for

        m = match_one(episode.episode_index, source_for(config).column(episode, key), acts, 1e-4)
        if m.raw is None:
            raise DataError(f"no raw episode matches by actions ({m.how})", file=str(cal["path"]), episode=episode.episode_index, field="actions")
        return m.raw

    # -------------------------------------------------------------- one episode
    def run(self, ctx: UnitContext) -> dict[str, Any]:
        ep, src, cfg, prm = ctx.episode, ctx.source, ctx.config, ctx.params
        assert ep is not None
        keys = prm["keys"]
        T, fps = ep.length, ep.fps
        cols = [k for k in (keys["action_key"], keys["state_key"], keys["success_key"], keys["clock_key"]) if k] + ["timestamp"]
        table = src.table(ep, list(dict.fromkeys(cols)))
        values = {k: src.column_values(table, k, ep).reshape(T, -1) for k in cols}
        m: dict[str, Any] = {}

        idle = np.zeros(T, bool)
        if keys["action_key"]:
            ip = prm["idle"]
            idle = idle_mask(values[keys["action_key"]], ip["mode"], ip["motion_dims"], ip["gripper_dims"], ip["threshold"], ip["min_frames"])
            m["idle"] = {"available": True, "key": keys["action_key"], "mode": ip["mode"], **idle_measure(idle, fps)}
        else:
            m["idle"] = {"available": False, "reason": "the dataset has no action column"}

        fp = prm["frames"]
        if fp["check"]:
            views = {}
            for v in fp["views"]:
                diff, level = frame_levels(src.frames(ep, v))
                views[v] = frames_measure(diff, level, idle, fps, fp["max_diff"], fp["frozen_min_seconds"], fp["black_max_mean"])
            m["frames"] = {"available": True, "views": views}
        else:
            m["frames"] = {"available": False, "reason": "stages.qc.frames.check is off", "views": {}}

        clock = keys["clock_key"] or "timestamp"
        m["timing"] = {"clock": clock, "by_construction": clock == "timestamp",
                       **timing_measure(values[clock][:, 0], fps, prm["timing"]["max_gap_factor"])}

        m["jumps"] = {}
        for sig, key in (("state", keys["state_key"]), ("action", keys["action_key"])):
            if key:
                m["jumps"][sig] = {"key": key, **jumps_measure(values[key], prm["jumps"]["factor"])}

        m["success"] = self._success(ctx, values)
        qa = _read_json(ctx.upstream["masks"] / "qa.json")
        m["replay_drift"] = replay_drift(qa)
        m["masks"] = mask_evidence(qa)
        m["annotation"] = annotation_evidence(_read_json(ctx.upstream["annotate"] / "annotation.json"))
        arrays: dict[str, np.ndarray] = {"idle": idle}
        m["calibration"] = self._calibrate(ctx, arrays)
        for name, mm in m.items():
            if isinstance(mm, dict):
                mm["version"] = prm["measurements"][name]
        flags = episode_flags(m, prm)
        write_json_atomic(ctx.out_dir / QC_FILE, {"format": QC_FORMAT, "episode_index": ep.episode_index, "length": T, "measurements": m, "flags": flags})
        write_npz_atomic(ctx.out_dir / FRAMES_FILE, arrays, compress=True)
        return {"flags": flags, "idle_frames": int(idle.sum())}

    def _success(self, ctx: UnitContext, values: dict[str, np.ndarray]) -> dict[str, Any]:
        key = ctx.params["keys"]["success_key"]
        if key:
            v = values[key]
            return {"value": bool(np.any(v != 0)), "source": f"column {key}", "first_frame": int(np.argmax(np.any(v != 0, axis=1))) if np.any(v != 0) else None}
        if ctx.params["sim_success"]:
            conds = _success_when(ctx.config, ctx.episode)
            if conds:
                ss = _import(SIM_SUCCESS_MODULE)
                return ss.sim_success(ss.annotator_for(ctx.config), ctx.source, ctx.episode, conds)
        return {"value": None, "source": None}

    def _calibrate(self, ctx: UnitContext, arrays: dict[str, np.ndarray]) -> dict[str, Any] | None:
        cal = ctx.params["calibration"]
        ep = ctx.episode
        if cal is None:
            return None
        sizes = {v: (ep.cameras[v].height, ep.cameras[v].width) for v in cal["views"]}
        if cal["source"] == "mujoco":
            full = resolve_calibration(ctx.config, cal["views"])
            mc = _import(MUJOCO_MODULE)
            from ..masks.replay import compile_model, remap_assets, resolve_search_folder

            key = self._raw_key(ctx.config, ep)
            raw = self._reader(ctx.config).read(key)
            base = ctx.config.source_path.parent if ctx.config.source_path is not None else None
            folders = [resolve_search_folder(e, base) for e in full["asset_paths"]]
            model = compile_model(remap_assets(raw.model_xml, folders, file=raw.file, episode=ep.episode_index), file=raw.file, episode=ep.episode_index)
            off = cal["offset"]
            if off < 0 or ep.length + off > len(raw.states):
                raise DataError(f"{len(raw.states)} recorded states for {ep.length} frames with offset {off}", file=raw.file, episode=ep.episode_index, field="states")
            c = mc.calibrate(model, raw.states[off : off + ep.length], cal["cameras"], sizes, cal["orientations"], kinematics=cal["kinematics"],
                             site=cal["end_effector_site"], raw=key, file=raw.file, episode=ep.episode_index)
            arrays["K"] = c.K
            arrays["world_from_camera"] = c.world_from_camera
            if c.end_effector is not None:
                arrays["end_effector"] = c.end_effector
            views = {v: {"width": sizes[v][1], "height": sizes[v][0], "K": c.K[i].tolist(), "distortion_model": "none", "D": [],
                         "camera": cal["cameras"][v], "moving": c.moving[i],
                         "world_from_camera": None if c.moving[i] else c.world_from_camera[0, i].tolist()}
                     for i, v in enumerate(c.views)}
            return {"source": "mujoco", "convention": CONVENTION, "frame": "world", "raw": key, "end_effector_site": c.end_effector_site, "views": views}
        entry = _camera_info_entries(ctx.config).get(ep.episode_index)
        if entry is None:
            return None
        views, K, poses = {}, [], np.full((ep.length, len(cal["views"]), 4, 4), np.nan)
        infos = entry.get("camera_info") or {}
        for i, v in enumerate(cal["views"]):
            info = infos.get(v)
            if info is None:
                K.append(np.full((3, 3), np.nan))
                continue
            try:
                intr = camera_info_intrinsics(info)
            except (ValueError, KeyError, TypeError) as e:
                raise DataError(f"camera {v!r}: {e}", file=str(ctx.config.path(ctx.config.dataset.root) / CAMERA_INFO), episode=ep.episode_index, field=v) from None
            if (intr["height"], intr["width"]) != sizes[v]:
                raise DataError(f"CameraInfo is {intr['width']}x{intr['height']}, the dataset's frames are {sizes[v][1]}x{sizes[v][0]}",
                                file=str(ctx.config.path(ctx.config.dataset.root) / CAMERA_INFO), episode=ep.episode_index, field=v)
            ext = info.get("extrinsics")
            pose = rigid(ext["translation"], ext["rotation_xyzw"]) if ext else None
            if pose is not None:
                poses[:, i] = pose
            K.append(np.array(intr["K"]))
            views[v] = intr | {"camera": info.get("topic"), "moving": False, "world_from_camera": pose.tolist() if pose is not None else None}
        if not views:
            return None
        arrays["K"] = np.stack(K)
        arrays["world_from_camera"] = poses
        frame = next((infos[v]["extrinsics"].get("frame") for v in views if (infos[v].get("extrinsics") or {})), None)
        return {"source": "camera-info", "convention": CONVENTION, "frame": frame, "views": views}


# ----------------------------------------------------------------------------- upstream evidence


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise DataError(f"unreadable upstream output: {e}", file=str(path)) from None


def replay_drift(qa: dict[str, Any]) -> dict[str, Any] | None:
    """The replay source's alignment figures (re-rendered vs recorded frames), if it ran."""
    for per in qa.values():
        for q in per.values():
            a = ((q.get("source") or {}).get("replay") or {}).get("alignment")
            if a:
                return {"view": a.get("view"), "mean_abs_diff": a.get("mean_abs_diff"), "max_mean_abs_diff": a.get("max_mean_abs_diff"),
                        "psnr_min_db": a.get("psnr_min_db"), "offset": a.get("best_offset")}
    return None


def mask_evidence(qa: dict[str, Any]) -> dict[str, Any]:
    """The masks stage's QA, summed up: near-full frames, entities never visible, the source's flags."""
    near, never, src_flags = 0, [], []
    for v, per in sorted(qa.items()):
        for e, q in sorted(per.items()):
            near += len(q.get("near_full_frames") or [])
            if q.get("never_visible"):
                never.append(f"{v}/{e}")
            src_flags += [f"{v}/{e}:{f}" for f in (q.get("source") or {}).get("flags", [])]
    return {"near_full_frames": near, "never_visible": never, "source_flags": src_flags}


def annotation_evidence(ann: dict[str, Any]) -> dict[str, Any]:
    v = ann.get("validation") or {}
    return {"annotator": (ann.get("annotator") or {}).get("kind"), "flagged": bool(v.get("flagged")), "reason": v.get("reason"),
            "review_state": ann.get("review_state"), "repairs": len(ann.get("repairs") or [])}


# ----------------------------------------------------------------------------- calibration sources


def _sim_states_configured(config: RunConfig) -> bool:
    m, a = config.stages.masks, config.stages.annotate
    return getattr(m, "source", None) == "replay" or getattr(a, "annotator", None) == "sim-events"


def _any_success_when(config: RunConfig) -> bool:
    from .common import task_manifest

    man = task_manifest(config)
    return man is not None and any(t.success_when for t in man.tasks)


def _success_when(config: RunConfig, episode) -> list[str] | None:
    from .common import task_manifest

    man = task_manifest(config)
    spec = man.for_task(episode.task) if man is not None else None
    return list(spec.success_when) if spec is not None and spec.success_when else None


def _sidecar_views(config: RunConfig) -> dict[str, dict[str, Any]]:
    m = config.stages.masks
    if getattr(m, "source", None) != "sim":
        return {}
    try:
        return json.loads((config.path(m.sidecar) / "meta.json").read_text()).get("views") or {}
    except (OSError, ValueError):
        return {}  # the masks stage names the broken sidecar


CALIBRATION_OFF = "none"


def resolve_calibration(config: RunConfig, views: list[str]) -> dict[str, Any] | None:
    """Where this run's camera calibration comes from (docs/qc.md): its source and settings,
    each field from stages.qc.calibration, else a replay mask source, else a sim-events
    annotator (raw states) or a sim sidecar's meta.json (cameras, orientation)."""
    c = config.stages.qc.calibration
    if c.source == CALIBRATION_OFF:  # stages.qc.calibration's own setting, not a backend name
        return None
    m, a = config.stages.masks, config.stages.annotate
    replay = m if getattr(m, "source", None) == "replay" else None
    sim_ev = a if getattr(a, "annotator", None) == "sim-events" else None
    side = _sidecar_views(config)

    def first(field: str, *sources: Any) -> Any:
        for s in sources:
            v = getattr(s, field, None) if s is not None else None
            if v is not None:
                return v
        return None

    fmt, path = first("format", c, replay, sim_ev), first("path", c, replay, sim_ev)
    cameras = c.cameras or (dict(replay.cameras) if replay else None) or ({v: side[v]["camera"] for v in side if side[v].get("camera")} or None)
    where = f"{config.source_path}: stages.qc.calibration"
    if c.source == "mujoco" or (c.source == "auto" and fmt and path and cameras):
        missing = [n for n, v in (("format", fmt), ("path", path), ("cameras", cameras)) if not v]
        if missing:
            raise ConfigError(f"{where}: source 'mujoco' needs {', '.join(missing)} (set them, or use a replay mask source / sim-events annotator)")
        lacking = [v for v in views if v not in cameras]
        if lacking:
            raise ConfigError(f"{where}.cameras names no MuJoCo camera for view {lacking[0]!r} (it has {sorted(cameras)})")
        orient = {v: c.orientation or (replay.orientation if replay else None) or (side.get(v) or {}).get("orientation") or "flipud" for v in views}
        offset = replay.alignment.offset if replay else (sim_ev.offset if sim_ev else 0)
        return {"source": "mujoco", "format": fmt, "path": config.path(Path(path)), "asset_paths": list(first("asset_paths", c, replay, sim_ev) or []),
                "views": list(views), "cameras": {v: cameras[v] for v in views}, "orientations": orient,
                "kinematics": c.kinematics or (replay.kinematics if replay else "state"),
                "episode_map": first("episode_map", c, replay, sim_ev) or "index", "offset": int(offset),
                "end_effector_site": c.end_effector_site}
    if c.source == "camera-info" or (c.source == "auto" and (config.path(config.dataset.root) / CAMERA_INFO).is_file()):
        if not (config.path(config.dataset.root) / CAMERA_INFO).is_file():
            raise ConfigError(f"{where}: source 'camera-info' needs {config.path(config.dataset.root) / CAMERA_INFO} (written by focal-prep convert mcap)")
        return {"source": "camera-info", "views": list(views)}  # each episode's entry is in its unit_inputs
    return None


def _camera_info_entries(config: RunConfig) -> dict[int, dict[str, Any]]:
    path = config.path(config.dataset.root) / CAMERA_INFO
    try:
        data = json.loads(path.read_text())
        return {int(e["episode_index"]): e for e in data["episodes"]}
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise DataError(f"cannot read the camera calibration: {type(e).__name__}: {e}", file=str(path)) from None
