"""JAX-friendly batches of a release: dicts of stacked NumPy arrays (no torch needed).

    for batch in numpy_batches(ReleaseReader(path), batch_size=256, seed=0, epoch=e):
        batch["geometry_subtask"]        # float32 [B, 2048], standardized
        batch["geometry_valid_subtask"]  # bool [B]
        batch["episode_index"]           # int64 [B] (and frame_index, index, subtask_index)
        batch["subtask_text"]            # numpy str array [B]: tokenize on the host,
                                         # drop it before jax.device_put (JAX has no strings)

Shuffling is a permutation seeded by ``(seed, epoch)``: the same seed and epoch give the same
batches on every host. Within a batch rows are read in release order (memory-map friendly)
in one ``reader.batch`` call (one fancy index per shard, not one read per row) and put back
in the shuffled order.

    python examples/numpy_batches.py RELEASE_DIR
"""

from __future__ import annotations

import sys
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

NUMERIC_KEYS = ("episode_index", "frame_index", "index", "subtask_index")


def numpy_batches(reader, batch_size: int, shuffle: bool = True, seed: int = 0, epoch: int = 0, drop_last: bool = False,
                  indices: Sequence[int] | None = None) -> Iterator[dict[str, np.ndarray]]:
    """Yield dicts of stacked arrays over ``reader`` rows (``focal_prep.release.ReleaseReader``)."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    order = np.arange(len(reader)) if indices is None else np.asarray(indices, dtype=np.int64)
    if shuffle:
        order = np.random.default_rng([seed, epoch]).permutation(order)
    stop = len(order) - len(order) % batch_size if drop_last else len(order)
    for b0 in range(0, stop, batch_size):
        idx = order[b0:b0 + batch_size]
        ranks = np.argsort(idx, kind="stable")
        if hasattr(reader, "batch"):  # focal_prep's ReleaseReader: the whole batch in one read, in release order
            got = reader.batch(idx[ranks])
            back = np.empty_like(ranks)
            back[ranks] = np.arange(len(ranks))
            yield {k: v[back] for k, v in got.items() if k != "entities"}
            continue
        rows: list[dict[str, Any]] = [None] * len(idx)  # type: ignore[list-item]
        for r in ranks:  # read in release order
            rows[r] = reader[int(idx[r])]
        yield stack(rows)


def stack(rows: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """List of reader rows -> dict of arrays (targets float32 [B, D], masks bool [B], keys int64)."""
    out: dict[str, np.ndarray] = {}
    for k in rows[0]:
        if k == "entities":
            continue
        vals = [r[k] for r in rows]
        if isinstance(vals[0], np.ndarray):
            out[k] = np.stack(vals).astype(np.float32, copy=False)
        elif isinstance(vals[0], (bool, np.bool_)):
            out[k] = np.asarray(vals, dtype=bool)
        elif k in NUMERIC_KEYS:
            out[k] = np.asarray(vals, dtype=np.int64)
        else:
            out[k] = np.asarray(vals, dtype=str)
    return out


if __name__ == "__main__":
    from focal_prep.release import ReleaseReader

    batch = next(numpy_batches(ReleaseReader(sys.argv[1]), batch_size=8))
    print({k: (v.shape, v.dtype) for k, v in batch.items()})
