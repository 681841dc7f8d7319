"""Stages that only record when they ran, for tests/test_streaming.py (imported by worker
processes, so they live in a module of their own).

A unit marks its start in ``<output_root>/markers``. Geometry of episode 0 then waits (up
to 60 s) for motion of episode 0 to start, and motion of episode 1 waits for the pool unit
of episode 0 to start. Under a stage barrier neither can happen while the waiting unit
runs, so the summary's ``saw`` is False; when units stream, it is True.
"""

from __future__ import annotations

import time
from pathlib import Path

from focal_prep.stages.geometry import GeometryStage
from focal_prep.stages.motion import MotionStage
from focal_prep.stages.pool import PoolStage

WAITS_FOR = {("geometry", 0): ("motion", 0), ("motion", 1): ("pool", 0)}
TIMEOUT_S = 60.0


def _timed(stage: str, ctx) -> dict:
    markers = Path(ctx.config.path(ctx.config.output_root)) / "markers"
    markers.mkdir(parents=True, exist_ok=True)
    ep = ctx.episode.episode_index
    (markers / f"{stage}-{ep}").touch()
    other = WAITS_FOR.get((stage, ep))
    saw = None
    if other is not None:
        deadline = time.monotonic() + TIMEOUT_S
        while not (saw := (markers / f"{other[0]}-{other[1]}").exists()) and time.monotonic() < deadline:
            time.sleep(0.05)
    return {"saw": saw}


class TimedGeometry(GeometryStage):
    def run(self, ctx):
        return _timed("geometry", ctx)


class TimedMotion(MotionStage):
    def run(self, ctx):
        return _timed("motion", ctx)


class TimedPool(PoolStage):
    def run(self, ctx):
        return _timed("pool", ctx)
