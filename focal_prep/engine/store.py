"""The unit store: ``<output_root>/cache/<stage>/<unit>/<fingerprint>/``, and the claims on it.

A unit directory exists only once complete: it is written as a temporary sibling and renamed
into place, with ``record.json`` (what produced it, and the SHA-256 of every file it wrote)
as its last file. Old fingerprints stay side by side, so switching a parameter back finds
its earlier result again.

Two runs on one output root never compute a unit twice: before a run starts a unit of an
episode it claims that episode (``.claims/ep_000123``; ``.claims/dataset`` for the dataset
units), once for all of its units of that episode, and keeps the claim until it has settled
them all. A claim names its run; it is alive while that run's lease is (``lease.py``): a run
that finds another live run's claim waits for that run's results instead of computing them.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import DataError
from .lease import DEFAULT_TTL_S, LEASES, Holder, LeaseState, list_leases, read_lease

RECORD = "record.json"
FP_DIR_CHARS = 20
CLAIMS = ".claims"
_RUN_IN_NAME = re.compile(r"-r(\d{8}T\d{6}-[0-9a-f]{8})-")
_PID_IN_NAME = re.compile(r"-p(\d+)-")


def unit_key(episode_index: int | None) -> str:
    return "dataset" if episode_index is None else f"ep_{episode_index:06d}"


@dataclass
class ClaimState:
    """A claim as another run sees it."""

    key: str  # ep_000123 or dataset
    path: Path
    holder: Holder | None
    alive: bool
    why: str

    def describe(self) -> str:
        who = self.holder.describe() if self.holder else f"an unreadable claim file {self.path}"
        return f"{self.key}: {who}: {'alive' if self.alive else 'dead'} ({self.why})"


class UnitStore:
    def __init__(self, output_root: Path) -> None:
        self.root = Path(output_root) / "cache"

    def unit_parent(self, stage: str, unit: str) -> Path:
        return self.root / stage / unit

    def unit_dir(self, stage: str, unit: str, fingerprint: str) -> Path:
        if not fingerprint:
            raise ValueError(f"{stage} {unit}: its fingerprint is not known yet (its upstream units have not run)")
        return self.unit_parent(stage, unit) / fingerprint[:FP_DIR_CHARS]

    def present_units(self, stage: str) -> set[str]:
        """Units of a stage with any folder in the cache, from one directory listing (planning
        100k episodes must not stat 100k paths that do not exist)."""
        try:
            return {e.name for e in os.scandir(self.root / stage) if e.is_dir()}
        except FileNotFoundError:
            return set()

    def load_record(self, stage: str, unit: str, fingerprint: str) -> dict[str, Any] | None:
        """The committed record of a unit, or None. A record that cannot be parsed is a
        DataError naming it (records are written atomically: a damaged one means the disk
        or a person changed it; `rm -r` of its folder makes the unit run again)."""
        path = self.unit_dir(stage, unit, fingerprint) / RECORD
        try:
            text = path.read_text()
        except (FileNotFoundError, NotADirectoryError):
            return None
        try:
            rec = json.loads(text)
            if not isinstance(rec, dict):
                raise ValueError("not a JSON object")
        except ValueError as e:
            raise DataError(f"damaged unit record ({e}); remove its folder {path.parent} and run again to recompute the unit", file=str(path)) from None
        return rec if rec.get("fingerprint") == fingerprint else None

    def latest_other_record(self, stage: str, unit: str, fingerprint: str) -> dict[str, Any] | None:
        """The most recently written record of this unit under another fingerprint (for 'why')."""
        parent = self.unit_parent(stage, unit)
        if not parent.exists():
            return None
        best: tuple[float, Path] | None = None
        for d in parent.iterdir():
            rec = d / RECORD
            if d.name.startswith(".") or d.name == fingerprint[:FP_DIR_CHARS] or not d.is_dir() or not rec.exists():
                continue
            m = rec.stat().st_mtime
            if best is None or m > best[0]:
                best = (m, rec)
        if best is None:
            return None
        try:
            return json.loads(best[1].read_text())
        except ValueError:
            return None  # only used to say why a unit runs: a damaged old record says nothing

    # ------------------------------------------------------------------ temporaries

    def temporary_dead(self, name: str) -> bool:
        """Whether a ``.tmp-*``/``.trash-*`` folder's writer is gone: its run's lease is dead
        (names carry ``-r<run_id>-``). Older names carry only a pid of this host."""
        m = _RUN_IN_NAME.search(name)
        if m:
            return not read_lease(self.root, m.group(1)).alive
        from ..atomic import pid_alive

        p = _PID_IN_NAME.search(name)
        return not (p and pid_alive(int(p.group(1))))

    def clean_temporaries(self, stage: str) -> int:
        """Remove what a crashed run left behind: temporary and trash folders whose run is
        gone. A live run's temporaries, on this host or another, are left alone."""
        n = 0
        base = self.root / stage
        if not base.exists():
            return 0
        dead_runs: dict[str, bool] = {}
        for unit in base.iterdir():
            if not unit.is_dir():
                continue
            for d in unit.iterdir():
                if not d.name.startswith((".tmp-", ".trash-")):
                    continue
                m = _RUN_IN_NAME.search(d.name)
                dead = dead_runs.setdefault(m.group(1), self.temporary_dead(d.name)) if m else self.temporary_dead(d.name)
                if dead:
                    shutil.rmtree(d, ignore_errors=True)
                    n += 1
        return n

    def clean_dead_leases(self) -> int:
        """Remove lease files of runs that are gone (their claims then read as dead)."""
        n = 0
        for st in list_leases(self.root):
            if not st.alive:
                st.path.unlink(missing_ok=True)
                n += 1
        return n

    # ------------------------------------------------------------------ claims

    def claim_path(self, key: str) -> Path:
        return self.root / CLAIMS / key

    def claim(self, key: str, me: Holder) -> ClaimState | None:
        """Take the claim on ``key`` (an episode's unit key, or "dataset") for run ``me``.
        Returns None when taken (or already ours), else the live holder's state. A dead
        holder's claim is taken over."""
        path = self.claim_path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        body = (json.dumps(me.to_json(), sort_keys=True) + "\n").encode()
        for _ in range(3):
            # written whole under a private name, then hard-linked into place: link() fails if
            # the claim exists (atomic on local filesystems and NFS), and a reader never sees a
            # partly written claim
            fd, tmp = tempfile.mkstemp(prefix=f".{key}.", suffix=".new", dir=path.parent)
            try:
                with os.fdopen(fd, "wb") as f:
                    f.write(body)
                try:
                    os.link(tmp, path)
                    return None
                except FileExistsError:
                    pass
            finally:
                Path(tmp).unlink(missing_ok=True)
            st = self.claim_state(key)
            if st is None:
                continue  # released meanwhile: try again
            if st.holder is not None and st.holder.run_id == me.run_id:
                return None
            if st.alive:
                return st
            self._break(path, st)
        return self.claim_state(key)

    def _break(self, path: Path, st: ClaimState) -> None:
        """Remove a dead claim, unless it changed since it was read (then the next try sees
        the new one)."""
        try:
            now = path.read_bytes()
        except FileNotFoundError:
            return
        if st.holder is None or json.loads(now or b"null") == st.holder.to_json():
            path.unlink(missing_ok=True)

    def claim_state(self, key: str, now: float | None = None) -> ClaimState | None:
        """The claim on ``key`` and whether its run lives; None when nobody claims it."""
        path = self.claim_path(key)
        now = time.time() if now is None else now
        try:
            text = path.read_text()
            mtime = path.stat().st_mtime
        except FileNotFoundError:
            return None
        try:
            h = Holder.from_json(json.loads(text))
        except (ValueError, KeyError, TypeError):
            alive = mtime + DEFAULT_TTL_S > now
            return ClaimState(key, path, None, alive, ("damaged or empty claim file; taken over once it is older than "
                                                       f"{DEFAULT_TTL_S:.0f} s") if alive else "damaged or empty claim file older than the TTL")
        lease: LeaseState = read_lease(self.root, h.run_id, now)  # no lease file: its run has ended (dead)
        return ClaimState(key, path, h, lease.alive, lease.why)

    def release_claim(self, key: str, me: Holder) -> None:
        path = self.claim_path(key)
        try:
            info = json.loads(path.read_text())
        except (OSError, ValueError):
            return
        if isinstance(info, dict) and info.get("run_id") == me.run_id:
            path.unlink(missing_ok=True)

    def claims(self) -> list[ClaimState]:
        d = self.root / CLAIMS
        if not d.is_dir():
            return []
        out = []
        for p in sorted(d.iterdir()):
            if p.name.startswith("."):
                continue
            st = self.claim_state(p.name)
            if st is not None:
                out.append(st)
        return out

    def leases(self) -> list[LeaseState]:
        return list_leases(self.root)

    def break_claim(self, key: str) -> bool:
        """Remove a claim whatever its state (``focal-prep unlock``)."""
        p = self.claim_path(key)
        existed = p.exists()
        p.unlink(missing_ok=True)
        return existed

    def break_lease(self, run_id: str) -> bool:
        p = self.root / LEASES / f"{run_id}.json"
        existed = p.exists()
        p.unlink(missing_ok=True)
        return existed
