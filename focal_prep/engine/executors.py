"""Executors decide *how* units run; they know nothing about what a unit computes.

An executor receives picklable ``UnitTask``s as the runner finds them ready and calls
``execute_unit`` on each: in this process (``SerialExecutor``), in worker processes it owns
(``LocalProcessExecutor``) or on a Ray cluster (``ray_executor.RayExecutor``, with each
stage's resources, which its configured backend declares, as its request). The streaming
protocol is the ``Executor`` base class. Executors do not retry: they report each failure
with its class (``errors.failure_kind``) and the runner retries transient ones.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import multiprocessing as mp
import os
import signal
import socket
import threading
import time
import traceback
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from multiprocessing.connection import wait as wait_connections
from pathlib import Path
from typing import Any, Iterator

from .. import __version__
from ..atomic import commit_dir, make_tmp_dir, write_json_atomic
from ..errors import DataError, failure_kind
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
    run_id: str = ""  # the run's lease: its temporaries are named after it
    replace: bool = False  # a forced recompute replaces a committed unit folder
    attempt: int = 1


@dataclass
class UnitResult:
    stage: str
    unit: str
    episode: int | None
    status: str  # "ok" | "excluded" | "failed"
    message: str = ""
    seconds: float = 0.0
    summary: dict[str, Any] = field(default_factory=dict)
    # a failure's class (errors.failure_kind): "data", "config", "transient" or "bug"
    error_kind: str = ""
    # the committed record's output digests (planner.record_digests): downstream units key on them
    digests: dict[str, Any] | None = None
    # where it ran (never written to a record: records must not depend on the machine)
    worker: dict[str, Any] = field(default_factory=dict)


def _worker_info(started: float) -> dict[str, Any]:
    from .models import BUILDS

    return {"pid": os.getpid(), "host": socket.gethostname(), "started": started,
            "cuda_visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES"), "model_builds": dict(BUILDS)}


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def execute_unit(task: UnitTask) -> UnitResult:
    """Run one unit into a private temporary folder, write its record (with the SHA-256 of
    every file it wrote), rename it into place."""
    from .planner import record_digests

    ctx = task.context
    ep = ctx.episode.episode_index if ctx.episode else None
    t0, started = time.perf_counter(), time.time()
    tmp = make_tmp_dir(task.final_dir.parent, task.final_dir.name, owner=task.run_id or None)
    ctx.out_dir = tmp
    ctx.fingerprint = task.fingerprint
    ctx.run_id = task.run_id
    excluded = None
    summary: dict[str, Any] = {}
    from .models import drop_stage_models, set_current_stage, set_unit_gpus

    if task.finished_stages:
        drop_stage_models(task.finished_stages)
    set_current_stage(task.spec.name)
    set_unit_gpus(task.spec.resources.gpus)
    try:
        stage = task.spec.load_class()()
        try:
            summary = stage.run(ctx) or {}
        except DataError as e:
            if not task.exclude_on_data_error:
                raise
            excluded = str(e)
            for p in sorted(tmp.rglob("*"), reverse=True):  # an excluded unit keeps no partial output
                p.unlink() if p.is_file() else p.rmdir()
        files = sorted(p for p in tmp.rglob("*") if p.is_file())
        record = {
            "stage": task.spec.name,
            "unit": task.unit,
            "fingerprint": task.fingerprint,
            "inputs": task.inputs,
            "summary": summary,
            "outputs": {p.relative_to(tmp).as_posix(): p.stat().st_size for p in files},
            "digests": {p.relative_to(tmp).as_posix(): _file_sha256(p) for p in files},
            "excluded": excluded,
            "focal_prep_version": __version__,
        }
        write_json_atomic(tmp / RECORD, record)
        if not commit_dir(tmp, task.final_dir, replace=task.replace, owner=task.run_id or None):
            import json  # another writer committed this fingerprint first: its record is the answer

            record = json.loads((task.final_dir / RECORD).read_text())
    except BaseException as e:
        _rm(tmp)
        if not isinstance(e, Exception):
            raise  # KeyboardInterrupt, SystemExit
        kind = failure_kind(e)
        msg = str(e) if kind in ("data", "config", "transient") and not (kind == "transient" and not str(e)) else f"{type(e).__name__}: {e}"
        if kind == "bug":  # not bad input: keep the traceback for the unit's log and --debug
            msg = f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=8)}"
        elif kind == "transient" and type(e).__name__ not in msg:
            msg = f"{type(e).__name__}: {msg}"
        return UnitResult(task.spec.name, task.unit, ep, "failed", msg, time.perf_counter() - t0, error_kind=kind, worker=_worker_info(started))
    status = "excluded" if record.get("excluded") else "ok"
    return UnitResult(task.spec.name, task.unit, ep, status, record.get("excluded") or "", time.perf_counter() - t0, record.get("summary") or {},
                      digests=record_digests(record), worker=_worker_info(started))


def unit_log_path(task: UnitTask) -> Path:
    """``<output_root>/logs/<stage>/<unit>.log``: one file per unit, one header per attempt."""
    cfg = task.context.config
    return cfg.path(cfg.output_root) / "logs" / task.spec.name / f"{task.unit}.log"


@contextlib.contextmanager
def capture_unit_log(path: Path, header: str) -> Iterator[None]:
    """Append the log records made while the block runs to ``path`` (focal_prep's INFO and up,
    other libraries' WARNING and up). For worker processes: their records would otherwise be
    lost with the worker. Records of other threads (units running beside it) are not its."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(path, mode="a", encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    handler.setLevel(logging.INFO)
    me = threading.get_ident()
    handler.addFilter(lambda rec: rec.thread == me)
    root, ours = logging.getLogger(), logging.getLogger("focal_prep")
    old_level = ours.level
    if old_level == logging.NOTSET or old_level > logging.INFO:
        ours.setLevel(logging.INFO)
    root.addHandler(handler)
    ours.addHandler(handler)  # focal_prep does not propagate to the root logger in the CLI
    try:
        handler.stream.write(f"--- {header}\n")
        handler.flush()
        yield
    finally:
        root.removeHandler(handler)
        ours.removeHandler(handler)
        ours.setLevel(old_level)
        handler.close()


def run_unit_logged(task: UnitTask, attempt: int | None = None) -> UnitResult:
    """What a worker runs: ``execute_unit`` with the unit's log kept in its file."""
    attempt = task.attempt if attempt is None else attempt
    header = f"{task.spec.name} {task.unit} attempt {attempt} on {socket.gethostname()} pid {os.getpid()} at {time.strftime('%Y-%m-%dT%H:%M:%S')}"
    with capture_unit_log(unit_log_path(task), header):
        res = execute_unit(task)
        lg = logging.getLogger("focal_prep.unit")
        if res.status == "failed":
            lg.error("failed [%s] after %.2fs: %s", res.error_kind, res.seconds, res.message)
        else:
            lg.info("%s in %.2fs%s", res.status, res.seconds, f": {res.message}" if res.message else "")
    return res


def _rm(path: Path) -> None:
    import shutil

    shutil.rmtree(path, ignore_errors=True)


def _key(task: UnitTask) -> tuple[str, str]:
    return (task.spec.name, task.unit)


class Executor:
    """How units run. The runner streams units in as soon as they are ready:

    - ``start(specs, counts)``: the stages this run may submit and how many units of each
      (before the first ``submit``); each spec carries the resources its units ask for;
    - ``free_slots(spec)``: how many more units of that stage may be submitted now (bounded
      in-flight submission is the executor's rule: workers, GPUs, a stage's concurrency);
    - ``submit(task)`` and ``poll(timeout)``: hand a unit over; collect finished ones (one
      result per submitted task; failures carry their class, and the runner retries);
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
    """Runs units in this process: one at a time, in the calling thread (easiest to debug),
    except the units of a stage whose backend runs several at once (``resources.concurrency``,
    e.g. a VLM server's client), which run on that many threads."""

    def __init__(self) -> None:
        self._next: UnitTask | None = None
        self._threads: ThreadPoolExecutor | None = None
        self._futures: dict[Future, UnitTask] = {}
        self._per_stage: dict[str, int] = {}

    def _concurrent(self, spec: StageSpec) -> bool:
        return spec.resources.concurrency > 1

    def free_slots(self, spec: StageSpec) -> int:
        if self._concurrent(spec):
            return spec.resources.concurrency - self._per_stage.get(spec.name, 0)
        return 0 if self._next is not None else 1

    def submit(self, task: UnitTask) -> None:
        if self._concurrent(task.spec):
            if self._threads is None:
                self._threads = ThreadPoolExecutor(max_workers=64, thread_name_prefix="focal-prep-unit")
            self._per_stage[task.spec.name] = self._per_stage.get(task.spec.name, 0) + 1
            self._futures[self._threads.submit(execute_unit, task)] = task
            return
        assert self._next is None, "SerialExecutor runs one unit at a time in this thread"
        self._next = task

    def busy(self) -> bool:
        return self._next is not None or bool(self._futures)

    def poll(self, timeout: float) -> list[UnitResult]:
        from concurrent.futures import FIRST_COMPLETED, wait

        task, self._next = self._next, None
        out = [execute_unit(task)] if task is not None else []  # in this thread, while the threads go on
        if not self._futures:
            return out
        done, _ = wait(list(self._futures), timeout=0 if out else timeout, return_when=FIRST_COMPLETED)
        for f in done:
            t = self._futures.pop(f)
            self._per_stage[t.spec.name] -= 1
            out.append(f.result())
        return out

    def stage_done(self, name: str) -> None:
        from .models import drop_stage_models

        drop_stage_models([name])

    def finish(self) -> None:
        if self._threads is not None:
            self._threads.shutdown(wait=True)
            self._threads = None

    def abort(self) -> None:
        if self._threads is not None:  # threads cannot be stopped: drop what has not started
            self._threads.shutdown(wait=False, cancel_futures=True)
            self._threads = None
        self._futures.clear()
        self._next = None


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


# ----------------------------------------------------------------------------- local workers


def one_blas_thread():
    """NumPy's BLAS on one thread while units run: OpenBLAS's float sums depend on its thread
    count, so a unit would give other bytes in-process (all cores), in a local worker and on
    Ray (one thread per task). Set once per process from one thread, never per call (changing
    it while another thread is inside OpenBLAS can hang that thread)."""
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")


def _worker_main(conn: Any, gpu: str | None, threads: int) -> None:
    """A worker process: runs the units its parent sends, each on a thread of its own (the
    parent sends a worker more than one unit only for stages that run several at once), and
    sends each result back."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it stops the workers
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # blocked by the parent while it spawned us
    if gpu is not None:
        os.environ["CUDA_VISIBLE_DEVICES"] = gpu  # before anything here touches CUDA
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    one_blas_thread()  # for the worker's life (NumPy is imported by now: the variable above is too late for it)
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
    send_lock = threading.Lock()
    pool = ThreadPoolExecutor(max_workers=max(1, threads), thread_name_prefix="focal-prep-unit")

    def run(task: UnitTask) -> None:
        try:
            res = run_unit_logged(task)
        except BaseException as e:  # noqa: BLE001 - the parent must hear of every unit
            ep = task.context.episode.episode_index if task.context.episode else None
            res = UnitResult(task.spec.name, task.unit, ep, "failed", f"{type(e).__name__}: {e}", error_kind="bug")
        with send_lock:
            conn.send(("result", res))

    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            break
        if msg is None:
            break
        pool.submit(run, msg)
    pool.shutdown(wait=True)


@dataclass(eq=False)
class _Worker:
    index: int
    proc: Any
    conn: Any
    gpu: str | None
    held: dict[tuple[str, str], UnitTask] = field(default_factory=dict)
    stages_seen: set[str] = field(default_factory=set)


class LocalProcessExecutor(Executor):
    """Runs units in N local worker processes that it owns (spawned: safe with torch and
    OpenCV threads). It knows which units each worker holds, so a worker that dies (killed,
    out of memory) fails exactly the units it held, as transient failures the runner retries;
    the other workers and their units are untouched, and a fresh worker takes its place.

    One set of workers serves every stage of the run, so units of independent stages run
    side by side and a model-backed stage builds its model once per worker (units go to a
    worker that already ran their stage when one is free). A unit of a stage that declares
    GPUs goes only to a worker pinned to a GPU with room for it (``resources.gpus`` per unit:
    1 is a GPU of its own, 0.5 shares one between two units); when such a stage has units to
    run, worker i is pinned to GPU i mod n. Units of CPU stages see no GPU (``worker_device``
    answers cpu). ``abort`` (Ctrl-C) stops the workers within seconds. Each unit's log
    records go to ``<output_root>/logs/<stage>/<unit>.log``.
    """

    def __init__(self, workers: int) -> None:
        if workers < 1:
            raise ValueError("workers must be >= 1")
        self.workers = workers
        self._ctx = mp.get_context("spawn")
        self._pool: list[_Worker] = []
        self._gpus: list[str] = []
        self._gpu_load: dict[str, float] = {}
        self._finished: set[str] = set()
        self._results: deque[UnitResult] = deque()
        self._threads = 1
        self._next_index = 0
        self.interrupt: Any = None

    def start(self, specs: list[StageSpec], counts: dict[str, int] | None = None) -> None:
        counts = counts or {}
        gpu_stages = [s for s in specs if s.resources.gpus > 0 and counts.get(s.name, 1) > 0]
        self._gpus = visible_gpus() if gpu_stages else []
        self._gpu_load = {g: 0.0 for g in self._gpus}
        self._threads = max([1, *(s.resources.concurrency for s in specs)])
        self._finished = set()

    # -- workers

    def _spawn(self) -> _Worker:
        i = self._next_index
        self._next_index += 1
        gpu = self._next_gpu()
        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(target=_worker_main, args=(child, gpu, self._threads), name=f"focal-prep-worker-{i}", daemon=True)
        # a Ctrl-C while the worker starts must reach only us: the worker is born with SIGINT
        # blocked (the mask is inherited) and ignores it before unblocking
        main = threading.current_thread() is threading.main_thread()
        if main:
            old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            proc.start()
        finally:
            if main:
                signal.pthread_sigmask(signal.SIG_SETMASK, old)
        child.close()
        w = _Worker(i, proc, parent, gpu)
        self._pool.append(w)
        return w

    def _next_gpu(self) -> str | None:
        """The GPU a new worker is pinned to: the one with the fewest workers (one teacher per
        GPU when there are as many workers as GPUs; a replacement takes the dead one's GPU)."""
        if not self._gpus:
            return None
        per = {g: 0 for g in self._gpus}
        for w in self._pool:
            if w.gpu in per:
                per[w.gpu] += 1
        return min(self._gpus, key=lambda g: per[g])

    def _room(self, w: _Worker, spec: StageSpec) -> bool:
        res = spec.resources
        if w.held:
            stages = {k[0] for k in w.held}
            if res.concurrency <= 1 or stages != {spec.name} or len(w.held) >= res.concurrency:
                return False
        if res.gpus > 0 and self._gpus:
            if w.gpu is None or self._gpu_load.get(w.gpu, 0.0) + res.gpus > 1.0 + 1e-9:
                return False
        return True

    def _prune(self) -> None:
        """Forget workers that died while they held no unit (the OOM killer picks the idle
        worker that keeps a large model): a fresh one takes the place of each, and no unit is
        charged a retry for a death it did not see."""
        for w in [w for w in self._pool if not w.held and not w.proc.is_alive()]:
            self._bury(w)

    def _place(self, spec: StageSpec) -> _Worker | None:
        """A worker with room for one unit of ``spec``: one that ran the stage before (its
        model is built), else any, else a new one while fewer than N exist."""
        self._prune()
        fits = [w for w in self._pool if self._room(w, spec)]
        if fits:
            return min(fits, key=lambda w: (spec.name not in w.stages_seen, len(w.held), w.index))
        if len(self._pool) < self.workers and self._room(_Worker(-1, None, None, self._next_gpu()), spec):
            return self._spawn()
        return None

    def free_slots(self, spec: StageSpec) -> int:
        self._prune()
        if any(self._room(w, spec) for w in self._pool):
            return 1
        if len(self._pool) < self.workers and self._room(_Worker(-1, None, None, self._next_gpu()), spec):
            return 1
        return 0

    def busy(self) -> bool:
        return bool(self._results) or any(w.held for w in self._pool)

    def submit(self, task: UnitTask) -> None:
        w = self._place(task.spec)
        if w is None:
            raise RuntimeError(f"no worker has room for {task.spec.name} {task.unit} (free_slots said so)")  # a runner bug
        if self._finished and set(task.finished_stages) != self._finished:
            task = replace(task, finished_stages=tuple(sorted(self._finished)))
        w.held[_key(task)] = task
        w.stages_seen.add(task.spec.name)
        if task.spec.resources.gpus > 0 and w.gpu is not None:
            self._gpu_load[w.gpu] = self._gpu_load.get(w.gpu, 0.0) + task.spec.resources.gpus
        try:
            w.conn.send(task)
        except (BrokenPipeError, OSError):
            pass  # the worker is dead: poll() sees its sentinel and fails what it held

    def _settle(self, w: _Worker, key: tuple[str, str]) -> UnitTask | None:
        task = w.held.pop(key, None)
        if task is not None and task.spec.resources.gpus > 0 and w.gpu is not None:
            self._gpu_load[w.gpu] = max(0.0, self._gpu_load.get(w.gpu, 0.0) - task.spec.resources.gpus)
        return task

    def poll(self, timeout: float) -> list[UnitResult]:
        if self._results:
            out = list(self._results)
            self._results.clear()
            return out
        busy = [w for w in self._pool if w.held]
        if not busy:
            return []
        ready = wait_connections([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=timeout)
        out: list[UnitResult] = []
        dead: list[_Worker] = []
        for w in busy:
            if w.conn in ready:
                try:
                    while w.conn.poll():
                        kind, res = w.conn.recv()
                        if self._settle(w, (res.stage, res.unit)) is not None:
                            out.append(res)
                except (EOFError, OSError):
                    dead.append(w)
                    continue
            if w.proc.sentinel in ready or not w.proc.is_alive():
                dead.append(w)
        for w in dict.fromkeys(dead):
            out += self._bury(w)
        return out

    def _bury(self, w: _Worker) -> list[UnitResult]:
        """A worker died: exactly the units it held fail (transient: retried by the runner)."""
        w.proc.join(timeout=1)
        code = w.proc.exitcode
        how = f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}"
        out = []
        for key in list(w.held):
            t = self._settle(w, key)
            ep = t.context.episode.episode_index if t.context.episode else None
            out.append(UnitResult(t.spec.name, t.unit, ep, "failed", f"worker process {w.proc.pid} died ({how}) while running this unit", error_kind="transient"))
        with contextlib.suppress(Exception):
            w.conn.close()
        self._pool.remove(w)
        logging.getLogger("focal_prep").warning("worker process %s died (%s); %d unit(s) it held will be retried", w.proc.pid, how, len(out), extra={"stage": "-", "episode": "-"})
        return out

    def stage_done(self, name: str) -> None:
        self._finished.add(name)  # the next units sent tell their worker to drop its models

    def finish(self) -> None:
        for w in self._pool:
            with contextlib.suppress(Exception):
                w.conn.send(None)
        for w in self._pool:
            w.proc.join(timeout=30)
            if w.proc.is_alive():
                w.proc.terminate()
                w.proc.join(timeout=3)
            with contextlib.suppress(Exception):
                w.conn.close()
        self._pool.clear()

    def abort(self) -> None:
        """Stop now (Ctrl-C): a unit being written is left as a temporary folder that the next
        run removes; nothing partial is ever committed."""
        for w in self._pool:
            with contextlib.suppress(Exception):
                w.proc.terminate()
        for w in self._pool:
            with contextlib.suppress(Exception):
                w.proc.join(timeout=3)
            if w.proc.is_alive():
                with contextlib.suppress(Exception):
                    w.proc.kill()
            with contextlib.suppress(Exception):
                w.conn.close()
        self._pool.clear()


def make_executor(workers: int) -> Executor:
    if workers < 1:
        raise ValueError(f"--workers must be at least 1 (got {workers})")
    return SerialExecutor() if workers == 1 else LocalProcessExecutor(workers)
