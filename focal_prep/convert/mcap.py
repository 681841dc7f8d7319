"""``focal-prep convert mcap``: ROS 2 / Foxglove MCAP recordings, ROS 1 bags and rosbag2
folders -> a LeRobot v3.0 dataset.

One recording (an .mcap file, a ROS 1 .bag file or a rosbag2 folder) is one episode. MCAP
is read with the mcap readers (ROS 2 and protobuf decoders), ROS 1 bags and rosbag2 sqlite
with rosbags (``rosbags_reader.py``); messages are ordered by the configured clock, aligned
on a fixed-fps grid (``align.py``) and written with lerobot's own writer. Recordings are
never modified.

Memory does not grow with a recording's length: a first read keeps only timestamps (and the
small joint-state vectors), the alignment picks one message per grid slot and camera, a
second read copies just those messages' image payloads to disk (``frames.py``), and the
writer decodes them one frame at a time. Third-party output (lerobot's warnings, the video
encoder's logs) goes to ``<output>.aligned/convert.log`` unless asked to show it.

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
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from ..atomic import load_npz, write_json_atomic, write_npz_atomic
from ..config import McapConvertConfig
from ..errors import ConfigError, DataError
from ..hashing import sha256_file
from .align import AlignReport, hold, interpolate, make_grid, nearest, stats
from .calibration import episode_calibration
from .frames import Frames, FrameWriter
from .mcap_messages import (CAMERA_INFO_TYPES, IMAGE_TYPES, JOINT_STATE_TYPES, Sample, Streams, camera_info, header_stamp, image_payload,
                            joint_values, joint_vector)
from .rosbags_reader import RecordingBusy, iter_bag, read_bag, rosbag2_storage

log = logging.getLogger("focal_prep")
CACHE_VERSION = "3"  # 3: frames stored as recorded beside the arrays (streamed conversion)
STATE_FILE = "focal_prep_convert.json"


def read_recording(path: Path, topics: list[str], keep=None) -> Streams:
    """Every message of the wanted topics of one MCAP file, in arrival (log-time) order;
    ``keep(topic, message, seq)`` is what a sample holds of each (default: the decoded message).

    Reads through the summary (counting messages stored out of log-time order); a recording
    without a summary section (a killed recorder) is streamed from its start instead and
    read up to where it breaks, which is reported. ``seeking`` records which, so that a
    second read finds the same messages."""
    try:
        return _read(path, topics, True, keep)
    except Exception as first:  # no usable summary: stream from the start
        out = _read(path, topics, False, keep)
        out.truncated = out.truncated or f"no summary section ({type(first).__name__}: {first})"
        return out


def _iter_mcap(path: Path, topics: list[str], seeking: bool, schemas: dict[str, str], broke: list[str] | None = None) -> Iterator[tuple[str, float, Any]]:
    """(topic, log time s, decoded message) in storage order. Streaming (``seeking`` False), a
    read error ends the iteration and is appended to ``broke``; seeking, it is raised."""
    from mcap.reader import NonSeekingReader, make_reader
    from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoder
    from mcap_ros2.decoder import DecoderFactory as Ros2Decoder

    decoders = [Ros2Decoder(), ProtobufDecoder()]
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=decoders) if seeking else NonSeekingReader(f, decoder_factories=decoders)
        it = reader.iter_decoded_messages(topics=topics, log_time_order=False)
        try:
            for schema, channel, message, decoded in it:
                schemas[channel.topic] = schema.name if schema else ""
                yield channel.topic, message.log_time * 1e-9, decoded
        except Exception as e:
            if seeking or broke is None:
                raise
            broke.append(f"{type(e).__name__}: {e}")


def _read(path: Path, topics: list[str], seeking: bool, keep=None) -> Streams:
    out = Streams({t: [] for t in topics})
    out.seeking = [seeking]
    last_log = -np.inf
    seq = dict.fromkeys(topics, 0)
    broke: list[str] = []
    for topic, lt, decoded in _iter_mcap(path, topics, seeking, out.schemas, broke):
        if lt < last_log:
            out.out_of_order += 1
        last_log = max(last_log, lt)
        out.samples[topic].append(Sample(lt, header_stamp(decoded), keep(topic, decoded, seq[topic]) if keep else decoded, seq[topic]))
        seq[topic] += 1
    if broke:
        last = max((s.log_time for v in out.samples.values() for s in v), default=None)
        out.truncated = broke[0] + (f" (after log time {last:.3f}s)" if last is not None else "")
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


def _recording_format(path: Path) -> str:
    if path.is_dir():
        return "rosbag2 " + rosbag2_storage(path)[0]
    return {".mcap": "mcap", ".bag": "ros1 bag"}.get(path.suffix, path.suffix)


def _read_streams(path: Path, topics: list[str], keep=None) -> Streams:
    """MCAP files (also inside rosbag2 folders) through the mcap readers; ROS 1 bags and
    rosbag2 sqlite folders through rosbags."""
    if path.is_dir():
        storage, files = rosbag2_storage(path)
        if storage != "mcap":
            return read_bag(path, topics, keep)
        out = Streams({t: [] for t in topics})
        offset = dict.fromkeys(topics, 0)
        for f in files:  # a split rosbag2 recording: its files in order
            part = read_recording(f, topics, keep)
            for t in topics:
                for smp in part.samples[t]:
                    smp.seq += offset[t]
                offset[t] += len(part.samples[t])
                out.samples[t] += part.samples[t]
            out.schemas |= part.schemas
            out.out_of_order += part.out_of_order
            out.seeking += part.seeking
            out.truncated = out.truncated or (f"{f.name}: {part.truncated}" if part.truncated else None)
        for v in out.samples.values():
            v.sort(key=lambda s: s.log_time)
        return out
    if path.suffix == ".bag":
        return read_bag(path, topics, keep)
    return read_recording(path, topics, keep)


def _iter_messages(path: Path, topics: list[str], seeking: list[bool]) -> Iterator[tuple[str, float, Any, str]]:
    """The second read: (topic, log time, decoded message, message type) in the order of the
    first one (``Streams.seeking`` says how each MCAP file was read)."""
    schemas: dict[str, str] = {}
    if path.is_dir():
        storage, files = rosbag2_storage(path)
        parts = [iter_bag(path, topics, schemas)] if storage != "mcap" else [_iter_mcap(f, topics, s, schemas, []) for f, s in zip(files, seeking)]
    elif path.suffix == ".bag":
        parts = [iter_bag(path, topics, schemas)]
    else:
        parts = [_iter_mcap(path, topics, seeking[0] if seeking else True, schemas, [])]
    for part in parts:
        for topic, lt, msg in part:
            yield topic, lt, msg, schemas.get(topic, "")


def _check_types(st: Streams, cfg: McapConvertConfig, path: Path) -> None:
    """Every configured topic carries a message type its role can use (else a named error)."""
    roles = {c.topic: ("image", IMAGE_TYPES) for c in cfg.cameras.values()}
    roles |= {c.info_topic: ("camera info", CAMERA_INFO_TYPES) for c in cfg.cameras.values() if c.info_topic}
    for sig in _signals(cfg):
        roles[sig[1].topic] = ("joint state", JOINT_STATE_TYPES)
    for topic, (role, allowed) in roles.items():
        typ = st.schemas.get(topic, "")
        if typ not in allowed:
            raise DataError(f"topic {topic} carries message type {typ!r}, which is not a known {role} type ({', '.join(allowed)})",
                            file=str(path), field=topic)


def _signals(cfg: McapConvertConfig) -> list[tuple[str, Any, str]]:
    """(name, joints config, kind) of every joint signal: continuous ones are interpolated, held ones hold."""
    out = [("state", cfg.state, "continuous")]
    if cfg.gripper is not None:
        out.append(("gripper", cfg.gripper, "held"))
    if cfg.actions.source == "topic":
        out.append(("actions", cfg.actions.topic, "continuous"))
    return out


def _joint_series(st: Streams, sig: Any, clock: str, path: Path) -> tuple[np.ndarray, np.ndarray, int]:
    """Times and vectors of the messages that have all the named joints, and clock fallbacks."""
    samples, t, fb = _by_clock(st.samples[sig.topic], clock)
    vecs = [joint_vector(s.value, sig.joints, sig.field) for s in samples]
    keep = [i for i, v in enumerate(vecs) if v is not None]
    if not keep:
        raise DataError(f"no message on {sig.topic} has all joints {sig.joints}", file=str(path), field=sig.topic)
    return t[keep], np.stack([vecs[i] for i in keep]), fb


def _keeper(cfg: McapConvertConfig):
    """What the first read keeps of each message: nothing of an image (its pixels are read
    on the second pass), the first camera info, the joint values of a joint state."""
    images = {c.topic for c in cfg.cameras.values()}
    infos = {c.info_topic for c in cfg.cameras.values() if c.info_topic}

    def keep(topic: str, msg: Any, seq: int) -> Any:
        if topic in images:
            return None
        if topic in infos:
            return msg if seq == 0 else None
        try:
            return joint_values(msg)
        except Exception:  # not a joint state: _check_types names the topic's type
            return None

    return keep


def align_recording(path: Path, cfg: McapConvertConfig, frames_path: Path | None = None) -> dict[str, Any]:
    """Align one recording and store its chosen frames. Returns arrays, a report, the camera
    infos and ``frames`` (a ``Frames`` reader of the store), or raises DataError.

    Each kept slot describes the instant its reference frame was acquired: every other
    signal is sampled at that acquisition time (see ``align.py``). The frames go to
    ``frames_path`` (a temporary file when None), never into memory all at once."""
    cams = cfg.cameras
    ref = cfg.reference or next(iter(cams))
    if ref not in cams:
        raise DataError(f"reference camera {ref!r} is not among the cameras {list(cams)}", file=str(cfg.source_path), field="reference")
    topics = sorted({c.topic for c in cams.values()} | {c.info_topic for c in cams.values() if c.info_topic}
                    | {sig.topic for _, sig, _ in _signals(cfg)})
    try:
        st = _read_streams(path, topics, _keeper(cfg))
    except DataError:
        raise
    except Exception as e:  # any reader failure is a bad recording: named, and the others go on
        raise DataError(f"recording cannot be read ({type(e).__name__}: {e})", file=str(path)) from None
    missing = [t for t in topics if not st.samples[t]]
    if missing:
        raise DataError(f"topics {missing} have no messages", file=str(path), field=missing[0])
    _check_types(st, cfg, path)
    report: dict[str, Any] = {"format": _recording_format(path), "out_of_order_messages": st.out_of_order, "truncated": st.truncated,
                              "clock": cfg.clock, "clock_fallbacks": {}}

    # clock sanity on the reference camera, in arrival (log-time) order
    t_ref_arrival, _ = _clock(st.samples[cams[ref].topic], cfg.clock)
    d = np.diff(t_ref_arrival)
    jumps = np.nonzero((d < -1e-6) | (d > cfg.max_gap_s))[0]
    if jumps.size:
        i = int(jumps[0])
        raise DataError(
            f"clock jump on topic {cams[ref].topic}: {cfg.clock} time goes from {t_ref_arrival[i]:.3f}s to {t_ref_arrival[i + 1]:.3f}s "
            f"(log time {st.samples[cams[ref].topic][i + 1].log_time:.3f}s; max_gap_s {cfg.max_gap_s})",
            file=str(path), field=cams[ref].topic,
        )
    grid = make_grid(t_ref_arrival, cfg.fps, cfg.max_staleness_s)
    ok = np.ones(len(grid), bool)
    why = np.array([""] * len(grid), dtype=object)
    picks: dict[str, np.ndarray] = {}
    cam_times: dict[str, np.ndarray] = {}

    def drop(bad: np.ndarray, reason: str) -> None:
        why[bad & ok] = reason
        ok[bad] = False

    # the reference camera picks a frame per grid slot; its acquisition time is the slot's instant
    order = [ref] + [v for v in cams if v != ref]
    for view in order:
        c = cams[view]
        samples, t, fb = _by_clock(st.samples[c.topic], cfg.clock)
        report["clock_fallbacks"][c.topic] = fb
        st.samples[c.topic] = samples
        j, dist = nearest(t, grid if view == ref else acq)
        if view == ref:
            acq = t[j]
        drop(dist > cfg.max_staleness_s, f"{view}: no frame within {cfg.max_staleness_s}s")
        picks[view], cam_times[view] = j, t[j]

    signals: dict[str, dict[str, Any]] = {}
    values: dict[str, np.ndarray] = {}
    state_at_grid = None
    for name, sig, kind in _signals(cfg):
        ts, vs, fb = _joint_series(st, sig, cfg.clock, path)
        report["clock_fallbacks"][sig.topic] = report["clock_fallbacks"].get(sig.topic, 0) + fb
        gap = nearest(ts, acq)[1]  # how far the nearest real sample is from the slot's instant
        if kind == "continuous":
            values[name], s_ok = interpolate(ts, vs, acq, cfg.max_staleness_s)
            drop(~s_ok, f"{name}: no sample within {cfg.max_staleness_s}s")
            stale = int((~s_ok).sum())
            if name == "state":
                state_at_grid = interpolate(ts, vs, grid, cfg.max_staleness_s)[0]
        else:
            values[name], h_ok, age = hold(ts, vs, acq)
            drop(~h_ok, f"{name}: no value yet")
            stale = int((h_ok & (age > cfg.max_staleness_s)).sum())  # held longer than the tolerance: reported only
            gap = np.where(h_ok, age, 0.0)
        signals[name] = {"topic": sig.topic, "kind": kind, "clock_fallbacks": fb, "stale": stale, "sample_gap_s": gap}

    # the second read: store the chosen frames; an undecodable frame drops its slot
    tmp_frames = frames_path is None
    if tmp_frames:
        import tempfile

        fd, name = tempfile.mkstemp(suffix=".frames")
        os.close(fd)
        frames_path = Path(name)
    try:
        writer = _store_frames(path, cfg, st, picks, ok, why, frames_path)
    except BaseException:
        frames_path.unlink(missing_ok=True)
        raise
    kept = np.nonzero(ok)[0]
    areport = AlignReport(grid=len(grid), kept=int(len(kept)))
    for view in cams:
        used = picks[view][kept]
        areport.duplicated += int(len(used) - len(np.unique(used)))
    areport.dropped = [(float(grid[i] - grid[0]), str(why[i])) for i in np.nonzero(~ok)[0]]
    report["alignment"] = areport.to_json()
    report["grid_t0"] = float(grid[0])
    try:
        if len(kept) == 0:
            raise DataError("no grid frame has every signal", file=str(path))
        report |= _timing_report(cfg, ref, grid[kept], acq[kept], {v: cam_times[v][kept] for v in cams},
                                 values["state"][kept], state_at_grid[kept] if state_at_grid is not None else None,
                                 {n: s | {"sample_gap_s": stats(s["sample_gap_s"][kept])} for n, s in signals.items()})
        if len(areport.dropped) > cfg.max_dropped_fraction * len(grid):
            raise DataError(f"{len(areport.dropped)} of {len(grid)} frames dropped (max_dropped_fraction {cfg.max_dropped_fraction}); first: {areport.dropped[0][1]}", file=str(path))
        for v in cams:
            shapes = writer.index[v]["shape"][kept]
            bad = np.nonzero((shapes != shapes[0]).any(axis=1))[0]
            if bad.size:
                raise DataError(f"camera {v} changes image size at frame {int(bad[0])}", file=str(path), field=cams[v].topic)
    except BaseException:
        frames_path.unlink(missing_ok=True)
        raise
    state = values["state"]
    if "gripper" in values:
        state = np.concatenate([state, values["gripper"]], axis=1)
    state_k = state[kept].astype(np.float32)
    if cfg.actions.source == "next_state":
        act = np.concatenate([state_k[1:], state_k[-1:]], axis=0)
    else:
        act = values["actions"][kept].astype(np.float32)
    infos = {}
    for v, c in cams.items():
        if c.info_topic:
            s0 = min((s for s in st.samples[c.info_topic] if s.value is not None), key=lambda s: s.seq)
            infos[v] = camera_info(st.schemas[c.info_topic], s0.value)
    arrays = writer.arrays(kept)
    arrays |= {"state": state_k, "actions": act, "grid_time": (grid[kept] - grid[0]).astype(np.float64),
               "acquisition_time": acq[kept].astype(np.float64)}
    return {"arrays": arrays, "report": report, "camera_info": infos, "frames": Frames(frames_path, arrays, owned=tmp_frames)}


def _store_frames(path: Path, cfg: McapConvertConfig, st: Streams, picks: dict[str, np.ndarray], ok: np.ndarray, why: np.ndarray,
                  out: Path) -> FrameWriter:
    """Read the recording again and copy the payload of each kept slot's chosen frame per
    camera into ``out``; a frame that does not decode drops its slots (``ok``, ``why``)."""
    cams = cfg.cameras
    wanted: dict[str, dict[int, list[tuple[str, list[int]]]]] = {}
    for view, c in cams.items():
        samples = st.samples[c.topic]
        by_seq: dict[int, list[int]] = {}
        for gi in np.nonzero(ok)[0]:
            by_seq.setdefault(samples[picks[view][gi]].seq, []).append(int(gi))
        for seq, slots in by_seq.items():
            wanted.setdefault(c.topic, {}).setdefault(seq, []).append((view, slots))
    writer = FrameWriter(out, list(cams), len(ok))
    left = sum(len(v) for v in wanted.values())
    seq = dict.fromkeys(wanted, 0)
    try:
        for topic, lt, msg, schema in _iter_messages(path, sorted(wanted), st.seeking):
            k = seq[topic]
            seq[topic] += 1
            todo = wanted[topic].pop(k, None)
            if todo is None:
                continue
            try:
                kind, shape, payload = image_payload(schema, msg)
                for view, slots in todo:
                    writer.put(view, slots, k, kind, shape, payload)
            except ValueError as e:
                for view, slots in todo:
                    ok[slots] = False
                    why[slots] = f"{view}: {e} (topic {topic}, log time {lt:.3f}s)"
            left -= 1
            if not left:
                break
    except DataError:
        raise
    except Exception as e:
        raise DataError(f"recording cannot be read a second time ({type(e).__name__}: {e})", file=str(path)) from None
    finally:
        writer.close()
    if left:
        raise DataError(f"{left} frames chosen on the first read were not found on the second (was the recording changed while it was converted?)",
                        file=str(path))
    return writer


def _timing_report(cfg: McapConvertConfig, ref: str, grid: np.ndarray, acq: np.ndarray, cam_t: dict[str, np.ndarray],
                   state: np.ndarray, state_at_grid: np.ndarray | None, signals: dict[str, dict]) -> dict[str, Any]:
    """Timing figures over the kept frames: how far each frame's acquisition is from its grid
    time, how much the state would have differed had it been sampled at the grid time
    instead, per-signal sample gaps, and the per-frame skew between cameras."""
    skew = {v: cam_t[v] - acq for v in cam_t if v != ref}
    worst = np.max(np.abs(np.stack(list(skew.values()))), axis=0) if skew else np.zeros(len(acq))
    flagged = np.nonzero(worst > cfg.max_camera_skew_s)[0]
    return {
        "sampled_at": f"reference camera {ref!r} acquisition time ({cfg.clock} clock)",
        "acquisition_minus_grid_s": stats(acq - grid),
        "state_grid_vs_stamp": stats(state - state_at_grid) if state_at_grid is not None else None,
        "signals": signals,
        "camera_time_error_s": {ref: stats(acq - grid)} | {v: stats(s) for v, s in skew.items()},
        "camera_skew": {
            "reference": ref, "max_camera_skew_s": cfg.max_camera_skew_s, "max_s": float(worst.max()) if len(worst) else 0.0,
            "flagged_frames": [int(i) for i in flagged],
            "per_frame_s": {v: [round(float(x), 6) for x in s] for v, s in skew.items()},
        },
    }


def find_recordings(src: Path) -> list[Path]:
    """The recordings a ``recordings`` path names: an .mcap or .bag file, a rosbag2 folder
    (with ``metadata.yaml``), or a folder of those (sorted by name)."""
    if not src.exists():
        raise DataError("recordings not found", file=str(src))
    if src.is_file() or (src / "metadata.yaml").is_file():
        return [src]
    found = sorted(p for p in src.iterdir() if (p.is_file() and p.suffix in (".mcap", ".bag")) or (p / "metadata.yaml").is_file())
    if not found:
        raise DataError("no .mcap or .bag files and no rosbag2 folders (with metadata.yaml)", file=str(src))
    return found


def recording_digest(path: Path) -> str:
    """SHA-256 of a recording file, or of a rosbag2 folder's files (names and contents)."""
    if path.is_file():
        return sha256_file(path)
    from ..hashing import sha256_json

    return sha256_json({str(p.relative_to(path)): sha256_file(p) for p in sorted(path.rglob("*")) if p.is_file()})


