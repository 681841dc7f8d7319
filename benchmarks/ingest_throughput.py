"""Ingest throughput: batched whole-episode decode vs LeRobotDataset.__getitem__ per item.

Two cameras at 256x256, the same frames written as v2.0 (PNG in parquet, openpi's LIBERO
layout) and as v3.0 (lerobot's writer, AV1 video). Prints frames/s and the ratios.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


from focal_prep.demo import synthetic  # noqa: E402
from focal_prep.sources import open_source  # noqa: E402
from tests.lerobot_layouts import write_layout  # noqa: E402

SIZE, EPISODES = 256, 4


def episodes() -> list[dict]:
    out = []
    for task, frames, _ in synthetic.generate(EPISODES // 2, seed=1):
        r = synthetic.render_episode(frames, SIZE)
        st, act = synthetic.state_actions(frames)
        out.append({"task": task, "image": r["image"], "wrist_image": r["wrist_image"], "state": st, "actions": act})
    return out


def write_v3(root: Path, eps: list[dict]) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    feats = {k: {"dtype": "video", "shape": (SIZE, SIZE, 3), "names": ["height", "width", "channel"]} for k in ("image", "wrist_image")}
    feats |= {"state": {"dtype": "float32", "shape": (8,), "names": None}, "actions": {"dtype": "float32", "shape": (7,), "names": None}}
    ds = LeRobotDataset.create("bench/v3", fps=10, features=feats, root=root, use_videos=True)
    for e in eps:
        for t in range(len(e["state"])):
            ds.add_frame({"image": e["image"][t], "wrist_image": e["wrist_image"][t], "state": e["state"][t], "actions": e["actions"][t], "task": e["task"]})
        ds.save_episode()
    ds.finalize()
    return root


def batched_fps(root: Path, backend: str = "pyav") -> tuple[float, int]:
    src = open_source(root, video_backend=backend)
    eps = src.episodes()
    t0 = time.perf_counter()
    n = 0
    for ep in eps:
        for k in ("image", "wrist_image"):
            n += len(src.frames(ep, k))
    return n / (time.perf_counter() - t0), n


def getitem_fps(root: Path) -> tuple[float, int]:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("bench/v3", root=root, video_backend="pyav")
    t0 = time.perf_counter()
    for i in range(len(ds)):
        item = ds[i]
        assert item["image"].shape[-1] == SIZE
    return 2 * len(ds) / (time.perf_counter() - t0), 2 * len(ds)


def main() -> None:
    eps = episodes()
    with tempfile.TemporaryDirectory() as d:
        v20 = write_layout(Path(d) / "v20", "v2.0", eps)
        v30 = write_v3(Path(d) / "v30", eps)
        base, n_base = getitem_fps(v30)
        f30, n30 = batched_fps(v30)
        f20, n20 = batched_fps(v20)
        assert n_base == n30 == n20
        print(f"frames decoded per run: {n30} (2 cameras x {n30 // 2} frames, {SIZE}x{SIZE})")
        print(f"LeRobotDataset.__getitem__ (v3.0, pyav, item by item): {base:8.1f} frames/s  (baseline)")
        print(f"focal-prep batched decode, v3.0 video:                 {f30:8.1f} frames/s  ({f30 / base:.1f}x)")
        print(f"focal-prep batched decode, v2.0 PNG in parquet:        {f20:8.1f} frames/s  ({f20 / base:.1f}x)")
        from focal_prep.sources.decode import torchcodec_available

        if torchcodec_available():
            ftc, _ = batched_fps(v30, "torchcodec")
            print(f"focal-prep batched decode, v3.0 video, torchcodec:     {ftc:8.1f} frames/s  ({ftc / base:.1f}x)")
        else:
            print("torchcodec does not load here (no system FFmpeg): not measured")


if __name__ == "__main__":
    main()
