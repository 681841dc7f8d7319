"""docs/demo_masks.png: one frame of the shipped robosuite demo from each camera, with its
entity masks overlaid (read back through focal-prep's own source and sim mask source)."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from focal_prep.masks.sim import SimSidecarSource  # noqa: E402
from focal_prep.sources import open_source  # noqa: E402

COLORS = {"red_cube": (255, 60, 60), "green_cube": (60, 255, 60), "blue_cube": (80, 140, 255)}


def main(episode: int = 0, frames: tuple[int, ...] = (0, 40, 90), scale: int = 3) -> Path:
    src = open_source(ROOT / "demo/robosuite/dataset")
    ep = src.episodes()[episode]
    side = SimSidecarSource(ROOT / "demo/robosuite/sidecar")
    ents = list(COLORS)
    masks = side.episode_masks(src, ep, ["image", "wrist_image"], ents)
    rows = []
    for t in frames:
        t = min(t, ep.length - 1)
        tiles = []
        for view in ("image", "wrist_image"):
            rgb = src.frames(ep, view)[t]
            over = rgb.astype(np.float32).copy()
            for e in ents:
                m = masks.get(view, e)[t]
                over[m] = 0.45 * over[m] + 0.55 * np.array(COLORS[e])
            tiles += [cv2.resize(rgb, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST),
                      cv2.resize(over.astype(np.uint8), None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)]
        row = np.concatenate(tiles, axis=1)
        cv2.putText(row, f"episode {episode} frame {t}", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        rows.append(row)
    img = np.concatenate(rows, axis=0)
    legend = np.full((24, img.shape[1], 3), 255, np.uint8)
    x = 6
    for e, c in COLORS.items():
        cv2.rectangle(legend, (x, 6), (x + 12, 18), c, -1)
        cv2.putText(legend, e, (x + 16, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        x += 130
    cv2.putText(legend, "columns: agentview, agentview+masks, wrist, wrist+masks", (x + 10, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    out = ROOT / "docs/demo_masks.png"
    cv2.imwrite(str(out), np.concatenate([legend, img], axis=0)[..., ::-1])
    return out


if __name__ == "__main__":
    print(main())
