"""The runner streams units: no stage barrier. Independent stages (geometry and motion) run
side by side, and a unit starts as soon as its own upstream units are done."""

from __future__ import annotations

from focal_prep.config import load_run_config
from focal_prep.engine import build_plan, run_plan
from focal_prep.engine.executors import LocalProcessExecutor, SerialExecutor

TIMED = {"geometry": "tests.timed_stages:TimedGeometry", "motion": "tests.timed_stages:TimedMotion", "pool": "tests.timed_stages:TimedPool"}


def _timed_plan(cfg):
    plan = build_plan(cfg, until="pool")
    plan.specs = [s.model_copy(update={"impl": TIMED[s.name]}) if s.name in TIMED else s for s in plan.specs]
    return plan


def test_geometry_and_motion_overlap_and_pool_starts_before_the_stage_ends(demo_copy):
    cfg = load_run_config(demo_copy())
    assert run_plan(build_plan(cfg, until="qc"), progress=False).ok
    report = run_plan(_timed_plan(cfg), LocalProcessExecutor(2), progress=False)
    assert report.ok, report.describe()
    saw = {(r.stage, r.episode): r.summary["saw"] for r in report.results}
    assert len(saw) == 6  # geometry, motion, pool of 2 episodes
    assert saw[("geometry", 0)] is True, "motion of episode 0 did not start while its geometry ran"
    assert saw[("motion", 1)] is True, "pool of episode 0 did not start before motion of episode 1 ended"


def test_serial_order_is_dependency_order(demo_copy):
    """One worker: every unit runs after all of its upstream units, whatever order they end in."""
    cfg = load_run_config(demo_copy())
    report = run_plan(build_plan(cfg), SerialExecutor(), progress=False)
    assert report.ok, report.describe()
    order = [(r.stage, r.episode) for r in report.results]
    plan = build_plan(cfg)
    pos = {k: i for i, k in enumerate(order)}
    for (stage, ep), i in pos.items():
        for need in plan.spec(stage).needs:
            ups = [k for k in pos if k[0] == need and (ep is None or k[1] == ep or k[1] is None)]
            assert ups and all(pos[k] < i for k in ups), (stage, ep, need)
    assert {s for s, _ in order} == set(plan.selected)


def test_a_finished_stage_frees_its_models_in_a_worker():
    """Workers run several stages side by side; a stage's models go once it has no units
    left, and a model another running stage also uses stays."""
    from focal_prep.engine import models

    models.clear_models()
    built = []

    def build(name):
        return lambda: built.append(name) or object()

    models.set_current_stage("geometry")
    models.shared_model({"geometry_teacher": 1}, build("g"))
    models.shared_model({"shared_segmenter": 1}, build("s"))
    models.set_current_stage("motion")
    models.shared_model({"motion_teacher": 1}, build("m"))
    models.shared_model({"shared_segmenter": 1}, build("s"))
    assert built == ["g", "s", "m"]
    assert models.drop_stage_models(["geometry"]) == 1  # the segmenter is motion's too
    models.set_current_stage("motion")
    models.shared_model({"shared_segmenter": 1}, build("s"))
    models.shared_model({"motion_teacher": 1}, build("m"))
    assert built == ["g", "s", "m"]  # still cached
    assert models.drop_stage_models(["geometry", "motion"]) == 2
    models.shared_model({"motion_teacher": 1}, build("m"))
    assert built == ["g", "s", "m", "m"]  # rebuilt after it was dropped
    models.clear_models()
    models.set_current_stage("")