def recording_name(path: Path) -> str:
    """The recording's key for ``task``: a file's stem, a rosbag2 folder's name."""
    return path.name if path.is_dir() else path.stem


def convert_mcap(cfg: McapConvertConfig, show_third_party: bool = False) -> dict[str, Any]:
    """Convert every recording; ``show_third_party`` leaves lerobot's and the encoder's
    output on the terminal instead of ``<output>.aligned/convert.log``."""
    from ..third_party_output import third_party_output

    src = cfg.path(cfg.recordings)
    files = find_recordings(src)
    out = cfg.path(cfg.output)
    cache = out.with_name(out.name + ".aligned")
    try:
        cache.mkdir(parents=True, exist_ok=True)
    except OSError as e:  # a parent is a regular file, or not writable
        raise ConfigError(f"{cfg.source_path}: output {out} cannot be written here: {e.strerror or e}") from None
    with third_party_output(None if show_third_party else cache / "convert.log"):
        return _convert(cfg, files, out, cache)


def _convert(cfg: McapConvertConfig, files: list[Path], out: Path, cache: Path) -> dict[str, Any]:
    results: dict[str, Any] = {}
    converted = reused = 0
    for f in files:
        try:
            digest = recording_digest(f)
        except OSError as e:
            digest = ""
            rec = {"file": f.name, "sha256": digest, "status": "flagged", "reason": str(DataError(f"unreadable ({e})", file=str(f)))}
            log.warning("recording flagged: %s", rec["reason"], extra={"stage": "convert", "episode": f.name})
            results[f.name] = rec
            continue
        key = f"{recording_name(f)}-{digest[:16]}-{CACHE_VERSION}-{_cfg_key(cfg)}"
        entry = cache / f"{key}.json"
        if entry.exists():
            results[f.name] = json.loads(entry.read_text())
            reused += 1
            continue
        part = cache / f".{key}.frames.tmp-{os.getpid()}"
        try:
            res = align_recording(f, cfg, frames_path=part)
            write_npz_atomic(cache / f"{key}.npz", res["arrays"])
            os.replace(part, cache / f"{key}.frames")  # the entry (written last) is what makes the episode cached
            rec = {"file": f.name, "name": recording_name(f), "sha256": digest, "status": "ok", "report": res["report"], "camera_info": res["camera_info"],
                   "arrays": f"{key}.npz", "frames": f"{key}.frames"}
        except DataError as e:
            part.unlink(missing_ok=True)
            rec = {"file": f.name, "sha256": digest, "status": "flagged", "reason": str(e)}
            log.warning("recording flagged: %s", e, extra={"stage": "convert", "episode": f.name})
            if isinstance(e, RecordingBusy):  # still being written: try again next time
                results[f.name] = rec
                converted += 1
                continue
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
    """Write the LeRobot dataset from the cached episodes, one frame in memory at a time."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if not usable:
        raise DataError("no recording could be converted; see the flagged reasons", file=str(cfg.path(cfg.recordings)))
    first = load_npz(cache / usable[0]["arrays"])
    dim_s, dim_a = first["state"].shape[1], first["actions"].shape[1]
    first_frames = Frames(cache / usable[0]["frames"], first)
    names = list(cfg.state.joints) + (list(cfg.gripper.joints) if cfg.gripper else [])
    feats: dict[str, dict] = {}
    for v in cfg.cameras:
        h, w = first_frames.shape(v)
        feats[v] = {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channel"]}
    feats["observation.state"] = {"dtype": "float32", "shape": (dim_s,), "names": names}
    feats["acquisition_time"] = {"dtype": "float64", "shape": (1,), "names": None}  # the reference frame's true time (s, recording clock)
    feats["action"] = {"dtype": "float32", "shape": (dim_a,), "names": names if cfg.actions.source == "next_state" else list(cfg.actions.topic.joints)}  # type: ignore[union-attr]
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    from lerobot.configs.video import RGBEncoderConfig

    # fps is an integer (the config refuses what LeRobot cannot store): the grid, info.json, the videos and i/fps agree
    ds = LeRobotDataset.create(cfg.repo_id, fps=int(cfg.fps), features=feats, root=tmp, use_videos=True, rgb_encoder=RGBEncoderConfig(vcodec=cfg.vcodec))
    camera_meta = []
    for ep, rec in enumerate(usable):
        z = load_npz(cache / rec["arrays"])  # per-frame numbers only: the frames stay on disk
        st, act, acq = z["state"], z["actions"], z["acquisition_time"]
        task = _task_for(cfg, rec["name"])
        for t, imgs in enumerate(Frames(cache / rec["frames"], z).iter(list(cfg.cameras))):
            ds.add_frame({**imgs, "observation.state": st[t], "action": act[t], "acquisition_time": acq[t : t + 1], "task": task})
        ds.save_episode()
        camera_meta.append({"episode_index": ep, "recording": rec["file"], "sha256": rec["sha256"],
                            "camera_info": episode_calibration(rec["camera_info"], cfg.cameras), "report": rec["report"]})
    ds.finalize()
    write_json_atomic(tmp / "meta" / "camera_info.json", {"episodes": camera_meta})
    write_json_atomic(tmp / "meta" / STATE_FILE, state)
    trash = out.with_name(f".{out.name}.old-{os.getpid()}")
    if out.exists():
        os.replace(out, trash)
    os.replace(tmp, out)
    shutil.rmtree(trash, ignore_errors=True)
