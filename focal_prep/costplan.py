"""``focal-prep plan CONFIG``: what a run will cost, from the dataset's metadata only.

Nothing is decoded and no data file is opened: the planner reads ``meta/info.json`` and the
episode index (``meta/episodes.jsonl`` for v2.x, ``meta/episodes/*.parquet`` for v3.0)
directly, because ``DatasetSource.episodes()`` hashes every data file to fingerprint the
episodes (minutes on a large dataset, and impossible before the data is downloaded).

Per-unit GPU times, in order of precedence: a flag (``--geometry-s-per-frame``,
``--motion-s-per-clip``), ``--calibrate N`` (times N units of the configured teachers on this
machine), the config's ``cost:`` section, else published or estimated anchors of the real
models (/work/shared/notes/teachers.md): VGGT-1B aggregator on one H100, 0.04 / 0.05 / 0.11 /
0.31 s for 1 / 2 / 8 / 20 views per frame (interpolated linearly in the view count);
Track4World about 1 s per 11-frame clip (an estimate; no public figure).

The arithmetic is pure (``estimate``) and separate from reading metadata (``read_metadata``).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ConfigError, DataError

GEOMETRY_DIM, MOTION_DIM = 2048, 256
SCOPES = 3
# VGGT README, one H100, aggregator only: views per frame -> seconds per frame
VGGT_H100_S = ((1, 0.04), (2, 0.05), (8, 0.11), (20, 0.31))
TRACK4WORLD_S_PER_CLIP = 1.0
DEFAULT_ATOMS_PER_VIEW = 4.0
# rows.parquet, uncompressed fixed-width bytes per row (3 int64 keys, int32 subtask index, 3
# bools, per scope 2 bools + a float32 mass + per-view bool and float32 + list offsets); text
# columns are not counted (few distinct values, zstd)
ROW_FIXED_BYTES, ROW_SCOPE_BYTES, ROW_VIEW_BYTES = 31, 14, 5


@dataclass(frozen=True)
class EpisodeMeta:
    episode_index: int
    length: int
    task: str


@dataclass(frozen=True)
class DatasetMeta:
    """What the planner needs, read from metadata files only."""

    version: str
    fps: float
    episodes: list[EpisodeMeta]
    image_sizes: dict[str, tuple[int, int]]  # view -> (height, width)
    files_read: list[str] = field(default_factory=list)


def vggt_anchor_s(views: int) -> float:
    """Seconds per frame of the VGGT-1B aggregator on one H100 for ``views`` views."""
    pts = VGGT_H100_S
    if views <= pts[0][0]:
        return pts[0][1]
    for (v0, s0), (v1, s1) in zip(pts, pts[1:]):
        if views <= v1:
            return s0 + (s1 - s0) * (views - v0) / (v1 - v0)
    (v0, s0), (v1, s1) = pts[-2], pts[-1]
    return s1 + (s1 - s0) * (views - v1) / (v1 - v0)


def clips_of(length: int, horizon: int, clip_frames: int) -> int:
    """Complete motion clips of an episode (anchors whose last future frame exists)."""
    from .math.schedule import clip_frames as schedule

    last = schedule(0, horizon, clip_frames)[-1]
    return max(0, length - last)


# ----------------------------------------------------------------------------- metadata


def _read_json(path: Path) -> Any:
    if not path.exists():
        raise DataError("missing metadata file", file=str(path))
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DataError(f"invalid JSON: {e}", file=str(path)) from None


def read_metadata(root: Path) -> DatasetMeta:
    """Episode lengths, tasks and image sizes from ``meta/`` alone."""
    info_path = root / "meta" / "info.json"
    info = _read_json(info_path)
    version = info.get("codebase_version")
    files = [str(info_path)]
    eps: list[EpisodeMeta] = []
    if version in ("v2.0", "v2.1"):
        p = root / "meta" / "episodes.jsonl"
        if not p.exists():
            raise DataError("missing metadata file", file=str(p))
        files.append(str(p))
        for n, line in enumerate(p.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                tasks = rec.get("tasks") or [""]
                eps.append(EpisodeMeta(int(rec["episode_index"]), int(rec["length"]), str(tasks[0])))
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
                raise DataError(f"line {n}: not an episode record ({type(e).__name__}: {e})", file=str(p)) from None
    elif version == "v3.0":
        import pyarrow.parquet as pq

        paths = sorted((root / "meta" / "episodes").rglob("*.parquet"))
        if not paths:
            raise DataError("no episode metadata (meta/episodes/*.parquet)", file=str(root / "meta" / "episodes"))
        for p in paths:
            files.append(str(p))
            t = pq.ParquetFile(p).read(columns=["episode_index", "length", "tasks"]).to_pydict()  # not read_table: it imports pandas
            for e, n, tasks in zip(t["episode_index"], t["length"], t["tasks"]):
                eps.append(EpisodeMeta(int(e), int(n), str((tasks or [""])[0])))
    else:
        raise DataError(f"unknown codebase_version {version!r}; supported: v3.0, v2.1, v2.0", file=str(info_path), field="codebase_version")
    eps.sort(key=lambda e: e.episode_index)
    total = info.get("total_frames")
    if total is not None and int(total) != sum(e.length for e in eps):
        raise DataError(f"info.json says total_frames {total} but the episode index sums to {sum(e.length for e in eps)}",
                        file=str(info_path), field="total_frames")
    sizes = {}
    for key, f in (info.get("features") or {}).items():
        if f.get("dtype") in ("video", "image"):
            dims = dict(zip(f.get("names") or ["height", "width", "channel"], f["shape"]))
            sizes[key] = (int(dims.get("height", f["shape"][0])), int(dims.get("width", f["shape"][1])))
    return DatasetMeta(version, float(info["fps"]), eps, sizes, files)


# ----------------------------------------------------------------------------- the plan


@dataclass(frozen=True)
class UnitTime:
    seconds: float
    source: str  # where the figure comes from, said in words
    device: str  # "gpu" or "cpu"


def default_times(config, views: int) -> dict[str, UnitTime]:
    """Per-unit times from the config's ``cost`` section, else the real models' anchors."""
    cost = getattr(config, "cost", None)
    geo_kind = config.stages.geometry.teacher.kind
    mot_kind = config.stages.motion.teacher.kind
    stand_in = {"geometry": type(config.stages.geometry.teacher).runs_on == "cpu", "motion": type(config.stages.motion.teacher).runs_on == "cpu"}
    out = {}
    if cost is not None and cost.geometry_s_per_frame is not None:
        out["geometry"] = UnitTime(cost.geometry_s_per_frame, "config cost.geometry_s_per_frame", cost.device)
    else:
        note = f"; the configured {geo_kind!r} is a CPU stand-in" if stand_in["geometry"] else ""
        out["geometry"] = UnitTime(vggt_anchor_s(views), f"VGGT-1B anchor: README, one H100, {views} views{note}", "gpu")
    if cost is not None and cost.motion_s_per_clip is not None:
        out["motion"] = UnitTime(cost.motion_s_per_clip, "config cost.motion_s_per_clip", cost.device)
    else:
        note = f"; the configured {mot_kind!r} is a CPU stand-in" if stand_in["motion"] else ""
        out["motion"] = UnitTime(TRACK4WORLD_S_PER_CLIP, f"Track4World estimate: ~1 s per 11-frame clip, A100/H100, no public figure{note}", "gpu")
    return out


def estimate(meta: DatasetMeta, config, times: dict[str, UnitTime], atoms_per_view: float, entities_per_episode: dict[int, int] | None = None) -> dict[str, Any]:
    """The cost plan as plain JSON (pure: metadata and per-unit times in, numbers out)."""
    gviews = list(config.views.geometry)
    V = len(gviews)
    frames = sum(e.length for e in meta.episodes)
    clips = sum(clips_of(e.length, config.horizon, config.clip_frames) for e in meta.episodes)
    geo_s, mot_s = frames * times["geometry"].seconds, clips * times["motion"].seconds
    annotate = config.stages.annotate
    annotator = getattr(annotate, "annotator", None) if annotate is not None else None
    per_episode = getattr(type(annotate), "model_requests_per_episode", 0)  # 1 for the vlm annotator
    vlm_requests = len(meta.episodes) * per_episode
    cache_geo = frames * V * atoms_per_view * (GEOMETRY_DIM + 1) * 4
    cache_mot = clips * atoms_per_view * (MOTION_DIM + 1) * 4
    cache: dict[str, Any] = {"geometry_atom_sums": int(cache_geo), "motion_atom_sums": int(cache_mot)}
    if entities_per_episode is not None:
        mask_views = list(dict.fromkeys([*gviews, config.views.motion]))
        per_frame_entity = sum(math.ceil(meta.image_sizes[v][0] * meta.image_sizes[v][1] / 8) for v in mask_views)
        cache["masks_bitpacked_upper_bound"] = int(sum(e.length * entities_per_episode.get(e.episode_index, 0) * per_frame_entity for e in meta.episodes))
    cache["total"] = int(sum(v for k, v in cache.items()))
    shards = frames * SCOPES * (GEOMETRY_DIM + MOTION_DIM) * 4
    rows_table = frames * (ROW_FIXED_BYTES + SCOPES * (ROW_SCOPE_BYTES + ROW_VIEW_BYTES * V))
    stats = SCOPES * 2 * (GEOMETRY_DIM + MOTION_DIM) * 8  # mean and std, float64
    return {
        "dataset": {"format": meta.version, "fps": meta.fps, "episodes": len(meta.episodes), "frames": frames,
                    "metadata_files_read": meta.files_read},
        "teacher_calls": {
            "geometry": {"calls": frames, "unit": f"frame ({V} views jointly: {', '.join(gviews)})", "teacher": config.stages.geometry.teacher.kind},
            "motion": {"calls": clips, "unit": f"complete clip of {config.clip_frames + 1} frames (H={config.horizon}, K={config.clip_frames}; the last {frames - clips:,} anchors have none)",
                       "view": config.views.motion, "teacher": config.stages.motion.teacher.kind},
        },
        "time": {
            "geometry": {"s_per_unit": times["geometry"].seconds, "source": times["geometry"].source, "device": times["geometry"].device, "hours": geo_s / 3600},
            "motion": {"s_per_unit": times["motion"].seconds, "source": times["motion"].source, "device": times["motion"].device, "hours": mot_s / 3600},
            "gpu_hours": sum(s for s, t in ((geo_s, times["geometry"]), (mot_s, times["motion"])) if t.device == "gpu") / 3600,
            "cpu_hours": sum(s for s, t in ((geo_s, times["geometry"]), (mot_s, times["motion"])) if t.device == "cpu") / 3600,
        },
        "cache_bytes": cache,
        "cache_assumptions": f"per-atom sums: {atoms_per_view:g} atoms (distinct entity sets covering a pixel) per view per frame, each a float32 feature sum plus a float32 mass"
                             + ("; masks: one bit per pixel per entity of the task per view, before compression (an upper bound: stored masks compress well)" if entities_per_episode is not None else "; masks not counted (no task manifest)"),
        "release_bytes": {"shards": int(shards), "rows_table_uncompressed": int(rows_table), "stats": int(stats), "total": int(shards + rows_table + stats)},
        "release_assumptions": f"{SCOPES} scopes x ({GEOMETRY_DIM}+{MOTION_DIM}) float32 per row; rows table counted as fixed-width columns uncompressed (text columns not counted; zstd parquet is smaller)",
        "vlm_requests": {"requests": vlm_requests, "annotator": annotator or "none", "unit": "one per episode" if per_episode else "no VLM annotator configured"},
    }


# ----------------------------------------------------------------------------- calibration


def calibrate(config, meta: DatasetMeta, units: int, seed: int = 0) -> dict[str, UnitTime]:
    """Time ``units`` geometry frames and ``units`` motion clips of the configured teachers on
    this machine, on seeded random frames of the dataset's image sizes (nothing is decoded).
    The first unit of each is a warm-up and is not counted."""
    import numpy as np

    from .teachers import make_geometry_teacher, make_motion_teacher

    rng = np.random.default_rng(seed)
    views = list(config.views.geometry)
    try:
        geo = make_geometry_teacher(config.stages.geometry.teacher)
        mot = make_motion_teacher(config.stages.motion.teacher)
    except NotImplementedError as e:
        raise ConfigError(f"{config.source_path}: --calibrate: {e}") from None

    def run(teacher, x):
        if hasattr(teacher, "prepare") and hasattr(teacher, "forward"):
            y = teacher.forward(teacher.prepare(x))
        else:
            y = teacher.features(x)
        if hasattr(y, "cpu"):  # a torch tensor: wait for the device
            y = y.cpu()
        return y

    def frames(key: str, n: int):
        h, w = meta.image_sizes[key]
        return rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)

    batch = np.stack([frames(v, 1)[0] for v in views])[None]  # [1, V, H, W, 3]
    clip = frames(config.views.motion, config.clip_frames + 1)
    out = {}
    for name, teacher, params, x in (("geometry", geo, config.stages.geometry.teacher, batch),
                                     ("motion", mot, config.stages.motion.teacher, clip)):
        device = type(params).runs_on
        run(teacher, x)
        t0 = time.perf_counter()
        for _ in range(units):
            run(teacher, x)
        s = (time.perf_counter() - t0) / units
        unit = "frames" if name == "geometry" else "clips"
        out[name] = UnitTime(s, f"calibrated: {units} {unit} of {teacher.identity().get('model')} on this machine ({device}), random pixels", device)
    return out


# ----------------------------------------------------------------------------- entry point


def _entities_per_episode(config, meta: DatasetMeta) -> dict[int, int] | None:
    if config.tasks is None:
        return None
    from .config import load_task_manifest

    manifest = load_task_manifest(config.path(config.tasks))
    out = {}
    for e in meta.episodes:
        spec = manifest.for_task(e.task)
        out[e.episode_index] = len(spec.entities) if spec is not None else 0
    return out


def plan_cost(config, geometry_s: float | None = None, motion_s: float | None = None, calibrate_units: int = 0) -> dict[str, Any]:
    """The cost plan of a run config (reads metadata only, unless asked to calibrate)."""
    root = config.path(config.dataset.root)
    meta = read_metadata(root)
    needed = list(dict.fromkeys([*config.views.geometry, config.views.motion]))
    unknown = [v for v in needed if v not in meta.image_sizes]
    if unknown:
        raise DataError(f"views {unknown} are not image features of the dataset; it has {sorted(meta.image_sizes)}",
                        file=str(root / "meta" / "info.json"), field="views")
    V = len(config.views.geometry)
    times = default_times(config, V)
    if calibrate_units > 0:
        times = calibrate(config, meta, calibrate_units)
    if geometry_s is not None:
        times["geometry"] = UnitTime(geometry_s, "--geometry-s-per-frame", "gpu")
    if motion_s is not None:
        times["motion"] = UnitTime(motion_s, "--motion-s-per-clip", "gpu")
    cost = getattr(config, "cost", None)
    atoms = cost.atoms_per_view if cost is not None else DEFAULT_ATOMS_PER_VIEW
    out = estimate(meta, config, times, atoms, _entities_per_episode(config, meta))
    out["config"] = str(config.source_path)
    return out


def _bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if abs(n) < 1000 or unit == "TB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1000
    return f"{n:.1f} TB"


def describe(plan: dict[str, Any]) -> str:
    """The plan in a few lines for a person."""
    d, c, t = plan["dataset"], plan["teacher_calls"], plan["time"]
    lines = [
        f"focal-prep plan {plan['config']}",
        f"  dataset      {d['format']}, {d['episodes']:,} episodes, {d['frames']:,} frames at {d['fps']:g} fps (metadata only: {len(d['metadata_files_read'])} files read)",
        f"  geometry     {c['geometry']['calls']:,} teacher calls, one per {c['geometry']['unit']}",
        f"               {t['geometry']['s_per_unit']:.4g} s each ({t['geometry']['source']}) -> {t['geometry']['hours']:.2f} {t['geometry']['device'].upper()}-hours",
        f"  motion       {c['motion']['calls']:,} teacher calls, one per {c['motion']['unit']}",
        f"               {t['motion']['s_per_unit']:.4g} s each ({t['motion']['source']}) -> {t['motion']['hours']:.2f} {t['motion']['device'].upper()}-hours",
        f"  total        {t['gpu_hours']:.2f} GPU-hours" + (f", {t['cpu_hours']:.2f} CPU-hours" if t["cpu_hours"] else ""),
        f"  cache        {_bytes(plan['cache_bytes']['total'])} (" + ", ".join(f"{k} {_bytes(v)}" for k, v in plan["cache_bytes"].items() if k != "total") + ")",
        f"               {plan['cache_assumptions']}",
        f"  release      {_bytes(plan['release_bytes']['total'])} (shards {_bytes(plan['release_bytes']['shards'])}, rows table ~{_bytes(plan['release_bytes']['rows_table_uncompressed'])}, stats {_bytes(plan['release_bytes']['stats'])})",
        f"               {plan['release_assumptions']}",
        f"  VLM          {plan['vlm_requests']['requests']:,} requests ({plan['vlm_requests']['unit']})",
    ]
    return "\n".join(lines)


def to_json(plan: dict[str, Any]) -> str:
    return json.dumps(plan, indent=2, sort_keys=True)


__all__ = ["DatasetMeta", "EpisodeMeta", "UnitTime", "calibrate", "clips_of", "describe", "estimate", "plan_cost", "read_metadata", "vggt_anchor_s"]
