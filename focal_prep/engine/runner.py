"""Runs a plan stage by stage, with an executor, and reports what failed or was excluded."""

from __future__ import annotations

import logging
import time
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
    seconds_per_stage: dict[str, float] = field(default_factory=dict)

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
            "failures": [{"stage": r.stage, "unit": r.unit, "message": r.message} for r in self.failures],
            "excluded": {str(k): v for k, v in sorted(self.excluded.items())},
            "blocked": [{"stage": s, "unit": u, "reason": why} for s, u, why in self.blocked],
        }

    def describe(self) -> str:
        lines = []
        for s, secs in self.seconds_per_stage.items():
            ran = sum(1 for r in self.results if r.stage == s and r.status == "ok")
            lines.append(f"  {s}: {ran} ran, {self.cached.get(s, 0)} cached ({secs:.1f}s)")
        for ep, why in sorted(self.excluded.items()):
            lines.append(f"  EXCLUDED episode {ep}: {why}")
        for r in self.failures:
            lines.append(f"  FAILED {r.stage} {r.unit}: {r.message}")
        for s, u, why in self.blocked:
            lines.append(f"  BLOCKED {s} {u}: {why}")
        return "\n".join(lines)


def run_plan(plan: Plan, executor: Executor | None = None, progress: bool = True) -> RunReport:
    executor = executor or make_executor(1)
    assert plan.store is not None
    report = RunReport()
    failed_eps: dict[int, str] = {}
    done_dirs: dict[str, dict[int | None, Any]] = {}
    fps: dict[str, dict[int | None, str]] = {}
    for name in plan.selected:
        spec = plan.spec(name)
        n_cleaned = plan.store.clean_temporaries(name)
        if n_cleaned:
            log.info("%s: removed %d temporary folders left by an interrupted run", name, n_cleaned, extra={"stage": name, "episode": "-"})
        t0 = time.perf_counter()
        done_dirs[name], fps[name] = {}, {}
        tasks: list[UnitTask] = []
        report.cached[name] = 0
        for u in plan.units[name]:
            final = plan.store.unit_dir(name, u.unit, u.fingerprint)
            fps[name][u.episode] = u.fingerprint
            if u.episode is not None and u.episode in report.excluded:
                u.status = "excluded"
            if u.status == "excluded":
                report.excluded.setdefault(u.episode, u.reason)  # type: ignore[arg-type]
                continue
            if u.status == "skipped":
                continue
            if u.status == "cached":
                report.cached[name] += 1
                done_dirs[name][u.episode] = final
                continue
            if u.episode is not None and u.episode in failed_eps:
                report.blocked.append((name, u.unit, f"upstream failed: {failed_eps[u.episode]}"))
                continue
            missing = [n for n in spec.needs if _upstream_missing(plan, done_dirs, n, u.episode, report.excluded)]
            if missing:
                report.blocked.append((name, u.unit, f"upstream {', '.join(missing)} did not complete"))
                continue
            ep_info = next((e for e in plan.episodes if e.episode_index == u.episode), None)
            ctx = UnitContext(
                stage=name,
                config=plan.config,
                out_dir=final,
                params=u.inputs["params"],
                episode=ep_info,
                episodes=list(plan.episodes),
                upstream={n: done_dirs[n][u.episode] for n in spec.needs if plan.spec(n).unit == "episode" and u.episode is not None}
                | {n: done_dirs[n][None] for n in spec.needs if plan.spec(n).unit == "dataset"},
                upstream_all={n: {e: d for e, d in done_dirs[n].items() if e is not None} for n in spec.needs if plan.spec(n).unit == "episode"} if u.episode is None else {},
                upstream_fingerprints={n: fps[n][None] if plan.spec(n).unit == "dataset" else {str(k): v for k, v in fps[n].items()} for n in spec.needs},
                excluded=dict(report.excluded),
            )
            tasks.append(UnitTask(spec, u.unit, u.fingerprint, u.inputs, final, ctx, plan.config.on_bad_episode == "exclude"))

        bar = tqdm(total=len(tasks), desc=name, unit="unit", disable=not progress or not tasks, leave=False)

        def on_result(r: UnitResult, _name: str = name) -> None:
            report.results.append(r)
            bar.update(1)
            extra = {"stage": r.stage, "episode": r.episode if r.episode is not None else "-"}
            if r.status == "ok":
                done_dirs[_name][r.episode] = plan.store.unit_dir(_name, r.unit, fps[_name][r.episode])  # type: ignore[union-attr]
                log.debug("done in %.2fs", r.seconds, extra=extra)
            elif r.status == "excluded":
                report.excluded[r.episode] = r.message  # type: ignore[index]
                log.warning("episode excluded: %s", r.message, extra=extra)
            else:
                if r.episode is not None:
                    failed_eps[r.episode] = f"{r.stage}: {r.message.splitlines()[0]}"
                log.error("failed: %s", r.message, extra=extra)

        executor.map(tasks, on_result)
        bar.close()
        report.seconds_per_stage[name] = time.perf_counter() - t0
    return report


def _upstream_missing(plan: Plan, done_dirs: dict, stage: str, episode: int | None, excluded: dict[int, str]) -> bool:
    if plan.spec(stage).unit == "dataset":
        return None not in done_dirs.get(stage, {})
    if episode is not None:
        return episode not in done_dirs.get(stage, {})
    # dataset unit over episode units: every non-excluded episode must be done
    return any(u.episode not in excluded and u.episode not in done_dirs.get(stage, {}) for u in plan.units[stage])
