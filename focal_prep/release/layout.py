"""Names and schema of a release (shared by the writer, the readers and verify)."""

from __future__ import annotations

import json
from pathlib import Path

SCHEMA_VERSION = "focal-prep/release@3"
# @1 kept every episode's fingerprint, annotation provenance, stage fingerprints and split
# membership inside manifest.json (which then grew with the dataset); @2 moved them into
# episodes.parquet; @3 added the quality measurements and camera calibration (episodes.parquet
# quality columns, rows.parquet `idle` and `camera_extrinsics`, manifest `quality`, `cameras`).
OLDER_SCHEMAS = ("focal-prep/release@1",)  # not readable by this focal-prep
READABLE_SCHEMAS = ("focal-prep/release@2", SCHEMA_VERSION)  # read and verified (@2: without the quality checks)
MANIFEST = "manifest.json"
ROWS = "rows.parquet"
EPISODES = "episodes.parquet"
ROW_GROUP_ROWS = 4096  # rows.parquet: row groups of whole episodes, closed at this many rows
EPISODE_GROUP_ROWS = 1024  # episodes.parquet: episodes per row group
STATS = "stats.npz"
SHARD_DIR = "shards"
BRANCH_DIMS = {"geometry": 2048, "motion": 256}
SCOPES = ("subtask", "task", "full")
SCHEMA_FILE = Path(__file__).with_name("manifest.schema.json")


def shard_name(branch: str, scope: str, n: int) -> str:
    return f"{SHARD_DIR}/{branch}_{scope}-{n:05d}.npy"


def fingerprint_column(stage: str) -> str:
    """The episodes.parquet column holding a per-episode stage's fingerprints."""
    return f"fingerprint_{stage}"


def episode_fingerprints_digest(pairs) -> str:
    """SHA-256 of one per-episode stage's fingerprints, ``"<episode>:<fingerprint>\\n"`` in
    episode order: the manifest pins the column with it, verify re-derives it chunk by chunk."""
    import hashlib

    h = hashlib.sha256()
    for ep, fp in pairs:
        h.update(f"{int(ep)}:{fp}\n".encode())
    return h.hexdigest()


def load_schema() -> dict:
    return json.loads(SCHEMA_FILE.read_text())
