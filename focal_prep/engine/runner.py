"""Runs a plan with an executor, each unit as soon as its upstream units are done, and
reports what ran, what was cached, failed, blocked or excluded."""

from __future__ import annotations

import logging
import time
from collections import defaultdict, deque
from dataclasses import dataclass, field
from typing import Any

from tqdm import tqdm

from .executors import Executor, UnitResult, UnitTask, make_executor
from .planner import Plan
from .stage import UnitContext

log = logging.getLogger("focal_prep")


@dataclass
class RunReport:
    results: list[UnitResult] = field(default_factory=list)
    cached: dict[str, int] = field(default_factory=dict)
    excluded: dict[int, str] = field(default_factory=dict)
    blocked: list[tuple[str, str, str]] = field(default_factory=list)
    # a stage's unit time (summed over its units: its cost, whatever ran beside it) and its
    # wall span (first unit started to last unit ended: stages overlap, so these overlap too)
    seconds_per_stage: dict[str, float] = field(default_factory=dict)
    wall_per_stage: dict[str, float] = field(default_factory=dict)
    wall_s: float = 0.0

    @property
    def failures(self) -> list[UnitResult]:
        return [r for r in self.results if r.status == "failed"]

    @property
    def ok(self) -> bool:
        return not self.failures and not self.blocked

    def to_json(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "ran": {s: sum(1 for r in self.results if r.stage == s and r.status == "ok") for s in self.seconds_per_stage},
            "cached": self.cached,
            "seconds_per_stage": {k: round(v, 3) for k, v in self.seconds_per_stage.items()},
            "wall_per_stage": {k: round(v, 3) for k, v in self.wall_per_stage.items()},
            "wall_s": round(self.wall_s, 3),
            "failures": [{"stage": r.stage, "unit": r.unit, "message": r.message} for r in self.failures],
            "excluded": {str(k): v for k, v in sorted(self.excluded.items())},
            "blocked": [{"stage": s, "unit": u, "reason": why} for s, u, why in self.blocked],
        }

    def describe(self) -> str:
        lines = []
        for s, secs in self.seconds_per_stage.items():
            ran = sum(1 for r in self.results if r.stage == s and r.status == "ok")
            lines.append(f"  {s}: {ran} ran, {self.cached.get(s, 0)} cached ({secs:.1f}s of unit time)")
        if self.wall_s:
            lines.append(f"  wall time {self.wall_s:.1f}s")
        for ep, why in sorted(self.excluded.items()):
            lines.append(f"  EXCLUDED episode {ep}: {why}")
        for r in self.failures:
            lines.append(f"  FAILED {r.stage} {r.unit}: {r.message}")
        for s, u, why in self.blocked:
            lines.append(f"  BLOCKED {s} {u}: {why}")
        return "\n".join(lines)


Key = tuple  # (stage, episode index or None for a dataset unit)


def run_plan(plan: Plan, executor: Executor | None = None, progress: bool = True, wait_poll_s: float = 0.5) -> RunReport:
    """Run the plan's units, each as soon as the units it reads are done (no stage barrier:
    geometry and motion of one episode run side by side, and an episode's pool unit starts
    while other episodes are still in their teachers). Each unit to run is claimed first: a
    unit that another live run on the same output root is computing is waited for, not
    computed again. Which units run depends only on the plan; the order they finish in
    changes no byte of any output."""
    executor = executor or make_executor(1)
    assert plan.store is not None
    sched = _Scheduler(plan, executor, progress, wait_poll_s)
    try:
        sched.run()
    except BaseException:
        executor.abort()
        raise
    finally:
        sched.release_claims()
    executor.finish()
    sched.report.wall_s = time.perf_counter() - sched.t0
    return sched.report


