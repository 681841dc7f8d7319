"""Second reading of the streaming scheduler (runner._Scheduler) and its executors: cases the
first tests did not cover."""

from __future__ import annotations

import time

from focal_prep.config import load_run_config
from focal_prep.engine import build_plan, run_plan
from focal_prep.engine.executors import LocalProcessExecutor

EXCLUDING = {"geometry": "tests.review_stages:ExcludingGeometry", "motion": "tests.review_stages:ExcludingMotion"}


def _swap(plan, impls):
    plan.specs = [s.model_copy(update={"impl": impls[s.name]}) if s.name in impls else s for s in plan.specs]
    return plan


def test_excluded_reason_does_not_depend_on_which_unit_ends_last(demo_copy):
    """Geometry and motion of one episode both find it unusable, side by side. The reason
    recorded (what a release writes in its manifest and rows) must be the one a rerun reports
    and a one-worker run gives: the earliest stage's, not the last one to finish."""
    cfg = load_run_config(demo_copy(on_bad_episode="exclude"))
    assert run_plan(build_plan(cfg, until="masks"), progress=False).ok
    first = run_plan(_swap(build_plan(cfg, until="motion"), EXCLUDING), LocalProcessExecutor(2), progress=False)
    assert first.ok and set(first.excluded) == {0}, first.describe()
    rerun = run_plan(_swap(build_plan(cfg, until="motion"), EXCLUDING), progress=False)
    assert rerun.results == []  # everything cached or excluded
    assert rerun.excluded == first.excluded
    assert "geometry: bad frame" in first.excluded[0], first.excluded


def test_each_unit_whose_worker_died_gets_its_own_retry(demo_copy):
    """Worker deaths are counted per unit by the runner (they used to be counted per task
    object by the executor, and a later task at a freed task's address inherited its count):
    every episode's first attempt kills its worker, and each one is retried once."""
    cfg = load_run_config(demo_copy())
    plan = _swap(build_plan(cfg, until="ingest"), {"ingest": "tests.review_stages:DyingOnceIngest"})
    report = run_plan(plan, LocalProcessExecutor(1), progress=False, retry_backoff_s=0.05)
    assert report.ok, report.describe()
    assert report.retried == {"ingest": 2} and sorted(r.unit for r in report.results) == ["ep_000000", "ep_000001"]


def test_a_fully_cached_rerun_on_ray_needs_no_cluster(demo_copy, monkeypatch):
    """Nothing to run: the Ray executor must not connect (the old executor returned at once;
    `focal-prep run --executor ray` of a finished run must not need a cluster)."""
    from focal_prep.engine import ray_executor

    cfg = load_run_config(demo_copy())
    assert run_plan(build_plan(cfg, until="ingest"), progress=False).ok
    plan = build_plan(cfg, until="ingest")
    assert all(u.status == "cached" for u in plan.units["ingest"])

    def no_cluster(self):
        raise AssertionError("connected to Ray with nothing to run")

    monkeypatch.setattr(ray_executor.RayExecutor, "connect", no_cluster)
    ex = ray_executor.RayExecutor(probe=False)
    report = run_plan(plan, ex, progress=False)
    assert report.ok and report.cached == {"ingest": 2}


def test_an_episode_excluded_earlier_fails_when_the_policy_is_now_fail(demo_copy):
    """The planner marks a unit excluded under on_bad_episode 'exclude' to run again under
    'fail' ("excluded earlier ..."). The runner must not take the old excluded record as the
    answer: the run fails with the episode's error instead of passing with it excluded."""
    import json

    cfg = load_run_config(demo_copy(on_bad_episode="exclude"))
    gt = cfg.path(cfg.stages.annotate.path)
    d = json.loads(gt.read_text())
    d["episodes"]["1"][1]["start"] = 0  # goes backwards
    gt.write_text(json.dumps(d))
    first = run_plan(build_plan(cfg, until="annotate"), progress=False)
    assert first.ok and list(first.excluded) == [1], first.describe()
    strict = cfg.model_copy(update={"on_bad_episode": "fail"})
    plan = build_plan(strict, until="annotate")
    assert plan.unit("annotate", 1).status == "run" and "excluded earlier" in plan.unit("annotate", 1).reason
    again = run_plan(plan, progress=False)
    assert not again.ok and again.excluded == {}, again.describe()
    assert [(r.stage, r.episode) for r in again.failures] == [("annotate", 1)] and "backwards" in again.failures[0].message


NOOP = {s: f"tests.review_stages:Noop{s.capitalize()}" for s in ("ingest", "annotate", "masks", "geometry", "motion")}


def test_a_dataset_unit_with_a_data_error_blocks_the_release_instead_of_crashing(demo_copy):
    """Every episode excluded: stats raises a DataError (empty train split). The release, which
    reads the stats unit, is blocked and reported (the old runner did so); it must not crash
    the run with a KeyError while building the release's task."""
    cfg = load_run_config(demo_copy(on_bad_episode="exclude"))
    plan = _swap(build_plan(cfg), {**NOOP, "pool": "tests.review_stages:UnusablePool"})
    report = run_plan(plan, progress=False)
    assert not report.ok
    assert sorted(k for k in report.excluded if k is not None) == [0, 1]
    assert [(r.stage, r.status) for r in report.results if r.stage == "stats"] == [("stats", "failed")]
    assert "train split is empty" in report.failures[0].message
    assert [b[0] for b in report.blocked] == ["release"]
    assert "FAILED stats" in report.describe() and report.to_json()["blocked"][0]["stage"] == "release"
