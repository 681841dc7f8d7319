"""Runs a plan with an executor, each unit as soon as its upstream units are done, and
reports what ran, what was cached, failed, blocked or excluded.

The run holds a lease (``lease.py``) for its whole life, and claims an episode (all of its
units at once) before computing any unit of it, so that two runs on one output root never
compute a unit twice. Failures are classed where they happen (``errors.failure_kind``): a
*transient* one (out of memory, a model server that did not answer, a dead worker) is
retried for that unit only, with backoff, and never cached; *data* is the episode's fault
(excluded under ``on_bad_episode: exclude``, cached); *config* and *bug* are reported.
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
import sys
import threading
import time
from collections import defaultdict, deque
from dataclasses import dataclass, field, replace
from typing import Any

from tqdm import tqdm

from .executors import Executor, UnitResult, UnitTask, make_executor
from .lease import DEFAULT_TTL_S, RunLease
from .planner import Plan, PlannedUnit, record_digests
from .stage import UnitContext

log = logging.getLogger("focal_prep")


@dataclass
class RunReport:
    results: list[UnitResult] = field(default_factory=list)
    cached: dict[str, int] = field(default_factory=dict)
    excluded: dict[int, str] = field(default_factory=dict)
    blocked: list[tuple[str, str, str]] = field(default_factory=list)
    retried: dict[str, int] = field(default_factory=dict)  # stage -> attempts retried after a transient failure
    # a stage's unit time (summed over its units: its cost, whatever ran beside it) and its
    # wall span (first unit started to last unit ended: stages overlap, so these overlap too)
    seconds_per_stage: dict[str, float] = field(default_factory=dict)
    wall_per_stage: dict[str, float] = field(default_factory=dict)
    wall_s: float = 0.0
    run_id: str = ""

    @property
    def failures(self) -> list[UnitResult]:
        return [r for r in self.results if r.status == "failed"]

    @property
    def ok(self) -> bool:
        return not self.failures and not self.blocked

    def to_json(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "run_id": self.run_id,
            "ran": {s: sum(1 for r in self.results if r.stage == s and r.status == "ok") for s in self.seconds_per_stage},
            "cached": self.cached,
            "retried": self.retried,
            "seconds_per_stage": {k: round(v, 3) for k, v in self.seconds_per_stage.items()},
            "wall_per_stage": {k: round(v, 3) for k, v in self.wall_per_stage.items()},
            "wall_s": round(self.wall_s, 3),
            "failures": [{"stage": r.stage, "unit": r.unit, "kind": r.error_kind, "message": r.message} for r in self.failures],
            "excluded": {str(k): v for k, v in sorted(self.excluded.items())},
            "blocked": [{"stage": s, "unit": u, "reason": why} for s, u, why in self.blocked],
        }

    def describe(self, debug: bool = False) -> str:
        lines = []
        for s, secs in self.seconds_per_stage.items():
            ran = sum(1 for r in self.results if r.stage == s and r.status == "ok")
            retried = f", {self.retried[s]} retried" if self.retried.get(s) else ""
            lines.append(f"  {s}: {ran} ran, {self.cached.get(s, 0)} cached{retried} ({secs:.1f}s of unit time)")
        if self.wall_s:
            lines.append(f"  wall time {self.wall_s:.1f}s")
        for ep, why in sorted(self.excluded.items()):
            lines.append(f"  EXCLUDED episode {ep}: {why}")
        for r in self.failures:
            msg = r.message if debug or r.error_kind != "bug" else r.message.split("\n")[0] + "  (a bug: the traceback is in the unit's log; --debug prints it)"
            lines.append(f"  FAILED {r.stage} {r.unit} [{r.error_kind or 'failed'}]: {msg}")
        for s, u, why in self.blocked:
            lines.append(f"  BLOCKED {s} {u}: {why}")
        return "\n".join(lines)


Key = tuple  # (stage, episode index or None for a dataset unit)


class _Interrupt:
    """Ctrl-C during a run: the handler is installed before anything is submitted and stays
    for the whole run. It raises KeyboardInterrupt at once while a unit runs in this process
    (the serial executor), and otherwise sets a flag the scheduler's loop checks between
    polls (so a library that swallows KeyboardInterrupt cannot lose it). A second Ctrl-C
    always raises."""

    def __init__(self) -> None:
        self.requested = False
        self.in_unit = False
        self._old: Any = None
        self._installed = False

    def __enter__(self) -> "_Interrupt":
        if threading.current_thread() is threading.main_thread():
            self._old = signal.getsignal(signal.SIGINT)
            signal.signal(signal.SIGINT, self._handle)
            self._installed = True
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        first = not self.requested
        self.requested = True
        if self.in_unit or not first:
            raise KeyboardInterrupt

    def check(self) -> None:
        if self.requested:
            raise KeyboardInterrupt

    def __exit__(self, *exc: Any) -> None:
        if self._installed:
            signal.signal(signal.SIGINT, self._old if self._old is not None else signal.default_int_handler)


def run_plan(plan: Plan, executor: Executor | None = None, progress: bool = True, wait_poll_s: float = 0.5,
             lease_ttl_s: float | None = None, max_retries: int | None = None, retry_backoff_s: float = 1.0) -> RunReport:
    """Run the plan's units, each as soon as the units it reads are done (no stage barrier:
    geometry and motion of one episode run side by side, and an episode's pool unit starts
    while other episodes are still in their teachers). Which units run depends only on the
    plan and on what upstream units write; the order they finish in changes no byte of any
    output."""
    executor = executor or make_executor(1)
    assert plan.store is not None
    cfg_exec = plan.config.executor
    ttl = lease_ttl_s if lease_ttl_s is not None else cfg_exec.lease_ttl_s
    retries = max_retries if max_retries is not None else cfg_exec.max_retries
    interrupt = _Interrupt()
    from .executors import one_blas_thread

    # units in this process (serial executor) use one BLAS thread, as in workers: the same bytes
    with interrupt, one_blas_thread(), RunLease(plan.store.root, ttl, command=" ".join(sys.argv[:4])) as lease:
        setattr(executor, "interrupt", interrupt)
        sched = _Scheduler(plan, executor, progress, wait_poll_s, lease, interrupt, retries, retry_backoff_s)
        try:
            sched.run()
        except BaseException:
            executor.abort()
            raise
        finally:
            sched.release_claims()
            sched.bar.close()
        executor.finish()
    sched.report.wall_s = time.perf_counter() - sched.t0
    return sched.report


class _Scheduler:
    """The dependency bookkeeping of one run: which units wait for which, which are ready."""

    def __init__(self, plan: Plan, executor: Executor, progress: bool, wait_poll_s: float, lease: RunLease,
                 interrupt: _Interrupt, retries: int, backoff_s: float) -> None:
        self.plan, self.executor, self.store = plan, executor, plan.store
        self.lease, self.me, self.interrupt = lease, lease.holder, interrupt
        self.retries, self.backoff_s = retries, backoff_s
        self.report = RunReport(run_id=lease.run_id)
        self.poll_s = wait_poll_s
        self.specs = {n: plan.spec(n) for n in plan.selected}
        self.units: dict[Key, PlannedUnit] = {(n, u.episode): u for n in plan.selected for u in plan.units[n]}
        self.state: dict[Key, str] = {}
        self.missing: dict[Key, int] = {}  # unresolved upstream units per unit
        self.dependents: dict[Key, list[Key]] = defaultdict(list)
        self.ready: dict[str, deque[Key]] = {n: deque() for n in plan.selected}
        self.left: dict[str, int] = {n: 0 for n in plan.selected}  # units not yet resolved
        self.waiting: dict[Key, Any] = {}  # units whose episode another run holds -> its claim
        self.delayed: list[tuple[float, Key, int]] = []  # (not before, unit, attempt): retries after backoff
        self.attempts: dict[Key, int] = {}
        self.claimed: set[str] = set()  # claim keys (episodes, "dataset") this run holds
        self.outstanding: dict[str, int] = defaultdict(int)  # claim key -> this run's unsettled units of it
        self.done_dirs: dict[str, dict[int | None, Any]] = {n: {} for n in plan.selected}
        self.failed_eps: dict[int, str] = {}  # a failure blocks only the units that read its output
        # the excluded reason kept is the earliest stage's (plan order), whichever unit ends first
        self.rank = {n: i for i, n in enumerate(plan.selected)}
        self.excluded_rank: dict[int, int] = {}
        self.began: dict[str, float] = {}
        self.ep_info = plan.episode_info
        self.report.seconds_per_stage = {n: 0.0 for n in plan.selected}
        self.report.wall_per_stage = {n: 0.0 for n in plan.selected}
        self.report.cached = {n: 0 for n in plan.selected}
        self.to_run = sum(1 for u in self.units.values() if u.status == "run")
        self.bar = tqdm(total=self.to_run, desc="units", unit="unit", disable=not progress or not self.to_run, leave=False)
        self.t0 = time.perf_counter()

    # -- setup

    def _upstream(self, name: str, ep: int | None) -> list[Key]:
        keys: list[Key] = []
        for n in self.specs[name].needs:
            if self.specs[n].unit == "dataset":
                keys.append((n, None))
            elif ep is not None:
                keys.append((n, ep))
            else:  # a dataset unit reads every episode's unit
                keys.extend((n, u.episode) for u in self.plan.units[n])
        return keys

    def run(self) -> None:
        n_leases = self.store.clean_dead_leases()
        if n_leases:
            log.info("removed %d leases of runs that are gone", n_leases, extra={"stage": "-", "episode": "-"})
        for name in self.plan.selected:
            n_cleaned = self.store.clean_temporaries(name)
            if n_cleaned:
                log.info("%s: removed %d temporary folders left by an interrupted run", name, n_cleaned, extra={"stage": name, "episode": "-"})
        to_run = {n: sum(1 for u in self.plan.units[n] if u.status == "run") for n in self.plan.selected}
        self.executor.start([self.specs[n] for n in self.plan.selected if to_run[n]], {n: c for n, c in to_run.items() if c})
        resolved: list[tuple[Key, str]] = []
        for key, u in self.units.items():
            self.left[key[0]] += 1
            if u.status in ("cached", "excluded", "skipped"):
                resolved.append((key, u.status))
                continue
            self.state[key] = "pending"
            self.outstanding[u.unit] += 1
            ups = [k for k in self._upstream(*key) if k in self.units]
            self.missing[key] = len(ups)
            for k in ups:
                self.dependents[k].append(key)
            if not ups:
                self._make_ready(key)
        for key, status in resolved:
            u = self.units[key]
            if status == "cached":
                self._resolve(key, "done", cached=True)
            elif status == "excluded":
                self._note_excluded(key, u.reason)
                self._resolve(key, "excluded", reason=u.reason)
            else:
                self._resolve(key, "skipped", reason=u.reason)
        self._loop()

    # -- the loop

    def _loop(self) -> None:
        last_check = last_note = time.monotonic()
        while True:
            self.interrupt.check()
            self._release_delayed()
            self._submit_ready()
            if not self.executor.busy() and not self.waiting and not self.delayed and not any(self.ready.values()):
                break
            if self.executor.busy():
                timeout = self.poll_s if (self.waiting or self.delayed) else 1.0
                self.interrupt.in_unit = True  # the serial executor runs the unit here, now
                try:
                    results = self.executor.poll(min(timeout, 0.5))
                finally:
                    self.interrupt.in_unit = False
                for r in results:
                    self._on_result(r)
            else:
                time.sleep(min(self.poll_s, 0.2))
            if self.waiting and time.monotonic() - last_check >= self.poll_s:
                last_check = time.monotonic()
                self._check_waiting()
                if self.waiting and time.monotonic() - last_note > 30:
                    holders = {w.holder.describe() if w.holder else w.describe() for w in self.waiting.values()}
                    log.warning("still waiting for %d units that another run holds: %s (focal-prep status shows the leases; "
                                "focal-prep unlock breaks one)", len(self.waiting), "; ".join(sorted(holders)[:3]), extra={"stage": "-", "episode": "-"})
                    last_note = time.monotonic()
        stuck = [k for k, s in self.state.items() if s in ("pending", "ready")]
        assert not stuck, f"units never became ready: {stuck[:5]}"  # a bug in the bookkeeping

    def _submit_ready(self) -> None:
        """Hand ready units to the executor while it has room, one stage after another in
        turn, so that independent stages progress together."""
        progressed = True
        while progressed:
            progressed = False
            for name in self.plan.selected:
                q = self.ready[name]
                if q and self.executor.free_slots(self.specs[name]) > 0:
                    self._start(q.popleft())
                    progressed = True

    def _resolve_fingerprint(self, key: Key) -> None:
        """A pending unit's upstream is done: its fingerprint from the outputs it reads."""
        name, ep = key
        u = self.units[key]
        if ep is None:
            self._as_planned_exclusions(name)
        digests = self.plan.digests_for(name, self.plan.upstream_units(name, ep), _settled_digests)
        assert digests is not None, f"{name} {u.unit}: upstream not settled"  # bookkeeping bug
        u.inputs, u.fingerprint = self.plan.unit_inputs(name, self.ep_info.get(ep) if ep is not None else None, digests)
        u.pending = False
        st = self.plan.stages[name]
        if ep is None and not u.forced:
            rec = self.store.load_record(name, u.unit, u.fingerprint)
            if rec is not None and (why := st.external_output_missing(self.plan.config, u.fingerprint)):
                u.forced, u.reason = True, why
        if self.store.load_record(name, u.unit, u.fingerprint) is None and u.reason.startswith("after "):
            from .planner import why as why_

            u.reason = why_(self.store.latest_other_record(name, u.unit, u.fingerprint), u.inputs)

    def _as_planned_exclusions(self, name: str) -> None:
        """Before a dataset unit's fingerprint is taken (all the units it reads are settled):
        each unit it reads of an excluded episode, in a stage after the one that excluded the
        episode, counts as the planner plans it on the next run: excluded upstream, with the
        reason of that stage. Whether it ran before the exclusion was known, or learnt of it
        through another excluded unit (``excluded upstream: excluded upstream: ...``), must
        not change the dataset unit's fingerprint, nor the release's bytes."""
        for n in self.specs[name].needs:
            if self.specs[n].unit != "episode":
                continue
            for ep, reason in self.report.excluded.items():
                u = self.plan.by_episode[n].get(ep)
                if u is not None and self.rank[n] > self.excluded_rank[ep]:
                    u.status, u.reason, u.pending, u.digests, u.fingerprint = "excluded", f"excluded upstream: {reason}", False, None, ""

    def _start(self, key: Key) -> None:
        name, ep = key
        u = self.units[key]
        if ep is not None and ep in self.report.excluded and self.excluded_rank[ep] < self.rank[name]:
            # excluded by an earlier stage; one after this one must not stop this unit, whose
            # own exclusion (if any) is the reason that counts
            self._resolve(key, "excluded", reason=f"excluded upstream: {self.report.excluded[ep]}")
            return
        if u.pending:
            self._resolve_fingerprint(key)
        if not u.forced and self._take_record(key):  # cached after all, or another run finished it
            return
        if u.unit not in self.claimed:
            holder = self.store.claim(u.unit, self.me)
            if holder is not None:
                if not self.waiting:
                    log.warning("%s %s: waiting for another run that holds this %s: %s", name, u.unit, "episode" if ep is not None else "dataset unit",
                                holder.describe(), extra={"stage": name, "episode": "-"})
                self.waiting[key] = holder
                self.state[key] = "waiting"
                return
            self.claimed.add(u.unit)
            if not u.forced and self._take_record(key):  # it finished while we were claiming
                return
        self._submit(key, self.attempts.get(key, 0) + 1)

    def _submit(self, key: Key, attempt: int) -> None:
        name, _ = key
        u = self.units[key]
        self.attempts[key] = attempt
        self.state[key] = "running"
        self.began.setdefault(name, time.perf_counter())
        task = _task(self.plan, self.specs[name], u, self.store.unit_dir(name, u.unit, u.fingerprint), self.ep_info, self.done_dirs, self.report, self.lease.run_id)
        self.executor.submit(replace(task, attempt=attempt))

    def _take_record(self, key: Key) -> bool:
        """A committed record for the unit: resolve it from there (True), else False."""
        name, _ = key
        u = self.units[key]
        rec = self.store.load_record(name, u.unit, u.fingerprint)
        if not self._usable(rec):
            return False
        self._from_record(key, rec)
        return True

    def _check_waiting(self) -> None:
        """Units another run holds: read when it has committed them, claimed when its claim is
        gone (that run ended, failed or died)."""
        for key in list(self.waiting):
            u = self.units[key]
            if self._take_record(key):
                del self.waiting[key]
                continue
            st = self.store.claim_state(u.unit)
            if st is None or not st.alive or u.unit in self.claimed:
                del self.waiting[key]
                self.state[key] = "ready"
                self.ready[key[0]].appendleft(key)
            else:
                self.waiting[key] = st

    def _release_delayed(self) -> None:
        if not self.delayed:
            return
        now = time.monotonic()
        due = [d for d in self.delayed if d[0] <= now]
        self.delayed = [d for d in self.delayed if d[0] > now]
        for _, key, _attempt in due:  # back in line: submitted when the executor has room
            self.state[key] = "ready"
            self.ready[key[0]].appendleft(key)

    def _usable(self, rec: dict | None) -> bool:
        """A committed record is this run's answer, unless it excluded the episode and this
        run's on_bad_episode is 'fail' (the planner plans those to run again)."""
        return rec is not None and (not rec.get("excluded") or self.plan.config.on_bad_episode == "exclude")

    def _from_record(self, key: Key, rec: dict) -> None:
        u = self.units[key]
        u.digests = record_digests(rec)
        if rec.get("excluded"):
            self._note_excluded(key, rec["excluded"])
            self._resolve(key, "excluded", reason=rec["excluded"], cached=True)
        else:
            self._resolve(key, "done", cached=True)

    def _on_result(self, r: UnitResult) -> None:
        key = (r.stage, r.episode)
        u = self.units[key]
        self.report.seconds_per_stage[r.stage] += r.seconds
        extra = {"stage": r.stage, "episode": r.episode if r.episode is not None else "-"}
        attempt = self.attempts.get(key, 1)
        if r.status == "failed" and r.error_kind == "transient" and attempt <= self.retries:
            delay = self.backoff_s * 2 ** (attempt - 1)
            log.warning("%s %s attempt %d failed (transient), retrying in %.0f s: %s", r.stage, u.unit, attempt, delay, r.message.splitlines()[0], extra=extra)
            self.report.retried[r.stage] = self.report.retried.get(r.stage, 0) + 1
            _remove_own_temporaries(u, self.store, self.lease.run_id)
            self.state[key] = "delayed"
            self.delayed.append((time.monotonic() + delay, key, attempt + 1))
            return
        self.report.results.append(r if attempt == 1 or r.status != "failed" else replace(r, message=f"{r.message} (gave up after {attempt} attempts)"))
        self.bar.update(1)
        if r.status in ("ok", "excluded"):
            u.digests = r.digests
        if r.status == "ok":
            log.debug("done in %.2fs", r.seconds, extra=extra)
            self._resolve(key, "done")
        elif r.status == "excluded":
            self._note_excluded(key, r.message)
            log.warning("episode excluded: %s", r.message, extra=extra)
            self._resolve(key, "excluded", reason=r.message)
        else:
            if r.episode is not None:
                self.failed_eps.setdefault(r.episode, f"{r.stage}: {r.message.splitlines()[0]}")
            log.error("failed [%s]: %s", r.error_kind or "failed", r.message if r.error_kind != "bug" else r.message.splitlines()[0], extra=extra)
            self._resolve(key, "failed", reason=r.message)

    # -- resolution

    def _note_excluded(self, key: Key, reason: str) -> None:
        """Record an excluded episode; an earlier stage's reason wins over a later one's."""
        name, ep = key
        if ep not in self.excluded_rank or self.rank[name] < self.excluded_rank[ep]:
            self.excluded_rank[ep] = self.rank[name]
            self.report.excluded[ep] = reason

    def _make_ready(self, key: Key) -> None:
        self.state[key] = "ready"
        self.ready[key[0]].append(key)

    def _block(self, key: Key, why: str) -> None:
        self.report.blocked.append((key[0], self.units[key].unit, why))
        self._resolve(key, "blocked", reason=why)
        # (its dependents are blocked for the same reason, see _resolve)

    def _resolve(self, key: Key, outcome: str, reason: str = "", cached: bool = False) -> None:
        """A unit is settled: done (now or from the cache), excluded, failed, blocked or
        skipped. Its dependents learn of it: done or excluded counts as their upstream being
        complete (a dataset unit leaves excluded episodes out; an episode unit of an excluded
        episode is excluded too), anything else blocks them."""
        name, ep = key
        u = self.units[key]
        was = self.state.get(key)
        self.state[key] = outcome
        u.status = {"done": "cached", "excluded": "excluded"}.get(outcome, "blocked" if outcome in ("failed", "blocked") else u.status)
        if outcome == "excluded":
            u.reason, u.pending = reason, False
        if outcome == "done":
            self.done_dirs[name][ep] = self.store.unit_dir(name, u.unit, u.fingerprint)
            if cached:
                self.report.cached[name] += 1
        if was is not None and u.unit in self.outstanding:  # a unit this run had to settle
            self.outstanding[u.unit] -= 1
            if self.outstanding[u.unit] == 0 and u.unit in self.claimed:
                self.store.release_claim(u.unit, self.me)
                self.claimed.discard(u.unit)
        self.left[name] -= 1
        if self.left[name] == 0:
            if name in self.began:
                self.report.wall_per_stage[name] = time.perf_counter() - self.began[name]
            self.executor.stage_done(name)
        for d in self.dependents.pop(key, []):
            if self.state.get(d) != "pending":
                continue
            if outcome == "done" or (outcome == "excluded" and d[1] is None and ep is not None):
                self.missing[d] -= 1
                if self.missing[d] == 0:
                    self._make_ready(d)
            elif outcome == "excluded" and ep is not None:
                self._note_excluded(key, reason)
                self._resolve(d, "excluded", reason=f"excluded upstream: {reason}")
            elif outcome == "failed" and d[1] is not None:
                self._block(d, f"upstream failed: {self.failed_eps.get(ep, name)}")  # type: ignore[arg-type]
            elif outcome == "blocked" and d[1] is not None:
                self._block(d, reason)
            else:
                self._block(d, f"upstream {name} did not complete")

    def release_claims(self) -> None:
        for key in list(self.claimed):  # interrupted or done: give our claims back
            self.store.release_claim(key, self.me)
        self.claimed.clear()


