"""Read-only access to local LeRobot datasets: v3.0, v2.1 and v2.0.

``DatasetSource.episodes()`` builds the episode index (length, fps, task text, cameras and
image sizes, a content fingerprint per episode). ``DatasetSource.frames()`` decodes one
camera of one whole episode in a single batched pass (or only the frames asked for). The
dataset folder is never written.

Layouts:
- v3.0: many episodes per ``data/chunk-*/file-*.parquet`` and per video file; episode
  metadata in ``meta/episodes/`` (parquet, read with pyarrow as
  ``lerobot.datasets.LeRobotDatasetMetadata`` reads it: indexing a dataset imports neither
  lerobot nor torch).
- v2.1: one parquet and one mp4 per camera per episode, ``meta/episodes.jsonl``.
- v2.0 (openpi's LIBERO): one parquet per episode with images embedded as PNG bytes.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import DataError
from ..hashing import FileHashCache, sha256_bytes, sha256_json
from . import decode

SUPPORTED_VERSIONS = ("v3.0", "v2.1", "v2.0")
# Columns that every LeRobot frame row has and that are not data features.
INDEX_COLUMNS = ("episode_index", "frame_index", "index", "timestamp", "task_index")


@dataclass(frozen=True)
class CameraInfo:
    key: str
    height: int
    width: int
    storage: str  # "video" (mp4) or "image" (bytes embedded in parquet)


@dataclass(frozen=True)
class EpisodeInfo:
    """One demonstration as the source stores it (picklable, so workers can receive it)."""

    episode_index: int
    length: int
    fps: float
    task: str
    global_from: int  # the source's global `index` of frame 0
    cameras: dict[str, CameraInfo]
    fingerprint: str
    data_file: str
    video_files: dict[str, tuple[str, float, float]] = field(default_factory=dict)  # key -> (path, from_s, to_s)

    def summary(self) -> dict[str, Any]:
        return {
            "episode_index": self.episode_index,
            "length": self.length,
            "fps": self.fps,
            "task": self.task,
            "global_from": self.global_from,
            "cameras": {k: [c.height, c.width] for k, c in self.cameras.items()},
            "fingerprint": self.fingerprint,
        }


def _detect_version(root: Path) -> str:
    if not root.exists():
        raise DataError("dataset folder does not exist", file=str(root))
    info_path = root / "meta" / "info.json"
    if not info_path.exists():
        raise DataError("not a LeRobot dataset: meta/info.json is missing", file=str(info_path))
    try:
        info = json.loads(info_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(f"invalid JSON: {e}", file=str(info_path)) from None
    if not isinstance(info, dict):
        raise DataError(f"expected a JSON object, got {type(info).__name__}", file=str(info_path))
    version = info.get("codebase_version")
    if version not in SUPPORTED_VERSIONS:
        raise DataError(
            f"unknown codebase_version {version!r}; supported: {', '.join(SUPPORTED_VERSIONS)}",
            file=str(info_path),
            field="codebase_version",
        )
    for key, kind in (("fps", (int, float)), ("features", dict)):
        if not isinstance(info.get(key), kind) or isinstance(info.get(key), bool):
            raise DataError("missing or not a " + ("number" if key == "fps" else "mapping"), file=str(info_path), field=key)
    return version


def open_source(root: str | Path, fmt: str = "auto", tolerance_s: float = 1e-3, repo_id: str = "local/dataset", video_backend: str = "pyav",
                hash_cache: Path | None = None) -> "DatasetSource":
    root = Path(root)
    version = _detect_version(root)
    if fmt != "auto" and fmt != version:
        raise DataError(f"config says format {fmt!r} but the dataset is {version!r}", file=str(root / "meta/info.json"))
    return DatasetSource(root, version, tolerance_s, repo_id, video_backend, hash_cache)


def source_for(config) -> "DatasetSource":
    """The source a run config names (file hashes cached under its output root)."""
    d = config.dataset
    cache = config.path(config.output_root) / "cache" / "file_hashes.json"
    return open_source(config.path(d.root), d.format, d.timestamp_tolerance_s, d.repo_id, d.video_backend, cache)


class DatasetSource:
    """Episode index and frame access for one local LeRobot dataset."""

    def __init__(self, root: Path, version: str, tolerance_s: float, repo_id: str, video_backend: str = "pyav", hash_cache: Path | None = None) -> None:
        if video_backend == "auto":
            video_backend = "torchcodec" if decode.torchcodec_available() else "pyav"
        self.video_backend = video_backend
        self.root = Path(root)
        self.version = version
        self.tolerance_s = tolerance_s
        self.repo_id = repo_id
        self.info = json.loads((self.root / "meta" / "info.json").read_text())
        self.fps = float(self.info["fps"])
        self.features: dict[str, dict] = self.info["features"]
        self._hash = FileHashCache(hash_cache)

    # ------------------------------------------------------------------ metadata
    @property
    def camera_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f.get("dtype") in ("video", "image")]

    def camera(self, key: str) -> CameraInfo:
        if key not in self.features:
            raise DataError(
                f"camera key {key!r} is not in the dataset; it has {self.camera_keys}",
                file=str(self.root / "meta/info.json"),
                field=key,
            )
        f = self.features[key]
        if f.get("dtype") not in ("video", "image"):
            raise DataError(f"feature {key!r} is {f.get('dtype')!r}, not an image", file=str(self.root / "meta/info.json"), field=key)
        names = f.get("names") or ["height", "width", "channel"]
        shape = f["shape"]
        dims = dict(zip(names, shape))
        h, w = int(dims.get("height", shape[0])), int(dims.get("width", shape[1]))
        return CameraInfo(key, h, w, f["dtype"])

    def identity(self) -> dict[str, Any]:
        return {
            "repo_id": self.repo_id,
            "codebase_version": self.version,
            "fps": self.fps,
            "info_json_sha256": self._hash(self.root / "meta/info.json"),
        }

    # ------------------------------------------------------------------ episode index
    def episodes(self) -> list[EpisodeInfo]:
        eps = self._episodes_v3() if self.version == "v3.0" else self._episodes_v2()
        self._hash.save()
        return eps

    def _cameras(self) -> dict[str, CameraInfo]:
        return {k: self.camera(k) for k in self.camera_keys}

    def _episodes_v2(self) -> list[EpisodeInfo]:
        meta = self.root / "meta"
        eps_path = meta / "episodes.jsonl"
        tasks_path = meta / "tasks.jsonl"
        for p in (eps_path, tasks_path):
            if not p.exists():
                raise DataError("missing metadata file", file=str(p))
        chunks_size = int(self.info.get("chunks_size", 1000))
        cams = self._cameras()
        out: list[EpisodeInfo] = []
        global_from = 0
        for line_no, line in enumerate(eps_path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            rec = json.loads(line)
            ep = int(rec["episode_index"])
            length = int(rec["length"])
            tasks = rec.get("tasks") or []
            chunk = ep // chunks_size
            data_file = self.root / self.info["data_path"].format(episode_chunk=chunk, episode_index=ep)
            if not data_file.exists():
                raise DataError("episode data file is missing", file=str(data_file), episode=ep)
            videos = {}
            parts = [self._hash(data_file)]
            for key, cam in cams.items():
                if cam.storage == "video":
                    vp = self.root / self.info["video_path"].format(episode_chunk=chunk, video_key=key, episode_index=ep)
                    if not vp.exists():
                        raise DataError("episode video is missing", file=str(vp), episode=ep, field=key)
                    videos[key] = (str(vp), 0.0, length / self.fps)
                    parts.append(self._hash(vp))
            out.append(
                EpisodeInfo(
                    episode_index=ep,
                    length=length,
                    fps=self.fps,
                    task=tasks[0] if tasks else "",
                    global_from=global_from,
                    cameras=cams,
                    fingerprint=sha256_json({"version": self.version, "files": parts}),
                    data_file=str(data_file),
                    video_files=videos,
                )
            )
            global_from += length
        return sorted(out, key=lambda e: e.episode_index)

    def _episodes_v3(self) -> list[EpisodeInfo]:
        rows = self._v3_episode_rows()
        cams = self._cameras()
        non_image = [c for c in self.features if self.features[c].get("dtype") not in ("video", "image")]
        embedded = [k for k, c in cams.items() if c.storage != "video"]
        data_files = {int(r["episode_index"]): self.root / self._v3_path("data_path", r, "data") for r in rows}
        video_files = {(int(r["episode_index"]), k): self.root / self._v3_path("video_path", r, f"videos/{k}", video_key=k)
                       for r in rows for k, c in cams.items() if c.storage == "video"}
        # one pass per data file: each episode's rows (and embedded images) hashed on their own
        row_digests: dict[int, list[str]] = {}
        by_file: dict[str, list[int]] = {}
        for ep, data_file in data_files.items():
            if not data_file.exists():
                raise DataError("episode data file is missing", file=str(data_file), episode=ep)
            by_file.setdefault(str(data_file), []).append(ep)
        for path, eps in by_file.items():  # cached like file hashes: a warm plan reads no data file
            what = "rows:" + sha256_json([sorted(eps), non_image, embedded])
            pairs = self._hash.derived(Path(path), what, lambda path=path, eps=eps: sorted(
                [ep, d] for ep, d in self._episode_row_digests(Path(path), eps, non_image, embedded).items()))
            row_digests |= {int(ep): list(d) for ep, d in pairs}
        # one demux per video file: each episode's packets hashed on their own
        video_ranges: dict[str, list[tuple[int, str, float, float]]] = {}
        for rec in rows:
            ep = int(rec["episode_index"])
            for k, cam in cams.items():
                if cam.storage == "video":
                    vp = video_files[(ep, k)]
                    if not vp.exists():
                        raise DataError("episode video is missing", file=str(vp), episode=ep, field=k)
                    video_ranges.setdefault(str(vp), []).append((ep, k, float(rec[f"videos/{k}/from_timestamp"]), float(rec[f"videos/{k}/to_timestamp"])))
        video_digests: dict[tuple[int, str], str] = {}
        for vp, items in video_ranges.items():
            digests = self._hash.derived(Path(vp), "packets:" + sha256_json([[f, t] for _, _, f, t in items]),
                                         lambda vp=vp, items=items: decode.packet_digests(vp, [(f, t) for _, _, f, t in items]))
            for (ep, k, _, _), d in zip(items, digests):
                video_digests[(ep, k)] = d
        out = []
        for rec in rows:
            ep = int(rec["episode_index"])
            parts: list[str] = list(row_digests[ep])
            videos = {}
            for k, cam in cams.items():
                if cam.storage == "video":
                    f, t = float(rec[f"videos/{k}/from_timestamp"]), float(rec[f"videos/{k}/to_timestamp"])
                    videos[k] = (str(video_files[(ep, k)]), f, t)
                    parts.append(f"{k}:{video_digests[(ep, k)]}:{t - f:.6f}")
            tasks = rec.get("tasks") or []
            out.append(
                EpisodeInfo(
                    episode_index=ep,
                    length=int(rec["length"]),
                    fps=self.fps,
                    task=tasks[0] if tasks else "",
                    global_from=int(rec["dataset_from_index"]),
                    cameras=cams,
                    fingerprint=sha256_json({"version": self.version, "parts": parts}),
                    data_file=str(data_files[ep]),
                    video_files=videos,
                )
            )
        return sorted(out, key=lambda e: e.episode_index)

    def _v3_episode_rows(self) -> list[dict[str, Any]]:
        """The per-episode rows of ``meta/episodes/chunk-*/file-*.parquet`` (the columns that
        locate an episode's data and videos; never the ``stats/*`` ones), read with pyarrow.

        This is the metadata ``lerobot.datasets.LeRobotDatasetMetadata`` loads, read without
        importing lerobot (and through it torch): planning, ``status`` and ``--dry-run`` stay
        light. ``meta/tasks.parquet`` is opened too, so that a damaged one is named here."""
        meta = self.root / "meta"
        tasks = meta / "tasks.parquet"
        for p in (tasks,):
            try:
                pq.read_metadata(p)
            except FileNotFoundError:
                raise DataError("missing metadata file", file=str(p)) from None
            except Exception as e:  # pyarrow raises ArrowInvalid, OSError, ...
                raise DataError(f"not a readable parquet file: {type(e).__name__}: {e}", file=str(p)) from None
        paths = sorted((meta / "episodes").glob("*/*.parquet"))
        if not paths:
            raise DataError("no episode metadata (meta/episodes/chunk-*/file-*.parquet)", file=str(meta / "episodes"))
        video_keys = [k for k, f in self.features.items() if f.get("dtype") == "video"]
        want = ["episode_index", "tasks", "length", "dataset_from_index", "data/chunk_index", "data/file_index",
                *[f"videos/{k}/{c}" for k in video_keys for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]]
        rows: list[dict[str, Any]] = []
        for p in paths:
            try:
                names = pq.read_schema(p).names
                missing = [c for c in want if c not in names and c != "tasks"]
                if missing:
                    raise DataError(f"episode metadata lacks columns {missing}", file=str(p), field=missing[0])
                rows += pq.ParquetFile(p).read(columns=[c for c in want if c in names]).to_pylist()  # not read_table: that imports pandas
            except DataError:
                raise
            except Exception as e:  # pyarrow raises ArrowInvalid, OSError, ...
                raise DataError(f"not a readable parquet file: {type(e).__name__}: {e}", file=str(p)) from None
        seen: set[int] = set()
        for r in rows:
            ep = r["episode_index"]
            if ep is None or r["length"] is None or r["dataset_from_index"] is None:
                raise DataError("episode metadata row with an empty episode_index, length or dataset_from_index", file=str(meta / "episodes"), episode=ep)
            if ep in seen:
                raise DataError("episode listed twice in the episode metadata", file=str(meta / "episodes"), episode=int(ep))
            seen.add(ep)
        return rows

    def _v3_path(self, template: str, rec: dict[str, Any], prefix: str, **extra: Any) -> str:
        """An episode's data or video file, from info.json's path template and its chunk and
        file indices (as ``LeRobotDatasetMetadata.get_data_file_path`` builds it)."""
        fmt = self.info.get(template)
        if not isinstance(fmt, str):
            raise DataError(f"info.json has no {template}", file=str(self.root / "meta/info.json"), field=template)
        chunk, file = rec.get(f"{prefix}/chunk_index"), rec.get(f"{prefix}/file_index")
        if chunk is None or file is None:
            raise DataError(f"no {prefix}/chunk_index or file_index for this episode", file=str(self.root / "meta/episodes"),
                            episode=int(rec["episode_index"]), field=f"{prefix}/chunk_index")
        try:
            return fmt.format(chunk_index=int(chunk), file_index=int(file), **extra)
        except (KeyError, IndexError, ValueError) as e:
            raise DataError(f"info.json's {template} {fmt!r} cannot be filled ({type(e).__name__}: {e})", file=str(self.root / "meta/info.json"), field=template) from None

    def _episode_row_digests(self, data_file: Path, eps: list[int], non_image: list[str], embedded: list[str]) -> dict[int, list[str]]:
        """Per episode of one data file: the hash of its rows (and of each embedded camera)."""
        try:
            tbl = pq.ParquetFile(data_file).read(columns=list(dict.fromkeys([*non_image, *embedded, "episode_index"])))
        except (pa.ArrowException, OSError) as e:
            raise DataError(f"unreadable parquet: {e}", file=str(data_file)) from None
        ep_col = tbl["episode_index"].to_numpy()
        order = np.argsort(ep_col, kind="stable")
        sorted_eps = ep_col[order]
        out: dict[int, list[str]] = {}
        for ep in eps:
            lo, hi = np.searchsorted(sorted_eps, ep, "left"), np.searchsorted(sorted_eps, ep, "right")
            part = tbl.take(pa.array(order[lo:hi]))
            digests = [sha256_bytes(_ipc_bytes(part.select(non_image).combine_chunks()))]
            digests += [sha256_bytes(_ipc_bytes(part.select([k]).combine_chunks())) for k in embedded]
            out[ep] = digests
        return out

    # ------------------------------------------------------------------ per-episode data
    def table(self, ep: EpisodeInfo, columns: list[str] | None = None) -> pa.Table:
        """The episode's rows (non-image columns unless named), sorted by frame_index, checked."""
        if columns is None:
            columns = [c for c in self.features if self.features[c].get("dtype") not in ("video", "image")]
        columns = list(dict.fromkeys([*columns, "episode_index", "frame_index"]))
        schema_names = pq.read_schema(ep.data_file).names
        missing = [c for c in columns if c not in schema_names]
        if missing:
            raise DataError(f"columns {missing} are missing", file=ep.data_file, episode=ep.episode_index)
        tbl = pq.read_table(ep.data_file, columns=columns)
        tbl = tbl.filter(pa.compute.equal(tbl["episode_index"], ep.episode_index))
        tbl = tbl.sort_by("frame_index")
        return tbl

    def check_rows(self, ep: EpisodeInfo) -> None:
        """Frame indices are 0..T-1, timestamps agree with fps, and float features (state,
        actions) hold no NaN or Inf (a stage or a trainer would read them)."""
        if ep.length == 0:
            raise DataError("episode has zero frames", file=ep.data_file, episode=ep.episode_index)
        floats = [k for k, f in self.features.items() if str(f.get("dtype", "")).startswith("float") and k != "timestamp"]
        tbl = self.table(ep, ["frame_index", "timestamp", *floats])
        fi = tbl["frame_index"].to_numpy()
        if len(fi) != ep.length:
            raise DataError(f"metadata says {ep.length} frames but the data has {len(fi)}", file=ep.data_file, episode=ep.episode_index)
        bad = np.nonzero(fi != np.arange(len(fi)))[0]
        if bad.size:
            raise DataError(f"frame_index is not 0..{len(fi) - 1} (found {int(fi[bad[0]])})", file=ep.data_file, episode=ep.episode_index, frame=int(bad[0]))
        ts = tbl["timestamp"].to_numpy().astype(np.float64).reshape(-1)
        for key in ["timestamp", *floats]:
            vals = ts if key == "timestamp" else self.column_values(tbl, key, ep)
            finite = np.isfinite(vals.reshape(len(vals), -1)).all(axis=1)
            if not finite.all():
                f = int(np.nonzero(~finite)[0][0])
                raise DataError("value is NaN or Inf", file=ep.data_file, episode=ep.episode_index, frame=f, field=key)
        err = np.abs(ts - fi / ep.fps)
        bad = np.nonzero(err > self.tolerance_s)[0]
        if bad.size:
            f = int(bad[0])
            raise DataError(
                f"timestamp {ts[f]:.6f}s disagrees with fps {ep.fps} (expected {f / ep.fps:.6f}s, tolerance {self.tolerance_s}s)",
                file=ep.data_file, episode=ep.episode_index, frame=f, field="timestamp",
            )

    @staticmethod
    def column_values(tbl: pa.Table, key: str, ep: EpisodeInfo) -> np.ndarray:
        """A numeric (scalar or fixed-size list) column as a float64 array (T, ...)."""
        col = tbl[key].combine_chunks()
        if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type):
            flat = col.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
            return flat.reshape(len(col), -1) if len(col) else flat.reshape(0, 0)
        return col.to_numpy(zero_copy_only=False).astype(np.float64)

    def column(self, ep: EpisodeInfo, key: str) -> np.ndarray:
        tbl = self.table(ep, [key])
        col = tbl[key]
        try:
            return np.stack([np.asarray(v, dtype=np.float64) for v in col.to_pylist()])
        except Exception as e:
            raise DataError(f"cannot read column as numbers: {e}", file=ep.data_file, episode=ep.episode_index, field=key) from None

    def data_files(self) -> list[Path]:
        """Every parquet file of frame rows (v2.x: one per episode, v3.0: many episodes each)."""
        return sorted(p for p in (self.root / "data").rglob("*.parquet") if p.is_file())

    def column_by_episode(self, key: str) -> dict[int, np.ndarray]:
        """One numeric column of every episode (float64 [T, ...] in frame order), each data file
        read once: what a whole-dataset pass (e.g. matching episodes by actions) needs, in time
        linear in the dataset, where ``column`` per episode would re-read shared files."""
        out: dict[int, np.ndarray] = {}
        for path in self.data_files():
            try:
                if key not in pq.read_schema(path).names:
                    raise DataError(f"column {key!r} is missing", file=str(path), field=key)
                tbl = pq.read_table(path, columns=["episode_index", "frame_index", key])
            except (pa.ArrowException, OSError) as e:
                raise DataError(f"unreadable parquet: {e}", file=str(path)) from None
            eps = tbl["episode_index"].to_numpy()
            order = np.lexsort((tbl["frame_index"].to_numpy(), eps))
            values = self.column_values(tbl.take(pa.array(order)), key, None)  # type: ignore[arg-type]
            eps = eps[order]
            for ep in np.unique(eps):
                lo, hi = np.searchsorted(eps, ep, "left"), np.searchsorted(eps, ep, "right")
                out[int(ep)] = values[lo:hi]
        return out

    def frames(self, ep: EpisodeInfo, key: str, indices: list[int] | None = None) -> np.ndarray:
        """All frames of one camera of one episode, uint8 [T, H, W, 3], in one batched decode;
        with ``indices``, only those frames, in that order: uint8 [len(indices), H, W, 3] (the
        same bytes as the whole decode's rows; frames in between are not converted, and
        skipped where the video allows)."""
        cam = ep.cameras.get(key) or self.camera(key)
        if cam.storage == "video":
            path, t0, _ = ep.video_files[key]
            fn = decode.decode_video_torchcodec if self.video_backend == "torchcodec" else decode.decode_video
            arr = fn(path, t0, ep.length, ep.fps, self.tolerance_s, episode=ep.episode_index, indices=indices)
        else:
            tbl = self.table(ep, [key])
            cells = tbl[key]
            if indices is not None:
                bad = [i for i in indices if not 0 <= i < len(cells)]
                if bad or not indices:
                    raise DataError(f"frame {bad[0]} is outside the episode (0..{len(cells) - 1})" if bad else "no frames asked for",
                                    file=ep.data_file, episode=ep.episode_index, field=key)
                cells = cells.take(pa.array(indices, pa.int64()))
            arr = decode.decode_embedded_images(cells.to_pylist(), file=ep.data_file, episode=ep.episode_index, field=key, frame_numbers=indices)
        if arr.shape[1:3] != (cam.height, cam.width):
            raise DataError(
                f"frames are {arr.shape[2]}x{arr.shape[1]} but info.json says {cam.width}x{cam.height}",
                file=ep.video_files.get(key, (ep.data_file,))[0], episode=ep.episode_index, field=key,
            )
        return arr


def _ipc_bytes(tbl: pa.Table) -> bytes:
    sink = io.BytesIO()
    with pa.ipc.new_stream(sink, tbl.schema) as w:
        w.write_table(tbl)
    return sink.getvalue()