class _Scheduler:
    """The dependency bookkeeping of one run: which units wait for which, which are ready."""

    def __init__(self, plan: Plan, executor: Executor, progress: bool, wait_poll_s: float) -> None:
        self.plan, self.executor, self.store = plan, executor, plan.store
        self.report = RunReport()
        self.poll_s = wait_poll_s
        self.specs = {n: plan.spec(n) for n in plan.selected}
        self.units: dict[Key, Any] = {(n, u.episode): u for n in plan.selected for u in plan.units[n]}
        self.state: dict[Key, str] = {}
        self.missing: dict[Key, int] = {}  # unresolved upstream units per unit
        self.dependents: dict[Key, list[Key]] = defaultdict(list)
        self.ready: dict[str, deque[Key]] = {n: deque() for n in plan.selected}
        self.left: dict[str, int] = {n: 0 for n in plan.selected}  # units not yet resolved
        self.waiting: dict[Key, dict] = {}  # units another run holds -> its holder
        self.held: set[Key] = set()
        self.done_dirs: dict[str, dict[int | None, Any]] = {n: {} for n in plan.selected}
        self.fps: dict[str, dict[int | None, str]] = {n: {u.episode: u.fingerprint for u in plan.units[n]} for n in plan.selected}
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
        self.bar.close()

    # -- the loop

    def _loop(self) -> None:
        last_check = last_note = time.monotonic()
        while True:
            self._submit_ready()
            if not self.executor.busy() and not self.waiting and not any(self.ready.values()):
                break
            if self.executor.busy():
                for r in self.executor.poll(self.poll_s if self.waiting else 1.0):
                    self._on_result(r)
            else:
                time.sleep(self.poll_s)
            if self.waiting and time.monotonic() - last_check >= self.poll_s:
                last_check = time.monotonic()
                self._check_waiting()
                if self.waiting and time.monotonic() - last_note > 30:
                    log.warning("still waiting for %d units of another run", len(self.waiting), extra={"stage": "-", "episode": "-"})
                    last_note = time.monotonic()
        stuck = [k for k, s in self.state.items() if s == "pending"]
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

    def _start(self, key: Key) -> None:
        name, ep = key
        u = self.units[key]
        if ep is not None and ep in self.report.excluded and self.excluded_rank[ep] < self.rank[name]:
            # excluded by an earlier stage; one after this one must not stop this unit, whose
            # own exclusion (if any) is the reason that counts
            self._resolve(key, "excluded", reason=f"excluded upstream: {self.report.excluded[ep]}")
            return
        rec = self.store.load_record(name, u.unit, u.fingerprint)
        if self._usable(rec) and u.reason != "--force":  # another run finished it after we planned
            self._from_record(key, rec)
            return
        holder = self.store.claim(name, u.unit, u.fingerprint)
        if holder is not None:
            if not self.waiting:
                log.warning("%s %s: waiting for another run that is computing it (pid %s on %s)", name, u.unit, holder.get("pid"), holder.get("host"), extra={"stage": name, "episode": "-"})
            self.waiting[key] = holder
            self.state[key] = "waiting"
            return
        self.held.add(key)
        self.state[key] = "running"
        self.began.setdefault(name, time.perf_counter())
        self.executor.submit(_task(self.plan, self.specs[name], u, self.store.unit_dir(name, u.unit, u.fingerprint), self.ep_info, self.done_dirs, self.fps, self.report))

    def _check_waiting(self) -> None:
        """Units another run holds: taken over when its claim is gone (that run failed or
        died), read when it has committed them."""
        for key in list(self.waiting):
            name, _ = key
            u = self.units[key]
            rec = self.store.load_record(name, u.unit, u.fingerprint)
            if self._usable(rec):
                del self.waiting[key]
                self._from_record(key, rec)
            elif self.store.claim_holder(name, u.unit, u.fingerprint) is None:
                del self.waiting[key]
                self.state[key] = "ready"
                self.ready[name].appendleft(key)

    def _usable(self, rec: dict | None) -> bool:
        """A committed record is this run's answer, unless it excluded the episode and this
        run's on_bad_episode is 'fail' (the planner plans those to run again)."""
        return rec is not None and (not rec.get("excluded") or self.plan.config.on_bad_episode == "exclude")

    def _from_record(self, key: Key, rec: dict) -> None:
        if rec.get("excluded"):
            self._note_excluded(key, rec["excluded"])
            self._resolve(key, "excluded", reason=rec["excluded"], cached=True)
        else:
            self._resolve(key, "done", cached=True)

    def _on_result(self, r: UnitResult) -> None:
        key = (r.stage, r.episode)
        self.report.results.append(r)
        self.report.seconds_per_stage[r.stage] += r.seconds
        self.bar.update(1)
        u = self.units[key]
        self.store.release_claim(r.stage, u.unit, u.fingerprint)
        self.held.discard(key)
        extra = {"stage": r.stage, "episode": r.episode if r.episode is not None else "-"}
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
            log.error("failed: %s", r.message, extra=extra)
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
        self.state[key] = outcome
        if outcome == "done":
            self.done_dirs[name][ep] = self.store.unit_dir(name, self.units[key].unit, self.units[key].fingerprint)
            if cached:
                self.report.cached[name] += 1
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
        for key in self.held:  # interrupted: give our claims back
            u = self.units[key]
            self.store.release_claim(key[0], u.unit, u.fingerprint)
        self.held.clear()


def _task(plan: Plan, spec, u, final, ep_info, done_dirs, fps, report) -> UnitTask:
    """A unit's picklable task: it carries only what that unit reads (an episode unit: its own
    episode and upstream folders; a dataset unit: every episode's)."""
    name = spec.name
    episode_unit = u.episode is not None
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
        upstream_fingerprints={} if episode_unit else {n: fps[n][None] if plan.spec(n).unit == "dataset" else {str(k): v for k, v in fps[n].items()} for n in spec.needs},
        excluded={} if episode_unit else dict(sorted(report.excluded.items())),
    )
    # on_bad_episode excludes episodes: a dataset unit's DataError is a failure (it has no output to read)
    return UnitTask(spec, u.unit, u.fingerprint, u.inputs, final, ctx, plan.config.on_bad_episode == "exclude" and episode_unit)
