"""Leases: who holds a piece of the output root, and whether that holder still lives.

Every run holds one lease, ``<output_root>/cache/.leases/<run_id>.json``: the host, its boot
id, the process id and that process's start time, and a time to live. A heartbeat thread
renews it (touches the file) several times per TTL while the run lives. Everything a run
holds refers to its lease by ``run_id``: its claims on units (``.claims/``), the temporary
folders its workers write (``.tmp-<name>-r<run_id>-...``), the release it commits. So one
question decides them all: is that lease alive?

- On the lease's own host (same host name and boot id): alive while its process runs (the
  start time tells a reused pid from the original one). A different boot id: dead.
- From any other host: alive until its file's modification time plus its TTL has passed
  (the heartbeat keeps moving it). A new head node after a cluster loss thus takes over a
  dead head node's claims once they expire, without being told.
- A lease (or claim) file that cannot be read is reported with its path and counts as alive
  until its own modification time plus the default TTL has passed; then it is taken over.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
import time
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ..atomic import pid_alive, write_bytes_atomic

log = logging.getLogger("focal_prep")

LEASES = ".leases"
DEFAULT_TTL_S = 300.0  # clocks of NFS clients and servers drift; a generous TTL costs only a late takeover


def boot_id() -> str:
    """This machine's boot id (Linux); a reboot makes every lease of the old boot dead."""
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return "unknown"


def process_start(pid: int) -> int | None:
    """The start time of ``pid`` in clock ticks since boot (Linux), or None if unknown: a pid
    reused by another process has another start time."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    try:
        return int(stat.rsplit(")", 1)[1].split()[19])  # field 22; the name in () may hold spaces
    except (IndexError, ValueError):
        return None


@dataclass(frozen=True)
class Holder:
    """Who holds a lease (the content of a lease file; claims carry the same fields)."""

    run_id: str
    host: str
    boot_id: str
    pid: int
    start: int | None
    ttl_s: float
    since: float
    command: str = ""

    @classmethod
    def me(cls, run_id: str, ttl_s: float, command: str = "") -> "Holder":
        pid = os.getpid()
        return cls(run_id, socket.gethostname(), boot_id(), pid, process_start(pid), float(ttl_s), time.time(), command)

    @classmethod
    def from_json(cls, d: Any) -> "Holder":
        if not isinstance(d, dict):
            raise ValueError("not a mapping")
        return cls(str(d["run_id"]), str(d["host"]), str(d["boot_id"]), int(d["pid"]), None if d.get("start") is None else int(d["start"]),
                   float(d["ttl_s"]), float(d["since"]), str(d.get("command", "")))

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    def describe(self) -> str:
        return f"run {self.run_id} (pid {self.pid} on {self.host}, since {time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(self.since))})"


def holder_alive(h: Holder, renewed: float, now: float | None = None) -> tuple[bool, str]:
    """(alive, why) for a holder whose lease file was last renewed at ``renewed`` (its mtime)."""
    now = time.time() if now is None else now
    if h.host == socket.gethostname():
        if h.boot_id != boot_id():
            return False, "its host has rebooted since"
        if not pid_alive(h.pid):
            return False, "its process is gone"
        if h.start is not None and process_start(h.pid) not in (None, h.start):
            return False, "its process is gone (the pid belongs to another process now)"
        return True, "its process runs on this host"
    if renewed + h.ttl_s > now:
        return True, f"renewed {now - renewed:.0f} s ago on {h.host} (expires after {h.ttl_s:.0f} s)"
    return False, f"expired: last renewed {now - renewed:.0f} s ago on {h.host} (TTL {h.ttl_s:.0f} s)"


@dataclass
class LeaseState:
    """What a reader knows about one lease (for status, waiting messages and cleaning)."""

    run_id: str
    path: Path
    holder: Holder | None  # None: the file is missing or cannot be read
    alive: bool
    why: str


def lease_path(cache_root: Path, run_id: str) -> Path:
    return Path(cache_root) / LEASES / f"{run_id}.json"


def read_lease(cache_root: Path, run_id: str, now: float | None = None) -> LeaseState:
    path = lease_path(cache_root, run_id)
    return read_lease_file(path, run_id, now)


def read_lease_file(path: Path, run_id: str | None = None, now: float | None = None) -> LeaseState:
    run_id = run_id or path.stem
    now = time.time() if now is None else now
    try:
        st = path.stat()
        text = path.read_text()
    except FileNotFoundError:
        return LeaseState(run_id, path, None, False, "its run has ended (no lease file)")
    except OSError as e:
        return LeaseState(run_id, path, None, True, f"lease file {path} cannot be read ({e.strerror}); taken over after its TTL")
    try:
        h = Holder.from_json(json.loads(text))
    except (ValueError, KeyError, TypeError):
        alive = st.st_mtime + DEFAULT_TTL_S > now
        return LeaseState(run_id, path, None, alive, f"lease file {path} is damaged or empty; "
                          + ("taken over once it is older than " f"{DEFAULT_TTL_S:.0f} s" if alive else "older than its TTL: taken over"))
    alive, why = holder_alive(h, st.st_mtime, now)
    return LeaseState(run_id, path, h, alive, why)


class RunLease:
    """This run's lease: written at start, renewed by a heartbeat thread, removed at the end."""

    def __init__(self, cache_root: Path, ttl_s: float = DEFAULT_TTL_S, command: str = "") -> None:
        self.cache_root = Path(cache_root)
        self.run_id = f"{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:8]}"
        self.ttl_s = float(ttl_s)
        self.holder = Holder.me(self.run_id, self.ttl_s, command)
        self.path = lease_path(self.cache_root, self.run_id)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> "RunLease":
        self.acquire()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def acquire(self) -> None:
        write_bytes_atomic(self.path, (json.dumps(self.holder.to_json(), sort_keys=True) + "\n").encode())
        self._thread = threading.Thread(target=self._beat, name="focal-prep-lease", daemon=True)
        self._thread.start()

    def _beat(self) -> None:
        every = max(0.05, self.ttl_s / 4)
        while not self._stop.wait(every):
            try:
                os.utime(self.path)
            except FileNotFoundError:  # broken by `focal-prep unlock`: say so once, then stop renewing
                log.warning("this run's lease %s was removed (focal-prep unlock?); its claims may be taken over", self.path, extra={"stage": "-", "episode": "-"})
                return
            except OSError:
                pass  # a passing filesystem error: the next beat tries again

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self.path.unlink(missing_ok=True)


def list_leases(cache_root: Path, now: float | None = None) -> list[LeaseState]:
    d = Path(cache_root) / LEASES
    if not d.is_dir():
        return []
    return [read_lease_file(p, None, now) for p in sorted(d.glob("*.json"))]
