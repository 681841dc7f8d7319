"""Preparation that keeps an accelerator fed: PIL's bicubic in torch (bit-equal to PIL), the
VGGT adapter's on-device resize, prefetch workers and parallel camera decoding."""

from __future__ import annotations

import threading
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from PIL import Image

from focal_prep.config import PatchStatsTeacherParams, VGGTTeacherParams
from focal_prep.teachers.prefetch import map_in_threads, prefetch
from focal_prep.teachers.resize import pil_bicubic_coeffs, resize_bicubic_pil
from focal_prep.teachers.vggt import VGGTGeometryTeacher

from .test_teacher_adapters import FakeAggregator, frames_uint8

# (in h, in w, out h, out w): up and down, square and not, an axis kept, extreme ratios, 1 px
SIZES = [
    (64, 64, 518, 518), (128, 128, 518, 518), (480, 640, 392, 518), (640, 480, 518, 392), (720, 1280, 294, 518),
    (256, 256, 518, 518), (84, 84, 518, 518), (224, 224, 518, 518), (600, 600, 518, 518),
    (30, 300, 56, 518), (300, 30, 518, 56), (518, 518, 518, 518), (100, 518, 100, 300), (518, 90, 200, 90),
    (1, 1, 5, 7), (2, 3, 1, 1), (7, 5, 3, 11), (13, 1000, 7, 518), (333, 777, 518, 222), (50, 70, 49, 71),
    (1000, 3, 518, 2), (1000, 3, 1200, 2), (3, 1000, 2, 518), (17, 19, 170, 190), (300, 400, 519, 521),
]


@pytest.mark.parametrize("hw", SIZES, ids=lambda s: "{}x{}->{}x{}".format(*s))
def test_torch_bicubic_equals_pil(hw):
    h, w, oh, ow = hw
    rng = np.random.default_rng(h * 7919 + w)
    img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    img[: h // 2] = 255 - img[: h // 2] // 8  # bright and dark regions: clamping at 0 and 255 happens
    ref = np.asarray(Image.fromarray(img).resize((ow, oh), Image.Resampling.BICUBIC))
    out = resize_bicubic_pil(torch.from_numpy(img)[None], oh, ow)[0].numpy()
    assert out.shape == ref.shape and out.dtype == np.uint8
    assert int(np.abs(out.astype(int) - ref.astype(int)).max()) == 0  # bit-equal (the contract is 1/255)


def test_pil_coefficients_are_normalised_and_antialias_when_downscaling():
    idx, w = pil_bicubic_coeffs(640, 518)  # downscale 1.24x: support 2.47 -> 7 taps
    assert idx.shape == (518, 7) and np.all(np.abs(w.sum(axis=1) - (1 << 22)) <= 7)
    idx, w = pil_bicubic_coeffs(64, 518)  # upscale: Keys' cubic, 5 taps
    assert idx.shape == (518, 5) and idx.min() == 0 and idx.max() == 63
    with pytest.raises(ValueError, match="uint8"):
        resize_bicubic_pil(torch.zeros(1, 4, 4, 3), 8, 8)


@pytest.mark.parametrize("mode", ["crop", "pad"])
def test_vggt_on_device_resize_gives_the_same_features(mode, monkeypatch):
    """resize: torch moves uint8 frames and resizes where the model runs; the features are
    the PIL path's, bit for bit, and the identity does not change (nothing to recompute)."""
    mk = lambda r: VGGTGeometryTeacher(VGGTTeacherParams(checkpoint=Path("unused.pt"), mode=mode, resize=r),  # noqa: E731
                                       model=SimpleNamespace(aggregator=FakeAggregator()), dim=8, device="cpu")
    pil, dev = mk("pil"), mk("torch")
    frames = frames_uint8(2, 2, 48, 64, seed=11)
    xp, xd = pil.prepare(frames), dev.prepare(frames)
    assert xp.dtype == torch.float32 and xd.dtype == torch.uint8 and tuple(xd.shape) == (2, 2, 48, 64, 3)
    torch.testing.assert_close(dev.forward(xd), pil.forward(xp), rtol=0, atol=0)
    import focal_prep.teachers.vggt as vm

    monkeypatch.setattr(vm, "vggt_code_sha256", lambda: "code")  # describe hashes the installed vggt: not here
    p = lambda r: VGGTTeacherParams(checkpoint=Path(__file__), mode=mode, resize=r)  # noqa: E731
    assert VGGTGeometryTeacher.describe(p("pil")) == VGGTGeometryTeacher.describe(p("torch"))


def test_prefetch_runs_workers_in_parallel_in_order_and_bounds_what_is_ahead():
    started: list[int] = []
    in_flight, peak = [0], [0]
    lock = threading.Lock()
    barrier = threading.Barrier(3, timeout=30)  # three items can only finish if three run at once
    parallel = [True]

    def work(i: int) -> int:
        with lock:
            started.append(i)
            in_flight[0] += 1
            peak[0] = max(peak[0], in_flight[0])
        if i < 3 and parallel[0]:
            barrier.wait()
        with lock:
            in_flight[0] -= 1
        return i * i

    got = list(prefetch(work, range(10), workers=3))
    assert got == [(i, i * i) for i in range(10)] and peak[0] <= 3
    parallel[0] = False
    assert [i for i, _ in prefetch(work, range(5), workers=0)] == list(range(5))  # in the caller's thread

    def fails(i: int) -> int:
        if i == 2:
            raise ValueError("frame 2 is corrupt")
        return i

    it = prefetch(fails, range(6), workers=2)
    assert next(it) == (0, 0) and next(it) == (1, 1)
    with pytest.raises(ValueError, match="frame 2"):
        next(it)


def test_cameras_decode_in_parallel():
    from focal_prep.stages.teacher_pass import decode_views

    barrier = threading.Barrier(2, timeout=30)  # both views must be decoding at the same time

    class Source:
        def frames(self, ep, view):
            barrier.wait()
            return np.full((3, 2, 2, 3), len(view), np.uint8)

    out = decode_views(Source(), None, ["image", "wrist_image"], workers=2)
    assert [int(a[0, 0, 0, 0]) for a in out] == [5, 11]  # in the views' order
    assert [len(v) for v in map_in_threads(lambda v: v, ["a", "bb"], 0)] == [1, 2]


def test_prepare_workers_are_in_no_fingerprint_and_change_no_byte():
    from focal_prep.stages.teacher_pass import run_teacher
    from focal_prep.teachers import geometry_teacher_identity

    assert geometry_teacher_identity(PatchStatsTeacherParams(prepare_workers=0)) == geometry_teacher_identity(PatchStatsTeacherParams(prepare_workers=8))
    rng = np.random.default_rng(0)
    feats = rng.normal(size=(12, 1, 6, 4)).astype(np.float32)
    cov = {t: (np.array([1, 2]), rng.random((2, 6))) for t in range(12)}
    batches = [np.arange(b, min(12, b + 5)) for b in range(0, 12, 5)]
    res = [run_teacher(batches, lambda idx: feats[idx], lambda x: x, [cov], 6, ["a", "b"], 0, "features", workers=w) for w in (0, 1, 4)]
    for r in res[1:]:
        for k in ("frame", "view", "code", "sums", "mass"):
            np.testing.assert_array_equal(getattr(r, k), getattr(res[0], k))
