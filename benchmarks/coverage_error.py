"""Exact patch coverage vs a supersampled brute force, per teacher preprocessing and size."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from focal_prep.math.coverage import brute_force_coverage, patch_coverage, track4world_grid_map, vggt_grid_map  # noqa: E402

SIZES = [(128, 128), (256, 256), (640, 480), (480, 640), (1280, 720)]


def mask(h: int, w: int) -> np.ndarray:
    rng = np.random.default_rng(h * 7 + w)
    yy, xx = np.mgrid[0:h, 0:w]
    m = np.zeros((h, w), bool)
    for _ in range(4):
        cy, cx, r = rng.uniform(0, h), rng.uniform(0, w), rng.uniform(0.05, 0.25) * min(h, w)
        m |= (yy - cy) ** 2 + (xx - cx) ** 2 < r**2
    return m


def main() -> None:
    print(f"{'teacher':18s} {'W x H':>10s} {'grid':>7s} {'max err 8x':>11s} {'mean err 8x':>12s} {'max err 32x':>12s} {'exact ms':>9s}")
    for w, h in SIZES:
        m = mask(h, w)
        for name, gm in (("vggt crop", vggt_grid_map(h, w, "crop")), ("vggt pad", vggt_grid_map(h, w, "pad")), ("track4world", track4world_grid_map(h, w))):
            t0 = time.perf_counter()
            exact = patch_coverage(m, gm)
            ms = (time.perf_counter() - t0) * 1e3
            e8 = np.abs(exact - brute_force_coverage(m, gm, 8))
            e32 = np.abs(exact - brute_force_coverage(m, gm, 32)).max() if w * h <= 640 * 480 else float("nan")
            print(f"{name:18s} {w:>4d} x {h:<4d} {gm.grid[0]:>3d}x{gm.grid[1]:<3d} {e8.max():11.5f} {e8.mean():12.6f} {e32:12.5f} {ms:9.2f}")


if __name__ == "__main__":
    main()
