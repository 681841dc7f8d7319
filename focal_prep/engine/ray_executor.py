"""Runs a plan's units on a Ray cluster (``executor: {kind: ray}``).

The planner, fingerprints and unit store are the project's own; Ray only moves picklable
``UnitTask``s to workers, which call the same ``execute_unit`` as the local executors (a
private temporary folder renamed into place, so a unit is either complete or absent, and an
attempt that dies leaves no partial unit).

- A stage's resources are its configured backend's (the registry line's defaults, or the
  user's ``resources:`` on the component). CPU stages (``gpus == 0``) run as Ray tasks with
  ``num_cpus``/``memory`` from them; Ray hides every GPU from them.
- Model-backed stages (``gpus > 0``) and I/O-bound ones (``concurrency > 1``: a model
  server's client) run on a pool of actors, each with the stage's ``num_gpus``; an actor runs
  many units in one process (``concurrency`` of them at once, on threads), so
  ``engine.models.shared_model`` builds its model once. Ray sets ``CUDA_VISIBLE_DEVICES``
  for each actor, so ``worker_device()`` is ``cuda:0`` inside it. On a cluster without GPUs
  the actors request none (the model runs on CPU).
- Units stream in as the runner finds them ready, from several stages at once; at most
  ``2 x`` (pool size or task concurrency) units of a stage are in flight.
- A unit whose worker died (``RayActorError``, ``WorkerCrashedError``, ``NodeDiedError``,
  lost objects) is reported as a transient failure, which the runner retries (with backoff,
  up to ``executor.max_retries``); an attempt that died after its rename is found on disk and
  not rerun.
- Each unit's log records (every logger, INFO and up) are appended to
  ``<output_root>/logs/<stage>/<unit>.log``, one header line per attempt.
- At start-up a probe checks that the output root is one shared filesystem: one task per
  node reads a file the driver wrote there and writes one that the driver reads back.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import socket
import uuid
from collections import defaultdict, deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

from ..errors import ConfigError
from .executors import Executor, UnitResult, UnitTask, one_blas_thread, run_unit_logged
from .stage import Resources, StageSpec
from .store import RECORD

log = logging.getLogger("focal_prep")

RAY_EXTRA_HINT = "pip install 'focal-prep[ray]'"
PROBE_DIR = ".focal-prep-probe"


def import_ray():
    """The ``ray`` module, or a ConfigError naming the extra to install."""
    try:
        import ray
    except ImportError:
        raise ConfigError(f"executor kind 'ray' needs Ray, which is not installed: {RAY_EXTRA_HINT}") from None
    return ray


# ----------------------------------------------------------------------------- worker side


_THREADS_SET = False


def run_unit_on_ray(task: UnitTask, attempt: int, cpus: float = 1) -> UnitResult:
    """What a Ray worker runs: ``run_unit_logged`` (the unit's log kept in its file), with
    OpenCV's threads matched to the CPUs Ray gave the worker."""
    global _THREADS_SET
    if not _THREADS_SET:
        _THREADS_SET = True
        one_blas_thread()  # for the worker's life: the same bytes as a local run
        try:
            import cv2

            cv2.setNumThreads(max(1, int(cpus)))
        except Exception:
            pass
    return run_unit_logged(task, attempt)


def run_unit_shared(task: UnitTask, episodes: list, attempt: int, cpus: float = 1) -> UnitResult:
    """``run_unit_on_ray`` for a task sent without its episode list (put in the object store)."""
    if episodes:
        task = replace(task, context=replace(task.context, episodes=episodes))
    return run_unit_on_ray(task, attempt, cpus)


class UnitActor:
    """One model-backed worker: runs units in a single process (one at a time, or up to the
    stage's ``concurrency`` at once on threads), so every ``shared_model`` it builds (a
    teacher) is built once for all its units."""

    def __init__(self, cpus: float = 1) -> None:
        self.cpus = cpus
        one_blas_thread()  # before its unit threads start (never changed while they run)

    def run(self, task: UnitTask, episodes: list, attempt: int) -> UnitResult:
        return run_unit_shared(task, episodes, attempt, self.cpus)

    def ready(self) -> int:
        return os.getpid()


def probe_worker(probe_dir: str, token: str) -> dict[str, Any]:
    """Worker half of the shared-filesystem probe: read the driver's file, write our own."""
    d = Path(probe_dir)
    host = socket.gethostname()
    drv = d / f"driver-{token}"
    saw = drv.exists() and drv.read_text() == token
    try:
        d.mkdir(parents=True, exist_ok=True)
        (d / f"worker-{token}-{host}-{os.getpid()}").write_text(token)
        wrote, err = f"worker-{token}-{host}-{os.getpid()}", ""
    except OSError as e:
        wrote, err = "", f"{type(e).__name__}: {e}"
    return {"host": host, "saw_driver_file": saw, "wrote": wrote, "error": err}


# ----------------------------------------------------------------------------- driver side


def check_shared_root(output_root: Path, run_on_workers: Callable[[str, str], list[dict[str, Any]]]) -> int:
    """Fail with a ConfigError naming the path unless every worker sees the driver's files
    under ``output_root`` and the driver sees theirs. ``run_on_workers(probe_dir, token)``
    runs ``probe_worker`` once per node and returns the answers. Returns the node count."""
    probe = Path(output_root) / PROBE_DIR
    probe.mkdir(parents=True, exist_ok=True)
    token = uuid.uuid4().hex
    drv = probe / f"driver-{token}"
    drv.write_text(token)
    try:
        answers = run_on_workers(str(probe), token)
        bad = []
        for a in answers:
            if a["error"]:
                bad.append(f"{a['host']}: cannot write there ({a['error']})")
            elif not a["saw_driver_file"]:
                bad.append(f"{a['host']}: does not see the file the driver wrote")
            elif not (probe / a["wrote"]).exists():
                bad.append(f"{a['host']}: the driver does not see the file it wrote")
        if bad:
            raise ConfigError(
                f"output root {output_root} is not one shared filesystem for the driver and the Ray workers "
                f"(mount the same NFS/Lustre/bucket path on every node): " + "; ".join(bad)
            )
        return len(answers)
    finally:
        for p in probe.glob(f"*{token}*"):
            p.unlink(missing_ok=True)
        with contextlib.suppress(OSError):
            probe.rmdir()


def uses_actors(res: Resources) -> bool:
    """Model-backed (a GPU) or I/O-bound (several units at once) stages run on actors."""
    return res.gpus > 0 or res.concurrency > 1


def actor_demand(res: Resources, cluster_has_gpus: bool) -> dict[str, float]:
    """What one unit (task or actor) asks of Ray, from the stage's declared resources."""
    d = {"CPU": float(res.cpus), "memory": res.memory_gb * 1e9}
    if res.gpus > 0 and cluster_has_gpus:
        d["GPU"] = float(res.gpus)
    return d


def fitting_count(demand: dict[str, float], cluster: dict[str, float]) -> int:
    """How many units with ``demand`` the cluster's total resources hold at once."""
    n = math.inf
    for k, v in demand.items():
        if v > 0:
            n = min(n, math.floor(cluster.get(k, 0.0) / v + 1e-9))
    return int(n) if n != math.inf else 1


def pool_size_for(stage: str, demand: dict[str, float], cluster: dict[str, float], configured: int | None) -> int:
    """The actor pool size: the configured one (checked against the cluster), else as many
    actors as the cluster holds."""
    fits = fitting_count(demand, cluster)
    need = ", ".join(f"{k} {v / 1e9:.1f} GB" if k == "memory" else f"{k} {v:g}" for k, v in demand.items())
    have = ", ".join(f"{k} {cluster.get(k, 0) / 1e9:.1f} GB" if k == "memory" else f"{k} {cluster.get(k, 0):g}" for k in demand)
    if fits < 1:
        raise ConfigError(f"stage {stage!r} needs {need} per worker (stages/*.yaml resources); the Ray cluster has {have} in all")
    if configured is not None and configured > fits:
        raise ConfigError(f"executor.pool_size {configured}: stage {stage!r} needs {need} per worker, and the Ray cluster has {have}: at most {fits} fit")
    return configured or fits


@dataclass
class _Attempt:
    task: UnitTask
    number: int
    worker: Any = None  # the actor, for model-backed stages


@dataclass
class _Lane:
    """How one stage's units run on Ray: tasks (CPU stages) or a pool of actors."""

    spec: StageSpec
    demand: dict[str, float]
    use_actors: bool
    run: Any  # the remote function, or the actor class
    limit: int = 0  # tasks: units in flight at most
    pool: list[Any] = field(default_factory=list)
    load: dict[int, int] = field(default_factory=dict)
    in_flight: int = 0
    retry: deque[_Attempt] = field(default_factory=deque)


_WORKER_DIED = ("RayActorError", "WorkerCrashedError", "NodeDiedError", "ObjectLostError", "LocalRayletDiedError", "OutOfMemoryError")
_NOT_RETRIED = ("TaskUnschedulableError", "ActorUnschedulableError", "RuntimeEnvSetupError")


class RayExecutor(Executor):
    """Ship units to Ray as they become ready; see the module docstring for the rules.

    Units of several stages are in flight at once (geometry and motion side by side). Actor
    pools share the cluster: each model-backed stage gets ``pool_size`` actors (default: its
    share of what the cluster holds, split between the model-backed stages still running),
    and a pool is only grown while one unit of every unfinished upstream stage still fits
    beside it, so actors waiting for upstream units never starve those units of CPUs. A
    finished stage's actors are killed, and the freed resources go to the stages still
    running.
    """

    def __init__(self, address: str = "auto", pool_size: int | None = None, max_retries: int = 2, probe: bool = True) -> None:
        self.address = address
        self.pool_size = pool_size
        self.max_retries = max_retries  # kept for callers; the runner retries (executor.max_retries)
        self.probe = probe
        import_ray()  # a missing extra fails here, before any unit runs
        self._ray = None
        self._started_ray = False
        self._probed: set[Path] = set()
        self._specs: dict[str, StageSpec] = {}
        self._active: set[str] = set()
        self._lanes: dict[str, _Lane] = {}
        self._in_flight: dict[Any, tuple[_Lane, _Attempt]] = {}
        self._cluster_res: dict[str, float] = {}
        self._left: dict[str, int] = {}  # units per stage not yet returned (caps a pool's size)
        self._finished: set[str] = set()

    @classmethod
    def from_config(cls, cfg: Any, pool_size: int | None = None) -> "RayExecutor":
        return cls(address=cfg.address, pool_size=pool_size or cfg.pool_size, max_retries=cfg.max_retries)

    # -- connection

    def connect(self):
        """Join the configured cluster (or start a local one), once."""
        if self._ray is not None:
            return self._ray
        ray = import_ray()
        if not ray.is_initialized():
            os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
            kw: dict[str, Any] = {"log_to_driver": False, "logging_level": logging.WARNING, "configure_logging": False}
            try:
                if self.address == "local":
                    ray.init(include_dashboard=False, **kw)
                else:
                    ray.init(address=self.address, **kw)
            except ConnectionError as e:
                raise ConfigError(
                    f"executor.address {self.address!r}: no Ray cluster found ({e}); start one with `ray start --head`, "
                    "or set executor.address: local for a one-machine Ray"
                ) from None
            self._started_ray = True
        self._ray = ray
        return ray

    def close(self) -> None:
        """Disconnect (and stop a Ray this executor started)."""
        self.finish()
        if self._ray is not None and self._started_ray:
            self._ray.shutdown()
        self._ray, self._started_ray = None, False

    def _cluster(self) -> dict[str, float]:
        return {k: float(v) for k, v in self._ray.cluster_resources().items()}

    def _check_root(self, root: Path) -> None:
        if not self.probe or root in self._probed:
            return
        ray = self._ray
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        fn = ray.remote(probe_worker)

        def on_every_node(probe_dir: str, token: str) -> list[dict[str, Any]]:
            nodes = [n["NodeID"] for n in ray.nodes() if n.get("Alive") and n.get("Resources", {}).get("CPU", 0) > 0]
            refs = [fn.options(num_cpus=0, scheduling_strategy=NodeAffinitySchedulingStrategy(n, soft=False)).remote(probe_dir, token) for n in nodes]
            return ray.get(refs, timeout=300)

        n = check_shared_root(root, on_every_node)
        log.info("output root %s is shared by the driver and %d Ray node(s)", root, n, extra={"stage": "-", "episode": "-"})
        self._probed.add(root)

    # -- lanes and the cluster's resources

    def start(self, specs: list[StageSpec], counts: dict[str, int] | None = None) -> None:
        """Connect, and check that one unit of every stage fits the cluster (a ConfigError
        before any unit runs). Nothing to run (a finished run again): no cluster needed."""
        if not specs:
            return
        self.connect()
        self._cluster_res = self._cluster()
        self._specs = {s.name: s for s in specs}
        self._active = set(self._specs)
        self._left = dict(counts or {})
        for s in specs:
            self._lane(s)

    def _lane(self, spec: StageSpec) -> _Lane:
        lane = self._lanes.get(spec.name)
        if lane is not None:
            return lane
        ray = self.connect()
        if not self._cluster_res:
            self._cluster_res = self._cluster()
        self._specs.setdefault(spec.name, spec)
        self._active.add(spec.name)
        cluster = self._cluster_res
        demand = actor_demand(spec.resources, cluster.get("GPU", 0) > 0)
        if spec.resources.gpus > 0 and "GPU" not in demand:
            log.warning("stage %s declares %g GPU(s) per worker but the Ray cluster has none: its workers run on CPU", spec.name, spec.resources.gpus, extra={"stage": spec.name, "episode": "-"})
        opts = {"num_cpus": demand["CPU"], "num_gpus": demand.get("GPU", 0), "memory": int(demand["memory"])}
        if uses_actors(spec.resources):
            pool_size_for(spec.name, demand, cluster, self.pool_size)  # a ConfigError if it can never fit
            lane = _Lane(spec, demand, True, ray.remote(UnitActor).options(max_restarts=0, max_concurrency=spec.resources.concurrency, **opts))
        else:
            fits = pool_size_for(spec.name, demand, cluster, None)
            lane = _Lane(spec, demand, False, ray.remote(run_unit_shared).options(max_retries=0, **opts), limit=2 * fits)
        self._lanes[spec.name] = lane
        return lane

    def _held_by_actors(self) -> dict[str, float]:
        """What the live actors of every lane hold."""
        out: dict[str, float] = defaultdict(float)
        for lane in self._lanes.values():
            for k, v in lane.demand.items():
                out[k] += v * len(lane.pool)
        return out

    def _ancestors(self, name: str) -> set[str]:
        seen: set[str] = set()
        todo = list(self._specs[name].needs) if name in self._specs else []
        while todo:
            n = todo.pop()
            if n not in seen and n in self._specs:
                seen.add(n)
                todo.extend(self._specs[n].needs)
        return seen

    def _reserve(self, name: str) -> dict[str, float]:
        """Room kept free for one unit of any unfinished upstream stage that holds no actors."""
        out: dict[str, float] = defaultdict(float)
        for n in self._ancestors(name) & self._active:
            lane = self._lanes.get(n)
            if lane is None or (lane.use_actors and lane.pool):
                continue
            for k, v in lane.demand.items():
                out[k] = max(out[k], v)
        return out

    def _target(self, lane: _Lane) -> int:
        if self.pool_size is not None:
            return self.pool_size
        sharing = max(1, sum(1 for n in self._active if self._lanes.get(n) is not None and self._lanes[n].use_actors))
        target = max(1, fitting_count(lane.demand, self._cluster_res) // sharing)
        left = self._left.get(lane.spec.name)
        return max(1, min(target, left)) if left is not None else target  # no idle actors beyond the work

    def _grow(self, lane: _Lane) -> None:
        if not lane.use_actors or lane.spec.name not in self._active:
            return
        while len(lane.pool) < self._target(lane):
            committed, reserve = self._held_by_actors(), self._reserve(lane.spec.name)
            if any(committed[k] + reserve[k] + v > self._cluster_res.get(k, 0.0) + 1e-9 for k, v in lane.demand.items()):
                return
            lane.pool.append(lane.run.remote(lane.demand["CPU"]))

    def _kill_pool(self, lane: _Lane) -> None:
        for w in lane.pool:
            with contextlib.suppress(Exception):
                self._ray.kill(w, no_restart=True)
        lane.pool.clear()
        lane.load.clear()

    # -- the streaming protocol

    def free_slots(self, spec: StageSpec) -> int:
        lane = self._lane(spec)
        if lane.use_actors:
            self._grow(lane)
            return 2 * spec.resources.concurrency * len(lane.pool) - lane.in_flight - len(lane.retry)
        return lane.limit - lane.in_flight - len(lane.retry)

    def busy(self) -> bool:
        return bool(self._in_flight) or any(lane.retry for lane in self._lanes.values())

    def submit(self, task: UnitTask) -> None:
        lane = self._lane(task.spec)
        cfg = task.context.config
        self._check_root(cfg.path(cfg.output_root))
        self._send(lane, _Attempt(task, task.attempt))

    def _send(self, lane: _Lane, a: _Attempt) -> None:
        ray = self._ray
        if self._finished and set(a.task.finished_stages) != self._finished:  # workers drop those stages' models
            a.task = replace(a.task, finished_stages=tuple(sorted(self._finished)))
        # the episode list (dataset units only) goes through the object store, not the call
        episodes = ray.put(a.task.context.episodes) if a.task.context.episodes else []
        task = replace(a.task, context=replace(a.task.context, episodes=[])) if a.task.context.episodes else a.task
        if lane.use_actors:
            a.worker = min(lane.pool, key=lambda w: lane.load.get(id(w), 0))
            lane.load[id(a.worker)] = lane.load.get(id(a.worker), 0) + 1
            ref = a.worker.run.remote(task, episodes, task.attempt)
        else:
            ref = lane.run.remote(task, episodes, task.attempt, lane.demand["CPU"])
        lane.in_flight += 1
        self._in_flight[ref] = (lane, a)

    def poll(self, timeout: float) -> list[UnitResult]:
        ray = self._ray
        for lane in self._lanes.values():  # retries first (their slots were freed by the failure)
            if lane.retry and lane.use_actors and not lane.pool:
                self._grow(lane)  # every actor died: new ones for the retries
            while lane.retry and (not lane.use_actors or lane.pool):
                self._send(lane, lane.retry.popleft())
        if not self._in_flight:
            return []
        refs = list(self._in_flight)
        done, rest = ray.wait(refs, num_returns=1, timeout=timeout)
        if done and rest:
            more, _ = ray.wait(rest, num_returns=len(rest), timeout=0)
            done += more
        results = []
        for ref in done:
            lane, a = self._in_flight.pop(ref)
            lane.in_flight -= 1
            res = self._settle(lane, a, ref)
            if res is not None:
                results.append(res)
                if lane.spec.name in self._left:
                    self._left[lane.spec.name] -= 1
        return results

    def _settle(self, lane: _Lane, a: _Attempt, ref: Any) -> UnitResult | None:
        """The unit's result: its own, or a transient failure when its worker died (the runner
        retries it; an attempt that died after its rename is found on disk and kept)."""
        ray = self._ray
        if lane.use_actors:
            lane.load[id(a.worker)] = lane.load.get(id(a.worker), 1) - 1
        try:
            res: UnitResult = ray.get(ref)
        except ray.exceptions.RayError as e:
            name = type(e).__name__
            kinds = {c.__name__ for c in type(e).__mro__}
            died = bool(kinds & set(_WORKER_DIED))
            reason = f"worker died: {name}: {str(e).splitlines()[0] if str(e) else ''}" if died else f"{name}: {e}"
            res = _committed(a.task) or _failed(a.task, reason, "config" if kinds & set(_NOT_RETRIED) else "transient")
            if died and lane.use_actors and a.worker in lane.pool:
                with contextlib.suppress(Exception):
                    ray.kill(a.worker, no_restart=True)
                lane.pool.remove(a.worker)
                lane.load.pop(id(a.worker), None)
                self._grow(lane)  # a fresh actor in its place
            if res.status == "ok":
                log.warning("%s %s: %s after its output was committed; kept", a.task.spec.name, a.task.unit, reason, extra=_extra(a.task))
        return res

    def stage_done(self, name: str) -> None:
        """No more units of this stage: its actors go, their resources to the others."""
        self._active.discard(name)
        self._finished.add(name)
        lane = self._lanes.get(name)
        if lane is not None and lane.use_actors and self._ray is not None:
            self._kill_pool(lane)

    def finish(self) -> None:
        if self._ray is not None:
            for ref in self._in_flight:
                with contextlib.suppress(Exception):
                    self._ray.cancel(ref, force=True)
            for lane in self._lanes.values():
                if lane.use_actors:
                    self._kill_pool(lane)
        self._in_flight.clear()
        self._lanes.clear()
        self._active.clear()
        self._finished.clear()
        self._left.clear()
        self._cluster_res = {}


def _extra(task: UnitTask) -> dict[str, Any]:
    ep = task.context.episode.episode_index if task.context.episode else "-"
    return {"stage": task.spec.name, "episode": ep}


def _failed(task: UnitTask, message: str, kind: str = "transient") -> UnitResult:
    ep = task.context.episode.episode_index if task.context.episode else None
    return UnitResult(task.spec.name, task.unit, ep, "failed", message, error_kind=kind)


def _committed(task: UnitTask) -> UnitResult | None:
    """The result of an attempt whose worker died after the unit was renamed into place."""
    import json

    rec_path = task.final_dir / RECORD
    if not rec_path.exists():
        return None
    try:
        rec = json.loads(rec_path.read_text())
    except (OSError, ValueError):
        return None
    if rec.get("fingerprint") != task.fingerprint:
        return None
    from .planner import record_digests

    ep = task.context.episode.episode_index if task.context.episode else None
    excluded = rec.get("excluded")
    return UnitResult(task.spec.name, task.unit, ep, "excluded" if excluded else "ok", excluded or "", 0.0, rec.get("summary") or {},
                      digests=record_digests(rec))
