"""Stages for tests/test_streaming_review.py (imported by worker processes, so they live in a
module of their own). Markers under ``<output_root>/markers`` order the units across workers."""

from __future__ import annotations

import os
import time
from pathlib import Path

from focal_prep.errors import DataError
from focal_prep.stages.geometry import GeometryStage
from focal_prep.stages.ingest import IngestStage
from focal_prep.stages.motion import MotionStage


def _markers(ctx) -> Path:
    d = Path(ctx.config.path(ctx.config.output_root)) / "markers"
    d.mkdir(parents=True, exist_ok=True)
    return d


def _wait_for(path: Path, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists() and time.monotonic() < deadline:
        time.sleep(0.05)


class ExcludingGeometry(GeometryStage):
    """Episode 0 is unusable: raised once motion of episode 0 has started too."""

    def run(self, ctx):
        d = _markers(ctx)
        if ctx.episode.episode_index == 0:
            (d / "geometry-0-start").touch()
            _wait_for(d / "motion-0-start")
            (d / "geometry-0-raised").touch()
            raise DataError("geometry: bad frame", episode=0, frame=3)
        return {}


class ExcludingMotion(MotionStage):
    """Episode 0 is unusable here too, and motion says so after geometry has."""

    def run(self, ctx):
        d = _markers(ctx)
        if ctx.episode.episode_index == 0:
            (d / "motion-0-start").touch()
            _wait_for(d / "geometry-0-raised")
            time.sleep(0.5)
            raise DataError("motion: bad frame", episode=0, frame=3)
        return {}


class DyingOnceIngest(IngestStage):
    """Kills its worker on the first attempt of each episode (counted on disk)."""

    def run(self, ctx):
        d = _markers(ctx)
        m = d / f"ingest-{ctx.episode.episode_index}-died"
        if not m.exists():
            m.touch()
            os._exit(1)
        return {}


def _noop(base):
    return type(f"Noop{base.__name__}", (base,), {"run": lambda self, ctx: {}})


from focal_prep.stages.annotate import AnnotateStage  # noqa: E402
from focal_prep.stages.masks import MasksStage  # noqa: E402
from focal_prep.stages.pool import PoolStage  # noqa: E402

NoopIngest, NoopAnnotate, NoopMasks = _noop(IngestStage), _noop(AnnotateStage), _noop(MasksStage)
NoopGeometry, NoopMotion = _noop(GeometryStage), _noop(MotionStage)


class UnusablePool(PoolStage):
    """Every episode is unusable: the stats unit then finds its train split empty."""

    def run(self, ctx):
        raise DataError("pool: no valid rows", episode=ctx.episode.episode_index)
