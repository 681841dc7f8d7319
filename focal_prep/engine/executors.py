"""Executors decide *how* units run; they know nothing about what a unit computes.

An executor receives picklable ``UnitTask``s as the runner finds them ready and calls
``execute_unit`` on each: in this process (``SerialExecutor``), in local worker processes
(``LocalProcessExecutor``) or on a Ray cluster (``ray_executor.RayExecutor``, with each
stage's declared resources, ``StageSpec.resources``, as its request). The streaming protocol
is the ``Executor`` base class.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import os
import socket
import time
import traceback
from collections import deque
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterator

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
    # stages with no units left when this one was sent: the worker drops their models first
    finished_stages: tuple[str, ...] = ()


@dataclass
class UnitResult:
    stage: str
    unit: str
    episode: int | None
    status: str  # "ok" | "excluded" | "failed"
    message: str = ""
    seconds: float = 0.0
    summary: dict[str, Any] = field(default_factory=dict)
    # a failure's kind: "input" (a FocalPrepError: bad input, the same on every attempt),
    # "unexpected" (any other exception: worth a retry), "worker" (the worker died)
    error_kind: str = ""
    # where it ran (never written to a record: records must not depend on the machine)
    worker: dict[str, Any] = field(default_factory=dict)


def _worker_info(started: float) -> dict[str, Any]:
    from .models import BUILDS

    return {"pid": os.getpid(), "host": socket.gethostname(), "started": started,
            "cuda_visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES"), "model_builds": dict(BUILDS)}


def execute_unit(task: UnitTask) -> UnitResult:
    """Run one unit into a private temporary folder, write its record, rename it into place."""
    ctx = task.context
    ep = ctx.episode.episode_index if ctx.episode else None
    t0, started = time.perf_counter(), time.time()
    tmp = make_tmp_dir(task.final_dir.parent, task.final_dir.name)
    ctx.out_dir = tmp
    ctx.fingerprint = task.fingerprint
    excluded = None
    summary: dict[str, Any] = {}
    from .models import drop_stage_models, set_current_stage

    if task.finished_stages:
        drop_stage_models(task.finished_stages)
    set_current_stage(task.spec.name)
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
        return UnitResult(task.spec.name, task.unit, ep, "failed", str(e), time.perf_counter() - t0, error_kind="input")
    except Exception as e:  # a bug, not bad input: keep the traceback for the report
        _rm(tmp)
        msg = f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=6)}"
        return UnitResult(task.spec.name, task.unit, ep, "failed", msg, time.perf_counter() - t0, error_kind="unexpected")
    except BaseException:
        _rm(tmp)
        raise
    status = "excluded" if excluded else "ok"
    return UnitResult(task.spec.name, task.unit, ep, status, excluded or "", time.perf_counter() - t0, summary, worker=_worker_info(started))


def unit_log_path(task: UnitTask) -> Path:
    """``<output_root>/logs/<stage>/<unit>.log``: one file per unit, one header per attempt."""
    cfg = task.context.config
    return cfg.path(cfg.output_root) / "logs" / task.spec.name / f"{task.unit}.log"


@contextlib.contextmanager
def capture_unit_log(path: Path, header: str) -> Iterator[None]:
    """Append the log records made while the block runs to ``path`` (focal_prep's INFO and up,
    other libraries' WARNING and up). For worker processes: their records would otherwise be
    lost with the worker."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(path, mode="a", encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    handler.setLevel(logging.INFO)
    root, ours = logging.getLogger(), logging.getLogger("focal_prep")
    old_level = ours.level
    if old_level == logging.NOTSET or old_level > logging.INFO:
        ours.setLevel(logging.INFO)
    root.addHandler(handler)
    try:
        handler.stream.write(f"--- {header}\n")
        handler.flush()
        yield
    finally:
        root.removeHandler(handler)
        ours.setLevel(old_level)
        handler.close()


def run_unit_logged(task: UnitTask, attempt: int = 1) -> UnitResult:
    """What a worker process runs: ``execute_unit`` with the unit's log kept in its file."""
    header = f"{task.spec.name} {task.unit} attempt {attempt} on {socket.gethostname()} pid {os.getpid()} at {time.strftime('%Y-%m-%dT%H:%M:%S')}"
    with capture_unit_log(unit_log_path(task), header):
        res = execute_unit(task)
        lg = logging.getLogger("focal_prep.unit")
        if res.status == "failed":
            lg.error("failed after %.2fs: %s", res.seconds, res.message)
        else:
            lg.info("%s in %.2fs%s", res.status, res.seconds, f": {res.message}" if res.message else "")
    return res


def _rm(path: Path) -> None:
    import shutil

    shutil.rmtree(path, ignore_errors=True)


class Executor:
    """How units run. The runner streams units in as soon as they are ready:

    - ``start(specs, counts)``: the stages this run may submit and how many units of each
      (before the first ``submit``);
    - ``free_slots(spec)``: how many more units of that stage may be submitted now (bounded
      in-flight submission is the executor's rule, per stage or overall);
    - ``submit(task)`` and ``poll(timeout)``: hand a unit over; collect finished ones (a unit
      the executor retries internally is returned once, with its last attempt's result);
    - ``stage_done(name)``: that stage will get no more units (free its workers);
    - ``finish()`` at the end of a run, ``abort()`` on Ctrl-C or an error (stop now).
    """

    def start(self, specs: list[StageSpec], counts: dict[str, int] | None = None) -> None:
        pass

    def free_slots(self, spec: StageSpec) -> int:
        raise NotImplementedError

    def submit(self, task: UnitTask) -> None:
        raise NotImplementedError

    def poll(self, timeout: float) -> list[UnitResult]:
        raise NotImplementedError

    def busy(self) -> bool:
        """Units submitted whose results have not been returned yet."""
        raise NotImplementedError

    def stage_done(self, name: str) -> None:
        pass

    def finish(self) -> None:
        pass

    def abort(self) -> None:
        self.finish()


class SerialExecutor(Executor):
    """Runs units one after another in this process (default; easiest to debug)."""

    def __init__(self) -> None:
        self._next: UnitTask | None = None

    def free_slots(self, spec: StageSpec) -> int:
        return 0 if self._next is not None else 1

    def submit(self, task: UnitTask) -> None:
        assert self._next is None, "SerialExecutor runs one unit at a time"
        self._next = task

    def busy(self) -> bool:
        return self._next is not None

    def poll(self, timeout: float) -> list[UnitResult]:
        task, self._next = self._next, None
        return [execute_unit(task)] if task is not None else []

    def stage_done(self, name: str) -> None:
        from .models import drop_stage_models

        drop_stage_models([name])


def visible_gpus() -> list[str]:
    """GPU ids this process may hand out: ``CUDA_VISIBLE_DEVICES`` when set, else every GPU
    that torch sees (no torch or no CUDA: none)."""
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    if env is not None:
        return [g.strip() for g in env.split(",") if g.strip() and g.strip() != "-1"]
    try:
        import torch

        return [str(i) for i in range(torch.cuda.device_count())]
    except Exception:
        return []


def _worker_init(gpu_queue=None) -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it stops the workers
    if gpu_queue is not None:  # one GPU per worker, before anything in it touches CUDA
        os.environ["CUDA_VISIBLE_DEVICES"] = gpu_queue.get()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import cv2

        cv2.setNumThreads(1)
    except Exception:
        pass
    # warnings reach the console; INFO and up go to the unit's log file only (run_unit_logged)
    console = logging.StreamHandler()
    console.setLevel(logging.WARNING)
    console.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    logging.getLogger().addHandler(console)


class LocalProcessExecutor(Executor):
    """Runs units in N local worker processes (spawned: safe with torch and OpenCV threads).

    One pool serves every stage of the run, so units of independent stages (geometry and
    motion) run side by side and a model-backed stage builds its model once per worker. At
    most ``2 * workers`` units are in flight. A worker that dies (killed, out of memory) fails
    only the units it held: they are retried once in a fresh pool before being reported.
    ``abort`` (Ctrl-C) cancels the queued units and stops the workers within seconds. When a
    stage of the run declares GPUs, each worker gets one GPU. Each unit's log records go to
    ``<output_root>/logs/<stage>/<unit>.log``.
    """

    def __init__(self, workers: int, max_in_flight: int | None = None, retries: int = 1) -> None:
        if workers < 1:
            raise ValueError("workers must be >= 1")
        self.workers = workers
        self.max_in_flight = max_in_flight or 2 * workers
        self.retries = retries
        self._pin_gpus: bool | None = None
        self._pool: ProcessPoolExecutor | None = None
        self._pending: dict[Any, UnitTask] = {}
        self._retry: deque[UnitTask] = deque()
        self._attempts: dict[tuple[str, str, str], int] = {}  # worker deaths per unit, until it is reported

    def start(self, specs: list[StageSpec], counts: dict[str, int] | None = None) -> None:
        self._pin_gpus = any(s.resources.gpus > 0 for s in specs)
        self._finished = set()

    def stage_done(self, name: str) -> None:
        self._finished.add(name)  # the next units sent tell their worker to drop its models

    def _new_pool(self) -> ProcessPoolExecutor:
        ctx = mp.get_context("spawn")
        gpu_queue = None
        gpus = visible_gpus() if self._pin_gpus else []
        if gpus:  # worker i gets GPU i mod n (one teacher per GPU)
            gpu_queue = ctx.Manager().Queue()
            for i in range(self.workers * (self.retries + 2)):  # replacements after a death too
                gpu_queue.put(gpus[i % len(gpus)])
        return ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx, initializer=_worker_init, initargs=(gpu_queue,))

    def free_slots(self, spec: StageSpec) -> int:
        return self.max_in_flight - len(self._pending) - len(self._retry)

    def busy(self) -> bool:
        return bool(self._pending or self._retry)

    def submit(self, task: UnitTask) -> None:
        if self._pin_gpus is None:  # used without start(): decide from the first unit
            self._pin_gpus = task.spec.resources.gpus > 0
        if self._pool is None:
            self._pool = self._new_pool()
        if self._finished and set(task.finished_stages) != self._finished:
            task = replace(task, finished_stages=tuple(sorted(self._finished)))
        try:
            self._pending[self._pool.submit(run_unit_logged, task, self._attempts.get(_unit_key(task), 0) + 1)] = task
        except BrokenProcessPool:
            self._retry.append(task)  # resubmitted to a fresh pool by poll()

    def poll(self, timeout: float) -> list[UnitResult]:
        if self._retry and (self._pool is None or self._broken()):
            self._replace_pool()
        while self._retry and self._pool is not None and not self._broken():
            self.submit(self._retry.popleft())
        if not self._pending:
            return []
        done, _ = wait(self._pending, return_when=FIRST_COMPLETED, timeout=timeout)
        results: list[UnitResult] = []
        broken = False
        for f in done:
            t = self._pending.pop(f)
            try:
                results.append(f.result())
                self._attempts.pop(_unit_key(t), None)
            except BrokenProcessPool as e:  # a worker died: every unit it held failed
                broken = True
                n = self._attempts.get(_unit_key(t), 0)
                if n < self.retries:
                    self._attempts[_unit_key(t)] = n + 1
                    self._retry.append(t)
                else:
                    self._attempts.pop(_unit_key(t), None)
                    ep = t.context.episode.episode_index if t.context.episode else None
                    results.append(UnitResult(t.spec.name, t.unit, ep, "failed", f"worker died (tried {n + 1} times): {type(e).__name__}: {e}", error_kind="worker"))
        if broken:
            for f, t in list(self._pending.items()):  # the others of the broken pool: retried too
                self._retry.append(t)
                self._pending.pop(f)
            self._replace_pool()
        return results

    def _broken(self) -> bool:
        return bool(getattr(self._pool, "_broken", False))

    def _replace_pool(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
        self._pool = self._new_pool()

    def finish(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
        self._pool = None
        self._pending.clear()
        self._retry.clear()

    def abort(self) -> None:
        if self._pool is not None:
            _stop_pool(self._pool)
        self._pool = None
        self._pending.clear()
        self._retry.clear()


def _unit_key(task: UnitTask) -> tuple[str, str, str]:
    """A unit's identity for retry counting (not ``id(task)``: Python reuses a freed task's
    id for a later one, which then inherited its death count)."""
    return (task.spec.name, task.unit, task.fingerprint)


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel queued units and stop the workers now (Ctrl-C): a unit being written is left as a
    temporary folder that the next run removes; nothing partial is ever committed."""
    procs = list(getattr(pool, "_processes", {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        try:
            p.terminate()
        except Exception:
            pass
    for p in procs:
        try:
            p.join(timeout=3)
        except Exception:
            pass


def make_executor(workers: int) -> Executor:
    if workers < 1:
        raise ValueError(f"--workers must be at least 1 (got {workers})")
    return SerialExecutor() if workers == 1 else LocalProcessExecutor(workers)
