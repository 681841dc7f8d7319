"""Stages for tests/test_engine_contracts.py (imported by worker processes, so they live in a
module of their own). Markers under ``<output_root>/markers`` record attempts and order units
across workers."""

from __future__ import annotations

import os
import time
from pathlib import Path

from focal_prep.errors import TransientError
from focal_prep.stages.ingest import IngestStage


def _markers(ctx) -> Path:
    d = Path(ctx.config.path(ctx.config.output_root)) / "markers"
    d.mkdir(parents=True, exist_ok=True)
    return d


def _attempt(ctx) -> int:
    """Count this unit's attempts on disk (one line per attempt)."""
    f = _markers(ctx) / f"{ctx.stage}-{ctx.episode.episode_index}-attempts"
    with open(f, "a") as fh:
        fh.write(f"{os.getpid()}\n")
    return len(f.read_text().splitlines())


class FourInFlightOneDies(IngestStage):
    """Every unit waits until all four have started (so four are in flight at once); then the
    unit of episode 1 kills its worker on its first attempt, while the others are still running."""

    def run(self, ctx):
        d = _markers(ctx)
        n = _attempt(ctx)
        ep = ctx.episode.episode_index
        (d / f"start-{ep}-{n}").touch()
        deadline = time.monotonic() + 120
        while len(list(d.glob("start-*-1"))) < 4 and time.monotonic() < deadline:
            time.sleep(0.05)
        if ep == 1 and n == 1:
            os._exit(1)
        if n == 1:  # still in flight when the other worker dies
            deadline = time.monotonic() + 120
            while not (d / "start-1-2").exists() and time.monotonic() < deadline:
                time.sleep(0.05)
        return super().run(ctx)


class TransientOnce(IngestStage):
    """A model server that answers 503 once: the first attempt of every unit fails."""

    def run(self, ctx):
        if _attempt(ctx) == 1:
            raise TransientError("the model server answered 503 Service Unavailable")
        return super().run(ctx)


class AlwaysTransient(IngestStage):
    def run(self, ctx):
        _attempt(ctx)
        raise TransientError("CUDA out of memory (a GPU shared with another job)")


class Buggy(IngestStage):
    def run(self, ctx):
        _attempt(ctx)
        return {"x": [1, 2][5]}  # IndexError: a bug, not bad input


class BarrierIngest(IngestStage):
    """Waits (up to 60 s) until every episode's unit has started: only units that run at the
    same time see each other (the summary's ``saw``)."""

    def run(self, ctx):
        d = _markers(ctx)
        (d / f"barrier-{ctx.episode.episode_index}").touch()
        n = len(ctx.config.split.assign.get("all", [])) or 2
        deadline = time.monotonic() + 60
        while len(list(d.glob("barrier-*"))) < n and time.monotonic() < deadline:
            time.sleep(0.05)
        return {"saw": len(list(d.glob("barrier-*"))) >= n, "thread": __import__("threading").current_thread().name, "pid": os.getpid()}
