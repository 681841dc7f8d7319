"""Exact patch coverage of a mask carried through a teacher's resize / crop / pad (SPEC 4).

A teacher's preprocessing is an axis-aligned affine map per axis: original pixel j spans
``[j*s + offset, (j+1)*s + offset)`` in the teacher's input image (``s`` = scale, offset =
pad - crop). The overlap of that interval with patch ``r``'s span ``[P*r, P*r+P)`` gives a
(cells x pixels) matrix per axis, and the coverage of every patch is

    w = Ay @ mask @ Ax.T / P**2

Padding covers nothing (no pixel maps there) and cropped-away pixels overlap no patch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AxisMap:
    """How one image axis of ``n_src`` pixels lands on ``n_cells`` patches of ``patch`` px."""

    n_src: int
    scale: float  # input-space length of one source pixel
    offset: float  # input-space position of source pixel 0 (pad minus crop)
    n_cells: int
    patch: int

    def overlap_matrix(self) -> np.ndarray:
        """[n_cells, n_src] overlap length of pixel j with cell r, in input pixels."""
        j = np.arange(self.n_src, dtype=np.float64)
        lo = j * self.scale + self.offset
        hi = lo + self.scale
        r = np.arange(self.n_cells, dtype=np.float64)[:, None]
        c_lo, c_hi = r * self.patch, (r + 1) * self.patch
        return np.clip(np.minimum(hi[None, :], c_hi) - np.maximum(lo[None, :], c_lo), 0.0, None)


@dataclass(frozen=True)
class GridMap:
    """Both axes of a teacher's geometric preprocessing for one source image size."""

    rows: AxisMap
    cols: AxisMap

    @property
    def grid(self) -> tuple[int, int]:
        return self.rows.n_cells, self.cols.n_cells

    def matrices(self) -> tuple[np.ndarray, np.ndarray]:
        return self.rows.overlap_matrix(), self.cols.overlap_matrix()


def patch_coverage(masks: np.ndarray, grid_map: GridMap, matrices: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Coverage in [0, 1] of every teacher patch, for one mask [H, W] or a stack [..., H, W].

    Returns [..., rows, cols] float64.
    """
    ay, ax = matrices if matrices is not None else grid_map.matrices()
    m = np.asarray(masks, dtype=np.float64)
    if m.shape[-2:] != (grid_map.rows.n_src, grid_map.cols.n_src):
        raise ValueError(f"mask is {m.shape[-1]}x{m.shape[-2]}, the grid map expects {grid_map.cols.n_src}x{grid_map.rows.n_src}")
    area = float(grid_map.rows.patch * grid_map.cols.patch)
    w = np.einsum("rh,...hw,cw->...rc", ay, m, ax, optimize=True) / area
    return np.clip(w, 0.0, 1.0)


def vggt_grid_map(height: int, width: int, mode: str = "crop", target: int = 518, patch: int = 14) -> GridMap:
    """VGGT's ``load_and_preprocess_images`` (notes/teachers.md).

    crop: width -> target, height -> round(H*target/W/patch)*patch, rows center-cropped to
    target when taller. pad: long side -> target, other side rounded to the patch size,
    centered padding to target x target.
    """
    if mode == "crop":
        new_w = target
        new_h = round(height * (new_w / width) / patch) * patch
        crop_top = (new_h - target) // 2 if new_h > target else 0
        out_h = min(new_h, target)
        rows = AxisMap(height, new_h / height, -crop_top, out_h // patch, patch)
        cols = AxisMap(width, new_w / width, 0.0, new_w // patch, patch)
        return GridMap(rows, cols)
    if mode == "pad":
        if width >= height:
            new_w = target
            new_h = round(height * (new_w / width) / patch) * patch
        else:
            new_h = target
            new_w = round(width * (new_h / height) / patch) * patch
        pad_top = (target - new_h) // 2 if new_h < target else 0
        pad_left = (target - new_w) // 2 if new_w < target else 0
        rows = AxisMap(height, new_h / height, pad_top, target // patch, patch)
        cols = AxisMap(width, new_w / width, pad_left, target // patch, patch)
        return GridMap(rows, cols)
    raise ValueError(f"unknown VGGT preprocessing mode {mode!r}")


def track4world_grid_map(height: int, width: int, resize: int = 640, internal: int = 630, patch: int = 14) -> GridMap:
    """Track4World (DA3): every frame to 640x640, then internally 630x630, 14-px patches (45x45).
    Two plain resizes compose into one scale per axis."""
    del resize  # the intermediate size does not change the composite map
    rows = AxisMap(height, internal / height, 0.0, internal // patch, patch)
    cols = AxisMap(width, internal / width, 0.0, internal // patch, patch)
    return GridMap(rows, cols)


def brute_force_coverage(mask: np.ndarray, grid_map: GridMap, samples: int = 8) -> np.ndarray:
    """Reference: supersample every patch ``samples`` x ``samples`` times per input pixel and
    map each sample back to the source pixel under it. Slow; for tests and benchmarks only."""
    rows, cols = grid_map.grid
    P = grid_map.rows.patch
    n = P * samples
    t = (np.arange(n) + 0.5) / samples  # sample positions within a patch, input pixels
    ys = (np.arange(rows)[:, None] * P + t[None, :]).reshape(-1)
    xs = (np.arange(cols)[:, None] * P + t[None, :]).reshape(-1)
    sy = np.floor((ys - grid_map.rows.offset) / grid_map.rows.scale).astype(int)
    sx = np.floor((xs - grid_map.cols.offset) / grid_map.cols.scale).astype(int)
    vy = (sy >= 0) & (sy < grid_map.rows.n_src)
    vx = (sx >= 0) & (sx < grid_map.cols.n_src)
    m = np.asarray(mask, dtype=np.float64)
    vals = m[np.clip(sy, 0, m.shape[0] - 1)][:, np.clip(sx, 0, m.shape[1] - 1)]
    vals = vals * vy[:, None] * vx[None, :]
    return vals.reshape(rows, n, cols, n).mean(axis=(1, 3))
