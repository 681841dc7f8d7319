"""Synthetic releases for the scale benchmarks (``loader_access.py``, ``droid_scale.py``).

``reader_release`` writes a release that a reader can open at any row count with the real
target widths (2048 / 256) without the disk it would take: ``rows.parquet`` and
``episodes.parquet`` through the release writer's own table builders, ``stats.npz``, and
*sparse* ``.npy`` shards (the header, then a hole: reads return zero pages from the page cache,
so what is measured is the reader's per-row cost, not the disk). It is not a verified
release (shard hashes are placeholders); ``droid_scale.py`` runs the real release stage and
``verify`` on small fake targets instead.

Episodes: DROID-like, ``T`` frames each, two subtasks (the boundary at T/2), two geometry
views, global indices contiguous in episode order.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def episode_arrays(T: int, V: int = 2) -> tuple[dict, dict]:
    """Pool-like per-episode arrays (validity, masses; targets not included)."""
    valid = np.ones(T, bool)
    geo, mot = {}, {"clip_complete": np.arange(T) < T - 10, "crosses_boundary": np.zeros(T, bool)}
    for s in ("subtask", "task", "full"):
        geo |= {f"valid|{s}": valid, f"view_valid|{s}": np.ones((T, V), bool), f"view_mass|{s}": np.full((T, V), 12.5, np.float32)}
        mot |= {f"valid|{s}": mot["clip_complete"], f"mass|{s}": np.full(T, 40.0, np.float32)}
    return geo, mot


def episode_input(e: int, T: int, views: list[str]) -> dict:
    from focal_prep.annotators.base import AnnotationRecord, Subtask

    h = T // 2
    ann = AnnotationRecord(e, "put the marker in the cup", T, [Subtask(0, "pick up the marker", 0, h - 1, ["marker"]),
                                                              Subtask(1, "put the marker in the cup", h, T - 1, ["marker", "cup"])],
                           {"kind": "manual", "model": None, "prompt_version": None})
    return {"info": {"episode_index": e, "length": T, "global_from": e * T, "task": "put the marker in the cup", "fingerprint": f"{e:064x}"},
            "split": "train", "views": views, "annotation": ann, "excluded": None, "stage_fingerprints": {"pool": f"{e:064x}"}}


def write_tables(root: Path, n_episodes: int, T: int, views: list[str]) -> int:
    """rows.parquet and episodes.parquet of ``n_episodes`` episodes (the writer's builders and
    row-group sizes); returns the row count."""
    from focal_prep.release.layout import EPISODE_GROUP_ROWS, EPISODES, ROW_GROUP_ROWS, ROWS
    from focal_prep.release.writer import ROW_SCHEMA, GroupedParquet, episode_record, episode_rows, episode_schema, rows_table

    root.mkdir(parents=True, exist_ok=True)
    geo, mot = episode_arrays(T, len(views))
    rows = GroupedParquet(root / ROWS, ROW_SCHEMA, rows_table, ROW_GROUP_ROWS)
    eps = GroupedParquet(root / EPISODES, episode_schema(["pool"]), lambda r: __import__("pyarrow").Table.from_pylist(r, schema=episode_schema(["pool"])),
                         EPISODE_GROUP_ROWS)
    for e in range(n_episodes):
        x = episode_input(e, T, views)
        rows.add(episode_rows(x, geo, mot), T)
        eps.add(episode_record(x, ["pool"]), 1)
    rows.close()
    eps.close()
    return n_episodes * T


def sparse_npy(path: Path, rows: int, dim: int) -> None:
    from focal_prep.release.writer import _npy_header

    path.parent.mkdir(parents=True, exist_ok=True)
    head = _npy_header((rows, dim))
    with open(path, "wb") as f:
        f.write(head)
        f.truncate(len(head) + rows * dim * 4)


def reader_release(root: Path, n_episodes: int, T: int = 300, shard_rows: int = 65536, scopes=("subtask",)) -> Path:
    """A release folder the reader opens (see the module docstring); ``scopes`` get shards."""
    from focal_prep.release.layout import BRANCH_DIMS, MANIFEST, ROWS, STATS, shard_name

    views = ["exterior", "wrist"]
    n = write_tables(root, n_episodes, T, views)
    stats = {}
    for b, dim in BRANCH_DIMS.items():
        for s in ("subtask", "task", "full"):
            stats[f"{b}|{s}|mean"] = np.linspace(-0.1, 0.1, dim)
            stats[f"{b}|{s}|std"] = np.linspace(0.5, 1.5, dim)
    np.savez(root / STATS, **stats)
    shards = []
    for b, dim in BRANCH_DIMS.items():
        for s in scopes:
            for k, r0 in enumerate(range(0, n, shard_rows)):
                r1 = min(n, r0 + shard_rows)
                rel = shard_name(b, s, k)
                sparse_npy(root / rel, r1 - r0, dim)
                shards.append({"path": rel, "branch": b, "scope": s, "row_start": r0, "row_stop": r1, "shape": [r1 - r0, dim], "dtype": "float32"})
    (root / MANIFEST).write_text(json.dumps({"rows": {"path": ROWS, "count": n}, "shards": shards, "note": "benchmark fixture, not a verified release"}))
    return root