def _settled_digests(u: PlannedUnit) -> dict[str, Any] | None:
    """A unit's output digests once it is settled in this run (done or excluded with a record)."""
    return u.digests if u.status in ("cached", "excluded") and not u.pending else None


def _remove_own_temporaries(u: PlannedUnit, store: Any, run_id: str) -> None:
    """Before a retry: this run's temporaries of the unit (its failed attempt's; one attempt
    runs at a time per unit, so none of them is still being written)."""
    parent = store.unit_parent(u.stage, u.unit)
    if parent.exists():
        for d in parent.glob(f".tmp-*-r{run_id}-*"):
            shutil.rmtree(d, ignore_errors=True)


def _task(plan: Plan, spec, u, final, ep_info, done_dirs, report, run_id: str) -> UnitTask:
    """A unit's picklable task: it carries only what that unit reads (an episode unit: its own
    episode and upstream folders; a dataset unit: every episode's)."""
    name = spec.name
    episode_unit = u.episode is not None
    fps = {n: ({str(x.episode): x.fingerprint for x in plan.units[n] if x.fingerprint and x.status in ("cached", "excluded")}
               if plan.spec(n).unit == "episode" else plan.units[n][0].fingerprint)
           for n in spec.needs} if not episode_unit else {}
    ctx = UnitContext(
        stage=name,
        config=plan.config,
        out_dir=final,
        params=u.inputs["params"],
        episode=ep_info.get(u.episode) if episode_unit else None,
        episodes=[] if episode_unit else list(plan.episodes),
        upstream={n: done_dirs[n][u.episode] for n in spec.needs if plan.spec(n).unit == "episode" and episode_unit}
        | {n: done_dirs[n][None] for n in spec.needs if plan.spec(n).unit == "dataset"},
        # in episode order, never in the order units happened to finish (a release's bytes follow it)
        upstream_all={} if episode_unit else {n: dict(sorted((e, d) for e, d in done_dirs[n].items() if e is not None)) for n in spec.needs if plan.spec(n).unit == "episode"},
        upstream_fingerprints=fps,
        excluded={} if episode_unit else dict(sorted(report.excluded.items())),
        run_id=run_id,
    )
    # on_bad_episode excludes episodes: a dataset unit's DataError is a failure (it has no output to read)
    return UnitTask(spec, u.unit, u.fingerprint, u.inputs, final, ctx, plan.config.on_bad_episode == "exclude" and episode_unit,
                    run_id=run_id, replace=u.forced)


__all__ = ["RunReport", "run_plan", "DEFAULT_TTL_S"]
