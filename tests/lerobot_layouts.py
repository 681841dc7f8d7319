"""Writers of the exact LeRobot v2.0 (openpi's LIBERO) and v2.1 layouts, for tests.

lerobot 0.6 only writes v3.0, so these lay the files out by hand, as those versions did:
v2.0 embeds PNG bytes in per-episode parquet; v2.1 stores an mp4 per camera per episode.
Keys follow LIBERO: ``image``, ``wrist_image``, ``state`` f32[8], ``actions`` f32[7].
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image


def _png(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def _mp4(path: Path, frames: np.ndarray, fps: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        s.options = {"crf": "10", "g": "2"}
        for f in frames:
            for p in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def write_layout(root: Path, version: str, episodes: list[dict], fps: int = 10) -> Path:
    """episodes: dicts with task, image [T,H,W,3], wrist_image, state [T,8], actions [T,7]."""
    root = Path(root)
    (root / "meta").mkdir(parents=True)
    h, w = episodes[0]["image"].shape[1:3]
    tasks = list(dict.fromkeys(e["task"] for e in episodes))
    img_dtype = "image" if version == "v2.0" else "video"
    features = {
        "image": {"dtype": img_dtype, "shape": [h, w, 3], "names": ["height", "width", "channel"]},
        "wrist_image": {"dtype": img_dtype, "shape": [h, w, 3], "names": ["height", "width", "channel"]},
        "state": {"dtype": "float32", "shape": [8], "names": ["state"]},
        "actions": {"dtype": "float32", "shape": [7], "names": ["actions"]},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    total = sum(len(e["state"]) for e in episodes)
    info = {
        "codebase_version": version, "robot_type": "panda", "total_episodes": len(episodes), "total_frames": total,
        "total_tasks": len(tasks), "total_videos": 0 if version == "v2.0" else 2 * len(episodes), "total_chunks": 1,
        "chunks_size": 1000, "fps": fps, "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": None if version == "v2.0" else "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": features,
    }
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    (root / "meta/tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(tasks)))
    lines, stats_lines, g = [], [], 0
    for ep, e in enumerate(episodes):
        T = len(e["state"])
        cols = {
            "state": pa.array(list(e["state"].astype(np.float32)), type=pa.list_(pa.float32())),
            "actions": pa.array(list(e["actions"].astype(np.float32)), type=pa.list_(pa.float32())),
            "timestamp": pa.array((np.arange(T) / fps).astype(np.float32)),
            "frame_index": pa.array(np.arange(T), type=pa.int64()),
            "episode_index": pa.array(np.full(T, ep), type=pa.int64()),
            "index": pa.array(np.arange(g, g + T), type=pa.int64()),
            "task_index": pa.array(np.full(T, tasks.index(e["task"])), type=pa.int64()),
        }
        if version == "v2.0":
            img_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
            for k in ("image", "wrist_image"):
                cols[k] = pa.array([{"bytes": _png(f), "path": None} for f in e[k]], type=img_type)
        else:
            for k in ("image", "wrist_image"):
                _mp4(root / f"videos/chunk-000/{k}/episode_{ep:06d}.mp4", e[k], fps)
        p = root / f"data/chunk-000/episode_{ep:06d}.parquet"
        p.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(cols), p)
        lines.append(json.dumps({"episode_index": ep, "tasks": [e["task"]], "length": T}) + "\n")
        stats_lines.append(json.dumps({"episode_index": ep, "stats": {}}) + "\n")
        g += T
    (root / "meta/episodes.jsonl").write_text("".join(lines))
    if version == "v2.1":
        (root / "meta/episodes_stats.jsonl").write_text("".join(stats_lines))
    return root
