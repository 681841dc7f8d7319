"""The shared loop of the two teacher stages: atoms of each frame, a prefetched teacher pass,
the coverage-weighted reduction on the teacher's device, one ``atoms.npz`` per episode.

Nothing here depends on an annotation: the cache holds, per (frame, view, atom), the sum and
mass that any scope of any annotation is later assembled from (``pool``).
"""

from __future__ import annotations

from typing import Any, Callable, Iterable

import numpy as np

from ..errors import DataError
from ..math.atoms import frame_atom_coverage
from ..math.coverage import GridMap
from ..math.pooling import atom_sums
from ..masks import EpisodeMasks
from ..teachers.prefetch import map_in_threads, prefetch
from .common import AtomSums


class EpisodeAtoms:
    """The atoms of one view, computed per frame on demand (on the prefetch threads, beside the
    teacher's preprocessing) and kept: ``atoms[t]`` -> (codes [A], coverage [A, P])."""

    def __init__(self, masks: EpisodeMasks, view: str, gm: GridMap) -> None:
        self.masks, self.view, self.gm, self.mats = masks, view, gm, gm.matrices()
        self._done: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def __getitem__(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        t = int(t)
        if t not in self._done:
            self._done[t] = frame_atom_coverage(self.masks.frame_codes(self.view, t), self.gm, self.mats)
        return self._done[t]


def decode_views(source: Any, ep: Any, views: list[str], workers: int = 2) -> list[np.ndarray]:
    """Every frame of each view, uint8 [T, H, W, 3] per view; the views decoded in parallel
    (one thread per camera, up to ``workers``)."""
    return map_in_threads(lambda v: source.frames(ep, v), list(views), workers)


def episode_atoms(masks: EpisodeMasks, view: str, gm: GridMap, frames: Iterable[int] | None = None) -> EpisodeAtoms:
    return EpisodeAtoms(masks, view, gm)


def padded_weights(per_item: list[list[np.ndarray]], n_patches: int) -> np.ndarray:
    """[B][V] coverage [A_bv, P] -> [B, V, A_max, P] float32 with zero rows as padding (one
    batched matmul on the device instead of B*V small ones)."""
    B, V = len(per_item), len(per_item[0])
    a_max = max(c.shape[0] for row in per_item for c in row)
    w = np.zeros((B, V, a_max, n_patches), np.float32)
    for b, row in enumerate(per_item):
        for v, c in enumerate(row):
            w[b, v, : c.shape[0]] = c
    return w


def run_teacher(
    batches: list[np.ndarray],
    prepare: Callable[[np.ndarray], Any],
    forward: Callable[[Any], Any],
    atoms: list[EpisodeAtoms],
    n_patches: int,
    entities: list[str],
    episode: int,
    what: str,
    expand: Callable[[Any], Any] = lambda f: f,
    workers: int = 2,
) -> AtomSums:
    """Teacher pass over ``batches`` (arrays of frame indices) for the given views' atoms.

    ``prepare(frame_indices)`` runs on ``workers`` prefetch threads (the teacher's
    ``prepare_workers``), each preparing one batch, up to ``workers + 1`` batches ahead; ``forward(prepared)`` returns features
    [B, V, P, D] (``expand`` adapts a motion teacher's [P, D]); their atom sums are reduced
    where the features live. Sums that are not finite name the episode and frame."""
    rows_f, rows_v, rows_c, rows_s, rows_m = [], [], [], [], []

    def cpu_work(idx: np.ndarray) -> Any:  # on a prefetch thread: preprocessing and the batch's atoms
        for t in idx:
            for a in atoms:
                a[t]
        return prepare(idx)

    for idx, prepared in prefetch(cpu_work, batches, workers):
        feats = expand(forward(prepared))
        cov = [[atoms[v][int(t)][1] for v in range(len(atoms))] for t in idx]
        sums = atom_sums(feats, padded_weights(cov, n_patches))  # [B, V, A_max, D] float64
        for j, t in enumerate(idx):
            for v in range(len(atoms)):
                codes, c = atoms[v][int(t)]
                s = sums[j, v, : len(codes)]
                if not np.isfinite(s).all():
                    raise DataError(f"{what} contain NaN or Inf", episode=episode, frame=int(t))
                rows_f.append(np.full(len(codes), t, np.int32))
                rows_v.append(np.full(len(codes), v, np.int16))
                rows_c.append(codes.astype(np.int64))
                rows_s.append(s.astype(np.float32))
                rows_m.append(c.sum(axis=1))
    D = rows_s[0].shape[1] if rows_s else 0
    cat = lambda xs, dt, shape=(0,): np.concatenate(xs).astype(dt) if xs else np.zeros(shape, dt)  # noqa: E731
    return AtomSums(entities, cat(rows_f, np.int32), cat(rows_v, np.int16), cat(rows_c, np.int64), cat(rows_s, np.float32, (0, D)), cat(rows_m, np.float64))
