"""Executors decide *how* units run; they know nothing about what a unit computes.

An executor receives picklable ``UnitTask``s and calls ``execute_unit`` on each, in this
process (``SerialExecutor``) or in local worker processes (``LocalProcessExecutor``). A Ray
executor only has to ship the same tasks to ``execute_unit`` on remote workers, with each
stage's declared resources (``StageSpec.resources``) as its per-task request.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import time
import traceback
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from .. import __version__
from ..atomic import commit_dir, make_tmp_dir, write_json_atomic
from ..errors import DataError, FocalPrepError
from .stage import StageSpec, UnitContext
from .store import RECORD


@dataclass
class UnitTask:
    spec: StageSpec
    unit: str
    fingerprint: str
    inputs: dict[str, Any]
    final_dir: Path
    context: UnitContext
    exclude_on_data_error: bool = False


@dataclass
class UnitResult:
    stage: str
    unit: str
    episode: int | None
    status: str  # "ok" | "excluded" | "failed"
    message: str = ""
    seconds: float = 0.0
    summary: dict[str, Any] = field(default_factory=dict)


def execute_unit(task: UnitTask) -> UnitResult:
    """Run one unit into a private temporary folder, write its record, rename it into place."""
    ctx = task.context
    ep = ctx.episode.episode_index if ctx.episode else None
    t0 = time.perf_counter()
    tmp = make_tmp_dir(task.final_dir.parent, task.final_dir.name)
    ctx.out_dir = tmp
    ctx.fingerprint = task.fingerprint
    excluded = None
    summary: dict[str, Any] = {}
    try:
        stage = task.spec.load_class()()
        try:
            summary = stage.run(ctx) or {}
        except DataError as e:
            if not task.exclude_on_data_error:
                raise
            excluded = str(e)
            for p in tmp.iterdir():  # an excluded unit keeps no partial output
                if p.is_file():
                    p.unlink()
        outputs = {p.name: p.stat().st_size for p in sorted(tmp.rglob("*")) if p.is_file()}
        record = {
            "stage": task.spec.name,
            "unit": task.unit,
            "fingerprint": task.fingerprint,
            "inputs": task.inputs,
            "summary": summary,
            "outputs": outputs,
            "excluded": excluded,
            "focal_prep_version": __version__,
        }
        write_json_atomic(tmp / RECORD, record)
        commit_dir(tmp, task.final_dir)
    except FocalPrepError as e:
        _rm(tmp)
        return UnitResult(task.spec.name, task.unit, ep, "failed", str(e), time.perf_counter() - t0)
    except Exception as e:  # a bug, not bad input: keep the traceback for the report
        _rm(tmp)
        msg = f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=6)}"
        return UnitResult(task.spec.name, task.unit, ep, "failed", msg, time.perf_counter() - t0)
    except BaseException:
        _rm(tmp)
        raise
    status = "excluded" if excluded else "ok"
    return UnitResult(task.spec.name, task.unit, ep, status, excluded or "", time.perf_counter() - t0, summary)


def _rm(path: Path) -> None:
    import shutil

    shutil.rmtree(path, ignore_errors=True)


class Executor:
    def map(self, tasks: list[UnitTask], on_result: Callable[[UnitResult], None]) -> None:
        raise NotImplementedError


class SerialExecutor(Executor):
    """Runs units one after another in this process (default; easiest to debug)."""

    def map(self, tasks: list[UnitTask], on_result: Callable[[UnitResult], None]) -> None:
        for t in tasks:
            on_result(execute_unit(t))


def _worker_init() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import cv2

        cv2.setNumThreads(1)
    except Exception:
        pass
    logging.basicConfig(level=logging.WARNING)


class LocalProcessExecutor(Executor):
    """Runs units in N local worker processes (spawned: safe with torch and OpenCV threads)."""

    def __init__(self, workers: int) -> None:
        self.workers = workers

    def map(self, tasks: list[UnitTask], on_result: Callable[[UnitResult], None]) -> None:
        if not tasks:
            return
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx, initializer=_worker_init) as pool:
            pending = {pool.submit(execute_unit, t): t for t in tasks}
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    t = pending.pop(f)
                    try:
                        on_result(f.result())
                    except Exception as e:  # the worker died (killed, out of memory)
                        ep = t.context.episode.episode_index if t.context.episode else None
                        on_result(UnitResult(t.spec.name, t.unit, ep, "failed", f"worker died: {type(e).__name__}: {e}"))


def make_executor(workers: int) -> Executor:
    return SerialExecutor() if workers <= 1 else LocalProcessExecutor(workers)
