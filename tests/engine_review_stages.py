"""Stages for tests/test_engine_review.py (imported by worker processes, so they live in a
module of their own)."""

from __future__ import annotations

import time
from pathlib import Path

from focal_prep.errors import DataError
from focal_prep.stages.geometry import GeometryStage


class GeometryExcludedAfterMotion(GeometryStage):
    """Episode 1's geometry unit finds bad input only once the episode's motion unit (a later
    stage, which does not read geometry) has committed a new record: the exclusion arrives
    after a later stage's unit of the episode already finished."""

    def run(self, ctx):
        if ctx.episode.episode_index != 1:
            return super().run(ctx)
        root = Path(ctx.config.path(ctx.config.output_root))
        before = int((root / "motion-records-before").read_text())
        deadline = time.monotonic() + 600
        while len(list((root / "cache" / "motion" / "ep_000001").glob("*/record.json"))) <= before and time.monotonic() < deadline:
            time.sleep(0.05)
        raise DataError("the geometry teacher found the episode unusable", episode=1)
