"""Patch coverage (SPEC 4) against a supersampled brute force, at several sizes and modes."""

import numpy as np
import pytest

from focal_prep.math.coverage import brute_force_coverage, patch_coverage, track4world_grid_map, vggt_grid_map
from focal_prep.teachers.preprocess import VGGTPreprocess

SIZES = [(128, 128), (256, 256), (640, 480), (480, 640), (1280, 720)]  # (W, H)


def blob_mask(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    m = np.zeros((h, w), bool)
    for _ in range(3):
        cy, cx, r = rng.uniform(0, h), rng.uniform(0, w), rng.uniform(0.05, 0.3) * min(h, w)
        m |= (yy - cy) ** 2 + (xx - cx) ** 2 < r**2
    m[rng.integers(0, h, 50), rng.integers(0, w, 50)] = True  # isolated pixels
    return m


@pytest.mark.parametrize("w,h", SIZES)
@pytest.mark.parametrize("teacher", ["vggt-crop", "vggt-pad", "track4world"])
def test_matches_brute_force(w, h, teacher):
    gm = track4world_grid_map(h, w) if teacher == "track4world" else vggt_grid_map(h, w, teacher.split("-")[1])
    m = blob_mask(h, w, seed=w + h)
    exact = patch_coverage(m, gm)
    assert exact.shape == gm.grid
    assert 0 <= exact.min() and exact.max() <= 1
    err8 = np.abs(exact - brute_force_coverage(m, gm, 8)).max()
    assert err8 < 0.01  # sampling error of an 8x grid at mask edges (the exact value is the limit)


@pytest.mark.parametrize("w,h,mode", [(128, 128, "crop"), (640, 480, "pad"), (480, 640, "crop")])
def test_brute_force_converges_to_exact(w, h, mode):
    gm = vggt_grid_map(h, w, mode)
    m = blob_mask(h, w, seed=7)
    exact = patch_coverage(m, gm)
    e4 = np.abs(exact - brute_force_coverage(m, gm, 4)).mean()
    e16 = np.abs(exact - brute_force_coverage(m, gm, 16)).mean()
    assert e16 < 0.5 * e4


@pytest.mark.parametrize("w,h,mode,grid", [
    (256, 256, "crop", (37, 37)), (128, 128, "crop", (37, 37)), (224, 224, "crop", (37, 37)),
    (640, 480, "crop", (28, 37)), (640, 480, "pad", (37, 37)), (480, 640, "crop", (37, 37)), (1280, 720, "crop", (21, 37)),
])
def test_worked_grids(w, h, mode, grid):
    """The grids notes/teachers.md worked out from VGGT's preprocessing."""
    assert vggt_grid_map(h, w, mode).grid == grid
    assert track4world_grid_map(h, w).grid == (45, 45)


def test_padding_covers_nothing_and_crop_drops_rows():
    gm = vggt_grid_map(480, 640, "pad")  # 63 px of padding top and bottom
    w = patch_coverage(np.ones((480, 640)), gm)
    assert np.all(w[:4] == 0) and np.all(w[-4:] == 0)  # rows 0-3 are all padding (4*14 = 56 < 63)
    assert np.allclose(w[5:-5], 1)
    gm = vggt_grid_map(640, 480, "crop")  # portrait: rows 78.37..561.63 of the original are kept
    top_only = np.zeros((640, 480))
    top_only[:78] = 1
    assert patch_coverage(top_only, gm).max() == 0
    assert gm.rows.offset == -((686 - 518) // 2)  # new height round(640*518/480/14)*14 = 686


def test_coverage_is_linear_in_the_mask():
    gm = vggt_grid_map(128, 128, "crop")
    a, b = blob_mask(128, 128, 1), blob_mask(128, 128, 2)
    b &= ~a
    assert np.allclose(patch_coverage(a | b, gm), patch_coverage(a, gm) + patch_coverage(b, gm))


def test_preprocess_image_matches_grid():
    for mode in ("crop", "pad"):
        for h, w in [(128, 128), (480, 640), (640, 480), (720, 1280)]:
            pre = VGGTPreprocess(mode)
            img = pre.apply(np.zeros((h, w, 3), np.uint8))
            rows, cols = pre.grid_map(h, w).grid
            assert img.shape == (rows * 14, cols * 14, 3)


def test_wrong_mask_size_is_an_error():
    with pytest.raises(ValueError, match="expects"):
        patch_coverage(np.ones((10, 12)), vggt_grid_map(128, 128))
