"""``focal-prep convert mcap``: ROS 2 / Foxglove MCAP recordings -> a LeRobot v3.0 dataset.

One recording (.mcap file) is one episode. Messages are read with the mcap readers (ROS 2
and protobuf decoders), ordered by the configured clock, aligned on a fixed-fps grid
(``align.py``) and written with lerobot's own writer. Recordings are never modified.

A recording that cannot be used (missing topic, clock jump, too many dropped frames, an
unreadable file) is flagged with its reason and skipped; it never stops the others. A
truncated recording (no summary section) is read up to where it breaks and reported.
Converting again decodes and aligns only recordings that are new or changed (aligned
episodes are cached beside the output); the dataset is then rewritten from the cache.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic import LazyNpz, write_json_atomic, write_npz_atomic
from ..config import McapConvertConfig
from ..errors import DataError
from ..hashing import sha256_file
from .align import AlignReport, hold, interpolate, make_grid, nearest
from .mcap_messages import Sample, camera_info, decode_image, header_stamp, joint_vector

log = logging.getLogger("focal_prep")
CACHE_VERSION = "1"
STATE_FILE = "focal_prep_convert.json"


@dataclass
class Streams:
    samples: dict[str, list[Sample]] = field(default_factory=dict)
    schemas: dict[str, str] = field(default_factory=dict)
    out_of_order: int = 0
    truncated: str | None = None


def read_recording(path: Path, topics: list[str]) -> Streams:
    """Every message of the wanted topics, decoded, in arrival (log-time) order.

    Reads through the summary (counting messages stored out of log-time order); a recording
    without a summary section (a killed recorder) is streamed from its start instead and
    read up to where it breaks, which is reported."""
    try:
        return _read(path, topics, seeking=True)
    except Exception as first:  # no usable summary: stream from the start
        out = _read(path, topics, seeking=False)
        out.truncated = out.truncated or f"no summary section ({type(first).__name__}: {first})"
        return out


def _read(path: Path, topics: list[str], seeking: bool) -> Streams:
    from mcap.reader import NonSeekingReader, make_reader
    from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoder
    from mcap_ros2.decoder import DecoderFactory as Ros2Decoder

    out = Streams({t: [] for t in topics})
    last_log = -np.inf
    decoders = [Ros2Decoder(), ProtobufDecoder()]
    with open(path, "rb") as f:
        if seeking:
            it = make_reader(f, decoder_factories=decoders).iter_decoded_messages(topics=topics, log_time_order=False)
        else:
            it = NonSeekingReader(f, decoder_factories=decoders).iter_decoded_messages(topics=topics, log_time_order=False)
        try:
            for schema, channel, message, decoded in it:
                lt = message.log_time * 1e-9
                if lt < last_log:
                    out.out_of_order += 1
                last_log = max(last_log, lt)
                out.schemas[channel.topic] = schema.name if schema else ""
                out.samples[channel.topic].append(Sample(lt, header_stamp(decoded), decoded))
        except Exception as e:
            if seeking:
                raise
            last = max((s.log_time for v in out.samples.values() for s in v), default=None)
            out.truncated = f"{type(e).__name__}: {e}" + (f" (after log time {last:.3f}s)" if last is not None else "")
    for v in out.samples.values():  # arrival order (stable for equal log times)
        v.sort(key=lambda s: s.log_time)
    return out


def _by_clock(samples: list[Sample], clock: str) -> tuple[list[Sample], np.ndarray, int]:
    """Samples ordered by the configured clock, their times, and how many fell back to log time."""
    ordered = sorted(samples, key=lambda s: s.log_time if clock == "log" or s.stamp is None else s.stamp)
    t, fallback = _clock(ordered, clock)
    return ordered, t, fallback


def _clock(samples: list[Sample], clock: str) -> tuple[np.ndarray, int]:
    """Times per the configured clock; header stamps fall back to log time where absent."""
    if clock == "log":
        return np.array([s.log_time for s in samples]), 0
    fallback = sum(1 for s in samples if s.stamp is None)
    return np.array([s.stamp if s.stamp is not None else s.log_time for s in samples]), fallback


def align_recording(path: Path, cfg: McapConvertConfig) -> dict[str, Any]:
    """Decode and align one recording. Returns arrays and a report, or raises DataError."""
    cams = cfg.cameras
    ref = cfg.reference or next(iter(cams))
    if ref not in cams:
        raise DataError(f"reference camera {ref!r} is not among the cameras {list(cams)}", file=str(cfg.source_path), field="reference")
    topics = sorted({c.topic for c in cams.values()} | {c.info_topic for c in cams.values() if c.info_topic} | {cfg.state.topic}
                    | ({cfg.gripper.topic} if cfg.gripper else set()) | ({cfg.actions.topic.topic} if cfg.actions.topic else set()))
    st = read_recording(path, topics)
    missing = [t for t in topics if not st.samples[t]]
    if missing:
        raise DataError(f"topics {missing} have no messages", file=str(path), field=missing[0])
    report: dict[str, Any] = {"out_of_order_messages": st.out_of_order, "truncated": st.truncated, "clock_fallbacks": {}}

    # clock sanity on the reference camera, in arrival (log-time) order
    t_ref_arrival, fb = _clock(st.samples[cams[ref].topic], cfg.clock)
    d = np.diff(t_ref_arrival)
    jumps = np.nonzero((d < -1e-6) | (d > cfg.max_gap_s))[0]
    if jumps.size:
        i = int(jumps[0])
        raise DataError(
            f"clock jump on topic {cams[ref].topic}: {cfg.clock} time goes from {t_ref_arrival[i]:.3f}s to {t_ref_arrival[i + 1]:.3f}s "
            f"(log time {st.samples[cams[ref].topic][i + 1].log_time:.3f}s; max_gap_s {cfg.max_gap_s})",
            file=str(path), field=cams[ref].topic,
        )
    grid = make_grid(t_ref_arrival, cfg.fps)
    ok = np.ones(len(grid), bool)
    why = np.array([""] * len(grid), dtype=object)
    frames: dict[str, list[bytes | np.ndarray]] = {}
    picks: dict[str, np.ndarray] = {}
    dists: dict[str, np.ndarray] = {}
    areport = AlignReport(grid=len(grid))
    for view, c in cams.items():
        samples, t, fb = _by_clock(st.samples[c.topic], cfg.clock)
        report["clock_fallbacks"][c.topic] = fb
        j, dist = nearest(t, grid)
        dists[view] = dist
        stale = dist > cfg.max_staleness_s
        why[stale & ok] = f"{view}: no frame within {cfg.max_staleness_s}s"
        ok &= ~stale
        picks[view] = j
        st.samples[c.topic] = samples
    state_s, ts, fb = _by_clock(st.samples[cfg.state.topic], cfg.clock)
    report["clock_fallbacks"][cfg.state.topic] = fb
    vecs = [joint_vector(s.value, cfg.state.joints, cfg.state.field) for s in state_s]
    keep = [i for i, v in enumerate(vecs) if v is not None]
    if not keep:
        raise DataError(f"no message on {cfg.state.topic} has all joints {cfg.state.joints}", file=str(path), field=cfg.state.topic)
    state, s_ok = interpolate(ts[keep], np.stack([vecs[i] for i in keep]), grid, cfg.max_staleness_s)
    why[~s_ok & ok] = f"state: no sample within {cfg.max_staleness_s}s"
    ok &= s_ok
    if cfg.gripper is not None:
        g_s, tg, _ = _by_clock(st.samples[cfg.gripper.topic], cfg.clock)
        gv = [joint_vector(s.value, cfg.gripper.joints, cfg.gripper.field) for s in g_s]
        gk = [i for i, v in enumerate(gv) if v is not None]
        if not gk:
            raise DataError(f"no message on {cfg.gripper.topic} has joints {cfg.gripper.joints}", file=str(path), field=cfg.gripper.topic)
        grip, g_ok = hold(tg[gk], np.stack([gv[i] for i in gk]), grid)
        why[~g_ok & ok] = "gripper: no value yet"
        ok &= g_ok
        state = np.concatenate([state, grip], axis=1)
    if cfg.actions.source == "topic":
        a = cfg.actions.topic
        a_s, ta, _ = _by_clock(st.samples[a.topic], cfg.clock)
        av = [joint_vector(s.value, a.joints, a.field) for s in a_s]
        ak = [i for i, v in enumerate(av) if v is not None]
        actions, a_ok = interpolate(ta[ak], np.stack([av[i] for i in ak]), grid, cfg.max_staleness_s)
        why[~a_ok & ok] = "actions: no sample near"
        ok &= a_ok
    # decode the chosen camera frames; an undecodable frame drops its slot
    for view, c in cams.items():
        samples = st.samples[c.topic]
        imgs: list[np.ndarray | None] = []
        for gi, j in enumerate(picks[view]):
            if not ok[gi]:
                imgs.append(None)
                continue
            try:
                imgs.append(decode_image(st.schemas[c.topic], samples[j].value))
            except ValueError as e:
                ok[gi] = False
                why[gi] = f"{view}: {e} (topic {c.topic}, log time {samples[j].log_time:.3f}s)"
                imgs.append(None)
        frames[view] = imgs  # type: ignore[assignment]
    kept = np.nonzero(ok)[0]
    for view in cams:
        used = picks[view][kept]
        areport.duplicated += int(len(used) - len(np.unique(used)))
    areport.kept = int(len(kept))
    areport.dropped = [(float(grid[i] - grid[0]), str(why[i])) for i in np.nonzero(~ok)[0]]
    report["alignment"] = areport.to_json()
    report["grid_t0"] = float(grid[0])
    report["camera_time_error_s"] = {v: {"mean": float(dists[v][kept].mean()), "max": float(dists[v][kept].max())} for v in cams} if len(kept) else {}
    if len(kept) == 0:
        raise DataError("no grid frame has every signal", file=str(path))
    if len(areport.dropped) > cfg.max_dropped_fraction * len(grid):
        raise DataError(f"{len(areport.dropped)} of {len(grid)} frames dropped (max_dropped_fraction {cfg.max_dropped_fraction}); first: {areport.dropped[0][1]}", file=str(path))
    shapes = {v: frames[v][kept[0]].shape for v in cams}  # type: ignore[union-attr]
    for v in cams:
        bad = [int(i) for i in kept if frames[v][i].shape != shapes[v]]  # type: ignore[union-attr]
        if bad:
            raise DataError(f"camera {v} changes image size at frame {bad[0]}", file=str(path), field=cams[v].topic)
    state_k = state[kept].astype(np.float32)
    if cfg.actions.source == "next_state":
        act = np.concatenate([state_k[1:], state_k[-1:]], axis=0)
    else:
        act = actions[kept].astype(np.float32)
    infos = {}
    for v, c in cams.items():
        if c.info_topic:
            s0 = st.samples[c.info_topic][0]
            infos[v] = camera_info(st.schemas[c.info_topic], s0.value)
    arrays = {f"image|{v}": np.stack([frames[v][i] for i in kept]) for v in cams}  # type: ignore[misc]
    arrays |= {"state": state_k, "actions": act, "grid_time": (grid[kept] - grid[0]).astype(np.float64)}
    return {"arrays": arrays, "report": report, "camera_info": infos}


def convert_mcap(cfg: McapConvertConfig) -> dict[str, Any]:
    src = cfg.path(cfg.recordings)
    if not src.exists():
        raise DataError("recordings not found", file=str(src))
    files = sorted(src.glob("*.mcap")) if src.is_dir() else [src]
    if not files:
        raise DataError("no .mcap files", file=str(src))
    out = cfg.path(cfg.output)
    cache = out.with_name(out.name + ".aligned")
    cache.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {}
    converted = reused = 0
    for f in files:
        digest = sha256_file(f)
        key = f"{f.stem}-{digest[:16]}-{CACHE_VERSION}-{_cfg_key(cfg)}"
        entry = cache / f"{key}.json"
        if entry.exists():
            results[f.name] = json.loads(entry.read_text())
            reused += 1
            continue
        try:
            res = align_recording(f, cfg)
            write_npz_atomic(cache / f"{key}.npz", res["arrays"])
            rec = {"file": f.name, "sha256": digest, "status": "ok", "report": res["report"], "camera_info": res["camera_info"], "arrays": f"{key}.npz"}
        except DataError as e:
            rec = {"file": f.name, "sha256": digest, "status": "flagged", "reason": str(e)}
            log.warning("recording flagged: %s", e, extra={"stage": "convert", "episode": f.name})
        write_json_atomic(entry, rec)
        results[f.name] = rec
        converted += 1
    usable = [results[f.name] for f in files if results[f.name]["status"] == "ok"]
    state = {"recordings": [results[f.name] for f in files], "config": cfg.model_dump(mode="json")}
    old = out / "meta" / STATE_FILE
    if old.exists() and json.loads(old.read_text()) == state:
        return {"written": False, "converted": converted, "reused": reused, "episodes": len(usable), "recordings": state["recordings"]}
    _write_dataset(out, cfg, usable, cache, state)
    return {"written": True, "converted": converted, "reused": reused, "episodes": len(usable), "recordings": state["recordings"]}


def _cfg_key(cfg: McapConvertConfig) -> str:
    from ..hashing import sha256_json

    d = cfg.model_dump(mode="json")
    for k in ("recordings", "output", "repo_id", "vcodec", "task"):
        d.pop(k, None)
    return sha256_json(d)[:12]


def _task_for(cfg: McapConvertConfig, stem: str) -> str:
    if isinstance(cfg.task, str):
        return cfg.task
    if stem not in cfg.task:
        raise DataError(f"no task text for recording {stem!r} in `task`", file=str(cfg.source_path), field="task")
    return cfg.task[stem]


def _write_dataset(out: Path, cfg: McapConvertConfig, usable: list[dict], cache: Path, state: dict) -> None:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if not usable:
        raise DataError("no recording could be converted; see the flagged reasons", file=str(cfg.path(cfg.recordings)))
    first = LazyNpz(cache / usable[0]["arrays"])
    dim_s, dim_a = first["state"].shape[1], first["actions"].shape[1]
    names = list(cfg.state.joints) + (list(cfg.gripper.joints) if cfg.gripper else [])
    feats: dict[str, dict] = {}
    for v in cfg.cameras:
        h, w = first[f"image|{v}"].shape[1:3]
        feats[v] = {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channel"]}
    feats["observation.state"] = {"dtype": "float32", "shape": (dim_s,), "names": names}
    feats["action"] = {"dtype": "float32", "shape": (dim_a,), "names": names if cfg.actions.source == "next_state" else list(cfg.actions.topic.joints)}  # type: ignore[union-attr]
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    from lerobot.configs.video import RGBEncoderConfig

    ds = LeRobotDataset.create(cfg.repo_id, fps=int(round(cfg.fps)), features=feats, root=tmp, use_videos=True, rgb_encoder=RGBEncoderConfig(vcodec=cfg.vcodec))
    camera_meta = []
    for ep, rec in enumerate(usable):
        z = LazyNpz(cache / rec["arrays"])
        imgs = {v: z[f"image|{v}"] for v in cfg.cameras}
        st, act = z["state"], z["actions"]
        task = _task_for(cfg, Path(rec["file"]).stem)
        for t in range(len(st)):
            ds.add_frame({**{v: imgs[v][t] for v in cfg.cameras}, "observation.state": st[t], "action": act[t], "task": task})
        ds.save_episode()
        camera_meta.append({"episode_index": ep, "recording": rec["file"], "sha256": rec["sha256"], "camera_info": rec["camera_info"], "report": rec["report"]})
    ds.finalize()
    write_json_atomic(tmp / "meta" / "camera_info.json", {"episodes": camera_meta})
    write_json_atomic(tmp / "meta" / STATE_FILE, state)
    trash = out.with_name(f".{out.name}.old-{os.getpid()}")
    if out.exists():
        os.replace(out, trash)
    os.replace(tmp, out)
    shutil.rmtree(trash, ignore_errors=True)
