"""Stages that misbehave on purpose, for tests/test_ray_executor.py (imported by Ray workers,
so they live in a module of their own). Each attempt is counted with a marker file under
``<output_root>/markers``, which every worker sees."""

from __future__ import annotations

import os
from pathlib import Path

from focal_prep.errors import TransientError
from focal_prep.stages.ingest import IngestStage
from focal_prep.stages.motion import MotionStage


def _attempt(ctx) -> int:
    """This unit's attempt number (1 on the first call), counted on disk."""
    d = Path(ctx.config.path(ctx.config.output_root)) / "markers"
    d.mkdir(parents=True, exist_ok=True)
    n = len(list(d.glob(f"{ctx.stage}-{ctx.episode.episode_index}-*"))) + 1
    (d / f"{ctx.stage}-{ctx.episode.episode_index}-{n}").touch()
    return n


class FlakyIngest(IngestStage):
    """A transient failure (a server that did not answer): episode 0 on its first attempt,
    episode 1 on every attempt."""

    def run(self, ctx):
        n = _attempt(ctx)
        if ctx.episode.episode_index == 1 or n == 1:
            raise TransientError(f"flaky ingest, attempt {n}")
        return super().run(ctx)


class CrashingMotion(MotionStage):
    """Writes half a unit, then kills its worker process, on its first attempt."""

    def run(self, ctx):
        if _attempt(ctx) == 1:
            (ctx.out_dir / "motion.npz").write_bytes(b"partial")
            os._exit(1)
        return super().run(ctx)
