"""Names and schema of a release (shared by the writer, the readers and verify)."""

from __future__ import annotations

import json
from pathlib import Path

SCHEMA_VERSION = "focal-prep/release@1"
MANIFEST = "manifest.json"
ROWS = "rows.parquet"
STATS = "stats.npz"
SHARD_DIR = "shards"
BRANCH_DIMS = {"geometry": 2048, "motion": 256}
SCOPES = ("subtask", "task", "full")
SCHEMA_FILE = Path(__file__).with_name("manifest.schema.json")


def shard_name(branch: str, scope: str, n: int) -> str:
    return f"{SHARD_DIR}/{branch}_{scope}-{n:05d}.npy"


def load_schema() -> dict:
    return json.loads(SCHEMA_FILE.read_text())
