"""The Ray executor: same release bytes as a local run, retries, a killed worker, the
shared-filesystem probe, configuration. One local Ray (2 CPUs) for the whole module."""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path

import pytest
import yaml

from focal_prep.config import load_run_config
from focal_prep.engine import build_plan, run_plan
from focal_prep.engine.ray_executor import check_shared_root, pool_size_for, probe_worker
from focal_prep.errors import ConfigError

from .conftest import copy_demo

REPO = Path(__file__).resolve().parents[1]
AUDIT = {"stages.geometry.audit.rows": [[0, 5], [1, 0]], "stages.motion.audit.rows": [[0, 5]]}  # as conftest.demo_release


def files_under(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray")
    # workers import tests.ray_stages: they inherit this environment from the raylet
    saved = {k: os.environ.get(k) for k in ("PYTHONPATH", "RAY_USAGE_STATS_ENABLED")}
    os.environ["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [saved["PYTHONPATH"]])])
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING, configure_logging=False)
    yield ray
    ray.shutdown()
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def test_whole_dag_on_ray_gives_the_local_release(ray_cluster, demo_release, demo_src, tmp_path):
    from focal_prep.cli import main

    _, local_release = demo_release
    cfg_path = copy_demo(demo_src, tmp_path / "demo", **AUDIT, executor={"kind": "local", "max_retries": 1})
    assert main(["run", str(cfg_path), "--executor", "ray", "--quiet"]) == 0
    cfg = load_run_config(cfg_path)
    out = cfg.path(cfg.output_root)
    ray_files, local_files = files_under(out / "releases" / "synthetic-demo" / "1"), files_under(local_release)
    assert sorted(ray_files) == sorted(local_files) and len(ray_files) > 5
    assert [k for k in ray_files if ray_files[k] != local_files[k]] == []
    # one log per unit, each with its attempt header
    plan = build_plan(cfg)
    for stage in plan.selected:
        for u in plan.units[stage]:
            text = (out / "logs" / stage / f"{u.unit}.log").read_text()
            assert f"{stage} {u.unit} attempt 1 on" in text and "ok in" in text
    # idempotence: everything is cached now; nothing reruns
    assert all(u.status == "cached" for us in plan.units.values() for u in us)
    assert list((out / "cache").glob("*/*/.tmp-*")) == []


def test_failed_and_killed_units_are_retried(ray_cluster, demo_release, demo_src, tmp_path):
    from focal_prep.engine.ray_executor import RayExecutor

    local_cfg, _ = demo_release
    local_out = load_run_config(local_cfg).path(load_run_config(local_cfg).output_root)
    cfg = load_run_config(copy_demo(demo_src, tmp_path / "demo", **AUDIT))
    out = cfg.path(cfg.output_root)
    plan = build_plan(cfg, stage="motion")
    swap = {"ingest": "tests.ray_stages:FlakyIngest", "motion": "tests.ray_stages:CrashingMotion"}
    plan.specs = [s.model_copy(update={"impl": swap[s.name]}) if s.name in swap else s for s in plan.specs]
    report = run_plan(plan, RayExecutor(), progress=False, max_retries=1, retry_backoff_s=0.05)

    # episode 0: ingest raised once, motion's worker died mid-unit; both retried and done
    ok = {(r.stage, r.unit) for r in report.results if r.status == "ok"}
    assert {("ingest", "ep_000000"), ("motion", "ep_000000")} <= ok
    assert "attempt 2" in (out / "logs" / "ingest" / "ep_000000.log").read_text()
    motion_log = (out / "logs" / "motion" / "ep_000000.log").read_text()
    assert "motion ep_000000 attempt 1" in motion_log and "motion ep_000000 attempt 2" in motion_log
    # nothing half-written: the unit equals the local run's, and no temporary folder is left
    unit = plan.store.unit_dir("motion", "ep_000000", next(u.fingerprint for u in plan.units["motion"] if u.episode == 0))
    rel = unit.relative_to(out)
    assert files_under(unit) == files_under(local_out / rel)
    assert list((out / "cache").glob("*/*/.tmp-*")) == []
    # episode 1: ingest fails on every attempt -> reported with the reason, downstream blocked
    [failed] = report.failures
    assert (failed.stage, failed.unit) == ("ingest", "ep_000001")
    assert "TransientError: flaky ingest, attempt 2" in failed.message and "gave up after 2 attempts" in failed.message
    assert {(s, u) for s, u, _ in report.blocked} == {("masks", "ep_000001"), ("motion", "ep_000001")}  # motion needs no annotation


def test_probe_fails_clearly_when_workers_see_another_filesystem(tmp_path):
    root = tmp_path / "out"
    elsewhere = tmp_path / "worker-mount"

    def workers_with_own_disk(probe_dir: str, token: str):
        # a node whose "output root" is a different folder at the same path
        return [probe_worker(str(elsewhere / Path(probe_dir).relative_to(tmp_path)), token)]

    with pytest.raises(ConfigError, match=f"output root {root} is not one shared filesystem.*does not see the file the driver wrote"):
        check_shared_root(root, workers_with_own_disk)
    assert check_shared_root(root, lambda d, t: [probe_worker(d, t), probe_worker(d, t)]) == 2
    assert list(root.rglob("*")) == []  # the probe cleans up


def test_pool_size_and_config(demo_copy, monkeypatch):
    cluster = {"CPU": 16.0, "GPU": 8.0, "memory": 200e9}
    assert pool_size_for("geometry", {"CPU": 2, "GPU": 1, "memory": 8e9}, cluster, None) == 8
    assert pool_size_for("geometry", {"CPU": 2, "GPU": 1, "memory": 8e9}, cluster, 3) == 3
    with pytest.raises(ConfigError, match="executor.pool_size 9: stage 'geometry' needs CPU 2, GPU 1.*at most 8 fit"):
        pool_size_for("geometry", {"CPU": 2, "GPU": 1, "memory": 8e9}, cluster, 9)
    with pytest.raises(ConfigError, match="stage 'motion' needs .*memory 300.0 GB"):
        pool_size_for("motion", {"CPU": 1, "memory": 300e9}, cluster, None)

    # the executor block changes neither fingerprints nor what a release records
    plain = load_run_config(demo_copy())
    on_ray = plain.model_copy(update={"executor": plain.executor.model_copy(update={"kind": "ray", "pool_size": 4})})
    assert "executor" not in on_ray.resolved() and on_ray.resolved() == plain.resolved()
    fps = lambda c: {s: [u.fingerprint for u in us] for s, us in build_plan(c).units.items()}  # noqa: E731
    assert fps(on_ray) == fps(plain)
    path = plain.source_path
    raw = yaml.safe_load(path.read_text())
    raw["executor"] = {"kind": "ray", "adress": "auto"}
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigError, match="executor.adress: unknown key"):
        load_run_config(path)

    # Ray missing: a ConfigError naming the extra
    from focal_prep.engine.ray_executor import RayExecutor

    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ConfigError, match=r"pip install 'focal-prep\[ray\]'"):
        RayExecutor()


def test_geometry_and_motion_run_at_the_same_time_on_ray(ray_cluster, demo_copy):
    """No stage barrier on Ray either: the two teacher stages' actor pools share the cluster.
    (The timed stages declare half a CPU per actor so that both pools and a pool task fit in 2.)"""
    from focal_prep.engine.ray_executor import RayExecutor
    from focal_prep.engine.stage import Resources

    from .test_streaming import TIMED

    cfg = load_run_config(demo_copy())
    assert run_plan(build_plan(cfg, until="masks"), progress=False).ok
    plan = build_plan(cfg, until="pool")
    small = Resources(cpus=0.5, gpus=1, memory_gb=0.5)
    plan.specs = [s.model_copy(update={"impl": TIMED[s.name], "resources": small if s.name != "pool" else s.resources}) if s.name in TIMED else s for s in plan.specs]
    report = run_plan(plan, RayExecutor(max_retries=0), progress=False)
    assert report.ok, report.describe()
    saw = {(r.stage, r.episode): r.summary["saw"] for r in report.results}
    assert saw[("geometry", 0)] is True and saw[("motion", 1)] is True, saw
