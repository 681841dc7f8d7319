"""The unit store: ``<output_root>/cache/<stage>/<unit>/<fingerprint>/``.

A unit directory exists only once complete: it is written as a temporary sibling and renamed
into place, with ``record.json`` (what produced it) as its last file. Old fingerprints stay
side by side, so switching a parameter back finds its earlier result again.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

RECORD = "record.json"
FP_DIR_CHARS = 20


def unit_key(episode_index: int | None) -> str:
    return "dataset" if episode_index is None else f"ep_{episode_index:06d}"


class UnitStore:
    def __init__(self, output_root: Path) -> None:
        self.root = Path(output_root) / "cache"

    def unit_parent(self, stage: str, unit: str) -> Path:
        return self.root / stage / unit

    def unit_dir(self, stage: str, unit: str, fingerprint: str) -> Path:
        return self.unit_parent(stage, unit) / fingerprint[:FP_DIR_CHARS]

    def load_record(self, stage: str, unit: str, fingerprint: str) -> dict[str, Any] | None:
        path = self.unit_dir(stage, unit, fingerprint) / RECORD
        if not path.exists():
            return None
        rec = json.loads(path.read_text())
        return rec if rec.get("fingerprint") == fingerprint else None

    def latest_other_record(self, stage: str, unit: str, fingerprint: str) -> dict[str, Any] | None:
        """The most recently written record of this unit under another fingerprint (for 'why')."""
        parent = self.unit_parent(stage, unit)
        if not parent.exists():
            return None
        best: tuple[float, Path] | None = None
        for d in parent.iterdir():
            rec = d / RECORD
            if d.name.startswith(".") or d.name == fingerprint[:FP_DIR_CHARS] or not rec.exists():
                continue
            m = rec.stat().st_mtime
            if best is None or m > best[0]:
                best = (m, rec)
        return json.loads(best[1].read_text()) if best else None

    def clean_temporaries(self, stage: str) -> int:
        """Remove what a crashed run left behind (temporary and trash folders)."""
        n = 0
        base = self.root / stage
        if not base.exists():
            return 0
        for unit in base.iterdir():
            if not unit.is_dir():
                continue
            for d in unit.iterdir():
                if d.name.startswith((".tmp-", ".trash-")):
                    shutil.rmtree(d, ignore_errors=True)
                    n += 1
        return n
