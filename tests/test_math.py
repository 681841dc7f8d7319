"""Pooling (Eq. 1, Eq. 3), mergeable statistics (SPEC 7) and the clip schedule (SPEC 6)."""

import numpy as np
import pytest

from focal_prep.math.pooling import geometry_target, motion_target, weighted_sums
from focal_prep.math.schedule import clip_complete, clip_frames, subtask_of_frames
from focal_prep.math.stats import Moments, finalize


def test_geometry_target_is_mean_over_valid_views():
    rng = np.random.default_rng(0)
    F = rng.standard_normal((2, 3, 5, 4))
    W = rng.random((2, 3, 5))
    W[0, 1] = 0  # view 1 of row 0 has no mask: excluded from the mean
    W[1] = 0  # row 1: no view valid
    r = geometry_target(F, W)
    expect0 = np.mean([(W[0, v] @ F[0, v]) / W[0, v].sum() for v in (0, 2)], axis=0)
    assert np.allclose(r["target"][0], expect0, atol=1e-6)
    assert r["valid"].tolist() == [True, False]
    assert r["view_valid"][0].tolist() == [True, False, True]
    assert np.all(r["target"][1] == 0) and r["target"].dtype == np.float32
    assert np.allclose(r["view_mass"], W.sum(-1))


def test_motion_target_needs_mass_and_complete_clip():
    F = np.ones((3, 4, 2))
    W = np.array([[1, 0, 0, 0], [0, 0, 0, 0], [0.5, 0.5, 0, 0]], float)
    r = motion_target(F, W, np.array([True, True, False]))
    assert r["valid"].tolist() == [True, False, False]
    assert np.all(r["target"][1:] == 0)


def test_pooling_is_linear_in_coverage():
    """Per-entity partial sums add up to the union's (re-scoping without a teacher)."""
    rng = np.random.default_rng(1)
    F = rng.standard_normal((6, 8))
    wa, wb = rng.random(6), rng.random(6)
    na, ma = weighted_sums(F, wa)
    nb, mb = weighted_sums(F, wb)
    nu, mu = weighted_sums(F, wa + wb)
    assert np.allclose(na + nb, nu) and np.isclose(ma + mb, mu)


def test_moments_merge_equals_direct():
    rng = np.random.default_rng(2)
    x = rng.standard_normal((1000, 7)) * 1e3 + 1e6  # large offset: naive sum-of-squares loses digits
    parts = [Moments.of(x[i : i + 137]) for i in range(0, 1000, 137)]
    m = parts[0]
    for p in parts[1:]:
        m = m.merge(p)
    assert m.count == 1000
    assert np.allclose(m.mean, x.mean(0), rtol=1e-12)
    assert np.allclose(np.sqrt(m.m2 / m.count), x.std(0), rtol=1e-9)
    assert Moments.empty(7).merge(parts[0]).count == parts[0].count


def test_std_floor_lists_dims():
    x = np.zeros((10, 3))
    x[:, 1] = np.arange(10)
    f = finalize(Moments.of(x), floor=1e-6)
    assert f["floored_dims"] == [0, 2]
    assert f["std"][0] == 1e-6 and f["std"][1] == pytest.approx(np.arange(10).std())
    with pytest.raises(ValueError):
        finalize(Moments.empty(3))


def test_clip_schedule():
    assert clip_frames(0, 10, 10) == list(range(11))  # LIBERO: t..t+10
    assert clip_frames(3, 50, 10) == [3] + [3 + 5 * k for k in range(1, 11)]  # RoboCasa
    assert clip_frames(0, 10, 4) == [0, 2, 5, 8, 10]  # round half to even: 2.5 -> 2, 7.5 -> 8
    cc = clip_complete(25, 10, 10)
    assert cc.sum() == 15 and not cc[-10:].any()  # the last H frames are invalid


def test_subtask_of_frames():
    assert subtask_of_frames([0, 3, 7], 9).tolist() == [0, 0, 0, 1, 1, 1, 1, 2, 2]
