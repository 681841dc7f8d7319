"""The engine's contracts (issue 24): one lease type, three failure classes, fingerprints of
what a unit really read, Ctrl-C, and the smaller defects found by trying it as a user."""

from __future__ import annotations

import json
import os
import shutil
import socket
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from focal_prep.cli import main as cli
from focal_prep.config import load_run_config
from focal_prep.engine import build_plan, run_plan
from focal_prep.engine import codehash
from focal_prep.engine.executors import LocalProcessExecutor, SerialExecutor
from focal_prep.engine.lease import Holder, RunLease, boot_id, process_start
from focal_prep.engine.store import UnitStore
from focal_prep.errors import ConfigError, DataError, TransientError, failure_kind
from focal_prep.release.verify import verify_release

from .conftest import copy_demo


def statuses(plan) -> dict[str, dict[str, int]]:
    return {s: plan.counts(s) for s in plan.selected}


def ran(report) -> dict[str, int]:
    out: dict[str, int] = {}
    for r in report.results:
        if r.status == "ok":
            out[r.stage] = out.get(r.stage, 0) + 1
    return out


def _swap(plan, impls):
    plan.specs = [s.model_copy(update={"impl": impls[s.name]}) if s.name in impls else s for s in plan.specs]
    return plan


# ----------------------------------------------------------------------------- one full run, copied


@pytest.fixture(scope="module")
def finished(demo_release) -> Path:
    """The synthetic demo run through every stage (the session's shared run: its folder, out/
    included, which each test copies before changing anything)."""
    return demo_release[0].parent


def copy_finished(finished: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "demo"
    shutil.copytree(finished, dst, symlinks=True)
    return dst / "run.yaml"


def release_dir(cfg_path: Path) -> Path:
    cfg = load_run_config(cfg_path)
    return cfg.path(cfg.output_root) / "releases" / cfg.stages.release.name / cfg.stages.release.version


def test_audit_passes_a_release_with_a_rejected_annotation(finished, tmp_path, capsys):
    """Defect 6: pool writes no subtask/task target for a rejected annotation; audit pooled
    the fresh features over the annotation anyway and failed a release that verifies."""
    cfg_path = copy_finished(finished, tmp_path)
    (cfg_path.parent / "review.json").write_text(json.dumps({"format": "focal-prep/review@1", "episodes": {"1": {"decision": "reject", "note": "wrong boundaries"}}}))
    _set(cfg_path, ["stages", "annotate", "review"], "review.json")
    _set(cfg_path, ["stages", "release", "version"], "2")
    _set(cfg_path, ["stages", "geometry", "audit", "rows"], [[0, 5], [1, 3]])
    _set(cfg_path, ["stages", "motion", "audit", "rows"], [[0, 2], [1, 3]])
    report = run_plan(build_plan(load_run_config(cfg_path)), progress=False)
    assert report.ok and ran(report) == {"annotate": 1, "pool": 1, "stats": 1, "release": 1}, ran(report)
    rel = release_dir(cfg_path)
    assert verify_release(rel, config=cfg_path).ok
    assert cli(["audit", str(rel), str(cfg_path)]) == 0, capsys.readouterr().out
    out = capsys.readouterr().out
    assert "OK (4/4 rows)" in out and "episode 1" in out


def test_a_deleted_release_is_rebuilt(finished, tmp_path, capsys):
    """Defect 1: the plan said the release folder was missing, the runner found the cached
    record, skipped the unit and printed the path of a release that did not exist."""
    cfg_path = copy_finished(finished, tmp_path)
    rel = release_dir(cfg_path)
    before = {p.name: p.read_bytes() for p in rel.rglob("*") if p.is_file()}
    shutil.rmtree(rel)
    assert "release folder" in build_plan(load_run_config(cfg_path)).describe()
    assert cli(["run", str(cfg_path), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "release: 1 ran" in out and "geometry: 0 ran, 2 cached" in out, out
    assert {p.name: p.read_bytes() for p in rel.rglob("*") if p.is_file()} == before
    assert verify_release(rel, config=cfg_path).ok


def test_masks_rerun_with_identical_bytes_reruns_no_teacher(finished, tmp_path):
    """A masks parameter that changes only the QA figures re-runs masks; the teachers and
    pool key on the content of masks.npz, which is byte-identical, so they stay cached."""
    cfg_path = copy_finished(finished, tmp_path)
    raw = yaml.safe_load(cfg_path.read_text())
    raw["stages"]["masks"]["near_full_fraction"] = 0.5
    cfg_path.write_text(yaml.safe_dump(raw))
    plan = build_plan(load_run_config(cfg_path), until="pool")
    st = statuses(plan)
    assert st["masks"] == {"run": 2} and st["geometry"] == {"run": 2} and all(u.pending for u in plan.units["geometry"])
    report = run_plan(plan, progress=False)
    assert report.ok, report.describe()
    assert ran(report) == {"masks": 2}, ran(report)
    assert report.cached["geometry"] == 2 and report.cached["motion"] == 2 and report.cached["pool"] == 2
    assert all(c == {"cached": 2} for c in statuses(build_plan(load_run_config(cfg_path), until="pool")).values())


def _edited(monkeypatch, module: str, edit) -> None:
    """Plan as if ``module``'s source were ``edit(source)``: the code digests read the copy."""
    src = codehash._module_file(module)
    copy = Path(os.environ.get("TMPDIR", "/tmp")) / f"edited-{os.getpid()}-{module}.py"
    copy.write_text(edit(src.read_text()))
    real = codehash._module_file
    monkeypatch.setattr(codehash, "_module_file", lambda m: copy if m == module else real(m))
    codehash.code_digest.cache_clear()
    codehash.module_closure.cache_clear()
    codehash._module_code_digest.cache_clear()


@pytest.fixture()
def fresh_code_digests():
    yield
    codehash.code_digest.cache_clear()
    codehash.module_closure.cache_clear()
    codehash._module_code_digest.cache_clear()


@pytest.mark.parametrize("module", ["focal_prep.annotators.manual", "focal_prep.annotators.review"])
def test_editing_the_annotator_replans_annotate_and_pool_only(finished, tmp_path, monkeypatch, fresh_code_digests, module):
    cfg_path = copy_finished(finished, tmp_path)
    _edited(monkeypatch, module, lambda s: s + "\n\ndef _added_helper():\n    return 1\n")
    st = statuses(build_plan(load_run_config(cfg_path)))
    assert st["annotate"] == {"run": 2} and st["pool"] == {"run": 2}
    assert all(st[s] == {"cached": 2} for s in ("ingest", "masks", "geometry", "motion")), st


def test_a_comment_in_the_annotators_base_replans_nothing_and_code_there_no_teacher(finished, tmp_path, monkeypatch, fresh_code_digests):
    cfg_path = copy_finished(finished, tmp_path)
    _edited(monkeypatch, "focal_prep.annotators.base", lambda s: s.replace('"""', '"""Reworded. ', 1) + "\n# a comment\n")
    assert all(c == {"cached": 2} or c == {"cached": 1} for c in statuses(build_plan(load_run_config(cfg_path))).values())
    _edited(monkeypatch, "focal_prep.annotators.base", lambda s: s + "\n\nX_ADDED = 1\n")
    st = statuses(build_plan(load_run_config(cfg_path)))
    assert st["geometry"] == {"cached": 2} and st["motion"] == {"cached": 2} and st["masks"] == {"cached": 2}
    assert st["annotate"] == {"run": 2}


def test_each_annotator_module_is_in_the_annotate_fingerprint_and_in_no_teacher_s(demo_copy, fresh_code_digests):
    from focal_prep.stages.annotate import AnnotateStage
    from focal_prep.stages.geometry import GeometryStage
    from focal_prep.stages.masks import MasksStage
    from focal_prep.stages.motion import MotionStage

    cfg = load_run_config(demo_copy())
    closure = lambda stage, c: {m for x in stage.code_modules(c) for m in codehash.module_closure(x)}  # noqa: E731
    from focal_prep.config import GripperEventsAnnotatorParams, VLMAnnotatorParams

    vlm = cfg.model_copy(update={"stages": cfg.stages.model_copy(update={"annotate": VLMAnnotatorParams(model="m", base_url="http://127.0.0.1:1/v1", views=["image"])})})
    grip = cfg.model_copy(update={"stages": cfg.stages.model_copy(update={"annotate": GripperEventsAnnotatorParams()})})
    assert "focal_prep.annotators.manual" in closure(AnnotateStage(), cfg)
    assert "focal_prep.annotators.gripper_events" in closure(AnnotateStage(), grip)
    assert {"focal_prep.annotators.vlm", "focal_prep.annotators.contact_sheet"} <= closure(AnnotateStage(), vlm)
    for stage in (MasksStage(), GeometryStage(), MotionStage()):
        assert not [m for m in closure(stage, cfg) if m.startswith("focal_prep.annotators")], type(stage).__name__


def test_an_unrelated_library_replans_nothing_and_a_teacher_s_replans_only_it(finished, tmp_path, monkeypatch):
    from focal_prep.engine import planner

    cfg_path = copy_finished(finished, tmp_path)
    real = planner.library_versions

    def bumped(names, bump):
        return {n: ("99.0" if n == bump else v) for n, v in real(names).items()}

    monkeypatch.setattr(planner, "library_versions", lambda names: bumped(names, "mujoco"))
    assert all(set(c) <= {"cached"} for c in statuses(build_plan(load_run_config(cfg_path))).values())
    monkeypatch.setattr(planner, "library_versions", lambda names: bumped(names, "cv2"))  # the reference teachers' OpenCV
    st = statuses(build_plan(load_run_config(cfg_path)))
    assert st["geometry"] == {"run": 2} and st["motion"] == {"run": 2} and st["masks"] == {"cached": 2} and st["annotate"] == {"cached": 2}


def test_a_teacher_s_identity_holds_the_precision_it_runs_at(monkeypatch):
    from focal_prep.engine import devices
    from focal_prep.release.audit import teacher_rtol
    from focal_prep.teachers.base import check_precision

    plan = devices.planned_precision
    assert plan("auto", "auto", 1, "f") == {"device": "cpu", "dtype": "fp32"} or devices.local_gpus()
    for cap, want in (((9, 0), "bf16"), ((8, 0), "bf16"), ((7, 0), "fp16")):
        with devices.using(devices.Devices(lambda cap=cap: [devices.GpuClass(cap, "gpu")], "a test cluster")):
            assert plan("auto", "auto", 1, "f") == {"device": "cuda", "dtype": want}
            assert plan("auto", "cpu", 1, "f") == {"device": "cpu", "dtype": "fp32"}  # device: cpu
            assert plan("auto", "auto", 0, "f") == {"device": "cpu", "dtype": "fp32"}  # asks for no GPU
    with devices.using(devices.Devices(lambda: [devices.GpuClass((7, 0), "V100"), devices.GpuClass((9, 0), "H100")], "a mixed cluster")):
        with pytest.raises(ConfigError, match="stages.geometry.teacher: dtype 'auto' would be bf16"):
            plan("auto", "auto", 1, "stages.geometry.teacher")
        assert plan("fp16", "auto", 1, "f")["dtype"] == "fp16"
    with devices.using(devices.Devices(lambda: [], "this machine")):
        with pytest.raises(ConfigError, match="device 'cuda'"):
            plan("auto", "cuda", 1, "f")

    class FP32Teacher:
        precision, device = "fp32", "cpu"

        def identity(self):
            return {}

    with pytest.raises(ConfigError, match="planned to run at bf16 on cuda, but this worker runs it at fp32"):
        check_precision(FP32Teacher(), {"resolved_precision": {"device": "cuda", "dtype": "bf16"}}, "stages.geometry.teacher")
    assert teacher_rtol({"resolved_precision": {"dtype": "bf16"}}, FP32Teacher()) == 2e-2
    assert teacher_rtol({"resolved_precision": {"dtype": "fp32"}}, FP32Teacher()) == 1e-5


# ----------------------------------------------------------------------------- leases


def _foreign_claim(store: UnitStore, key: str, *, ttl: float, age: float, host: str = "other-head-node") -> Path:
    """A claim on ``key`` by a run on another host whose heartbeat stopped ``age`` s ago."""
    h = Holder("20260101T000000-deadbeef", host, "boot-of-another-machine", 4242, 1, ttl, time.time() - age - 10)
    lease = store.root / ".leases" / f"{h.run_id}.json"
    lease.parent.mkdir(parents=True, exist_ok=True)
    lease.write_text(json.dumps(h.to_json()))
    os.utime(lease, (time.time() - age, time.time() - age))
    claim = store.claim_path(key)
    claim.parent.mkdir(parents=True, exist_ok=True)
    claim.write_text(json.dumps(h.to_json()))
    return claim


def test_a_foreign_host_s_claim_waits_while_renewed_and_is_taken_over_once_expired(demo_copy):
    """Defect 2: a claim from another host (a new head node after a cluster loss) made every
    later run wait forever; its lease now expires."""
    cfg = load_run_config(demo_copy())
    store = UnitStore(cfg.path(cfg.output_root))
    _foreign_claim(store, "ep_000000", ttl=600, age=1)
    st = store.claim_state("ep_000000")
    assert st.alive and "other-head-node" in st.why
    me = Holder.me("20260101T000001-00000001", 60)
    assert store.claim("ep_000000", me) is not None  # live: not ours
    _foreign_claim(store, "ep_000000", ttl=30, age=120)
    st = store.claim_state("ep_000000")
    assert not st.alive and "expired" in st.why
    report = run_plan(build_plan(cfg, until="ingest"), progress=False, wait_poll_s=0.05)
    assert report.ok and ran(report) == {"ingest": 2}
    assert not list(store.root.glob(".claims/ep_*"))


def test_an_empty_or_truncated_claim_is_named_and_taken_over_after_the_ttl(demo_copy):
    cfg = load_run_config(demo_copy())
    store = UnitStore(cfg.path(cfg.output_root))
    claim = store.claim_path("ep_000001")
    claim.parent.mkdir(parents=True, exist_ok=True)
    claim.write_text('{"run_id": "2026')  # truncated
    st = store.claim_state("ep_000001")
    assert st.alive and "damaged or empty claim file" in st.why and str(claim) in st.describe()
    old = time.time() - 3600
    os.utime(claim, (old, old))
    assert not store.claim_state("ep_000001").alive
    claim.write_text("")
    os.utime(claim, (old, old))
    report = run_plan(build_plan(cfg, until="ingest"), progress=False, wait_poll_s=0.05)
    assert report.ok and ran(report) == {"ingest": 2}


def test_a_same_host_lease_dies_with_its_process_or_a_reboot(tmp_path):
    store = UnitStore(tmp_path)
    gone = Holder("20260101T000000-0000dead", socket.gethostname(), boot_id(), 2**22 + 12345, None, 600, time.time())
    for h, alive in ((gone, False), (Holder.me("20260101T000000-000a11fe", 600), True),
                     (Holder("20260101T000000-00b007ed", socket.gethostname(), "an-older-boot", os.getpid(), process_start(os.getpid()), 600, time.time()), False),
                     (Holder("20260101T000000-00000ce5", socket.gethostname(), boot_id(), os.getpid(), 1, 600, time.time()), False)):  # pid reused
        p = store.root / ".leases" / f"{h.run_id}.json"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(h.to_json()))
        (store.root / ".claims").mkdir(exist_ok=True)
        store.claim_path("ep_000000").write_text(json.dumps(h.to_json()))
        assert store.claim_state("ep_000000").alive is alive, (h, store.claim_state("ep_000000").why)


def test_temporaries_of_a_live_run_on_another_host_are_kept(tmp_path):
    """tmp_owner_alive checked a pid with no host: a run on host A could delete a live
    writer's temporary on host B. Temporaries now name their run's lease."""
    store = UnitStore(tmp_path)
    live = Holder("20260101T000000-0000beef", "host-b", "boot-b", 7, 1, 600, time.time())
    dead = Holder("20260101T000000-0000dead", "host-b", "boot-b", 8, 1, 30, time.time())
    for h, age in ((live, 0), (dead, 3600)):
        p = store.root / ".leases" / f"{h.run_id}.json"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(h.to_json()))
        os.utime(p, (time.time() - age,) * 2)
    unit = store.unit_parent("geometry", "ep_000000")
    keep = unit / f".tmp-abc-r{live.run_id}-p{os.getpid()}-x1"
    drop = unit / f".tmp-abc-r{dead.run_id}-p{os.getpid()}-x2"
    for d in (keep, drop):
        d.mkdir(parents=True)
    assert store.clean_temporaries("geometry") == 1
    assert keep.exists() and not drop.exists()


def test_status_shows_leases_and_unlock_breaks_them(demo_copy, capsys):
    cfg_path = demo_copy()
    cfg = load_run_config(cfg_path)
    store = UnitStore(cfg.path(cfg.output_root))
    _foreign_claim(store, "ep_000000", ttl=600, age=1)
    assert cli(["status", str(cfg_path)]) == 0
    out = capsys.readouterr().out
    assert "lease 20260101T000000-deadbeef" in out and "ALIVE" in out and "1 claim(s)" in out
    assert cli(["unlock", str(cfg_path), "--run", "20260101T000000-deadbeef"]) == 2  # alive: refused
    assert "held by a live run" in capsys.readouterr().err
    assert cli(["unlock", str(cfg_path), "--run", "20260101T000000-deadbeef", "--force"]) == 0
    assert "broke claim ep_000000" in capsys.readouterr().out
    assert store.claims() == [] and store.leases() == []


def test_a_run_s_lease_is_renewed_while_it_lives_and_removed_after(tmp_path):
    lease = RunLease(tmp_path, ttl_s=0.4)
    with lease:
        first = lease.path.stat().st_mtime
        time.sleep(0.5)
        assert lease.path.stat().st_mtime > first  # the heartbeat touched it
    assert not lease.path.exists()


# ----------------------------------------------------------------------------- failure classes


def test_failure_kinds_are_decided_by_type():
    import errno

    class OutOfMemoryError(RuntimeError):  # torch.cuda.OutOfMemoryError's name, without torch
        pass

    assert failure_kind(DataError("x", episode=1)) == "data"
    assert failure_kind(ConfigError("x")) == "config"
    assert failure_kind(TransientError("503")) == "transient"
    assert failure_kind(OutOfMemoryError("CUDA out of memory")) == "transient"
    assert failure_kind(MemoryError()) == "transient"
    assert failure_kind(ConnectionRefusedError()) == "transient"
    assert failure_kind(OSError(errno.ESTALE, "stale file handle")) == "transient"
    assert failure_kind(OSError(errno.ENOENT, "no such file")) == "bug"
    assert failure_kind(ValueError("x")) == "bug"


@pytest.fixture(scope="module")
def demo4_src(tmp_path_factory) -> Path:
    from focal_prep.demo import synthetic

    return synthetic.make_synthetic_demo(tmp_path_factory.mktemp("demo4") / "demo", episodes_per_task=2, size=32, seed=5)


def test_one_dead_worker_of_four_retries_exactly_its_unit(demo4_src, tmp_path):
    """Defect 4: one worker's os._exit failed all four units in flight ('worker died (tried 2
    times)'). The executor now owns its workers and knows which unit each one holds."""
    cfg = load_run_config(copy_demo(demo4_src, tmp_path / "d"))
    plan = _swap(build_plan(cfg, until="ingest"), {"ingest": "tests.contract_stages:FourInFlightOneDies"})
    assert len(plan.units["ingest"]) == 4
    report = run_plan(plan, LocalProcessExecutor(4), progress=False, retry_backoff_s=0.1)
    assert report.ok, report.describe()
    markers = cfg.path(cfg.output_root) / "markers"
    attempts = {e: len((markers / f"ingest-{e}-attempts").read_text().splitlines()) for e in range(4)}
    assert attempts == {0: 1, 1: 2, 2: 1, 3: 1}, attempts
    assert report.retried == {"ingest": 1}
    pids = {e: (markers / f"ingest-{e}-attempts").read_text().split() for e in range(4)}
    assert len({pids[e][0] for e in (0, 2, 3)}) == 3  # three workers untouched, each ran its unit once


def test_a_transient_failure_is_retried_and_never_cached_or_excluded(demo_copy, demo_src, tmp_path):
    cfg = load_run_config(demo_copy(on_bad_episode="exclude"))
    report = run_plan(_swap(build_plan(cfg, until="ingest"), {"ingest": "tests.contract_stages:TransientOnce"}), progress=False, retry_backoff_s=0.01)
    assert report.ok and report.retried == {"ingest": 2} and not report.excluded
    cfg2 = load_run_config(copy_demo(demo_src, tmp_path / "always", on_bad_episode="exclude"))
    report = run_plan(_swap(build_plan(cfg2, until="ingest"), {"ingest": "tests.contract_stages:AlwaysTransient"}), progress=False, retry_backoff_s=0.01, max_retries=2)
    assert not report.ok and not report.excluded
    assert [f.error_kind for f in report.failures] == ["transient", "transient"]
    assert "gave up after 3 attempts" in report.failures[0].message
    assert statuses(build_plan(cfg2, until="ingest"))["ingest"] == {"run": 2}  # nothing cached


def test_a_bug_is_reported_once_with_its_traceback_behind_debug(demo_copy):
    cfg = load_run_config(demo_copy())
    report = run_plan(_swap(build_plan(cfg, until="ingest"), {"ingest": "tests.contract_stages:Buggy"}), progress=False, retry_backoff_s=0.01)
    assert [f.error_kind for f in report.failures] == ["bug", "bug"] and report.retried == {}
    assert "IndexError" in report.describe() and "Traceback" not in report.describe() and "--debug" in report.describe()
    assert "Traceback" in report.describe(debug=True) or "line" in report.describe(debug=True)


def test_motion_of_an_episode_shorter_than_the_horizon_is_all_invalid_not_a_crash(demo_copy):
    cfg = load_run_config(demo_copy(horizon=500, clip_frames=10))
    report = run_plan(build_plan(cfg, until="pool"), progress=False)
    assert report.ok, report.describe()
    for d in (cfg.path(cfg.output_root) / "cache" / "pool").glob("ep_*/*"):
        with np.load(d / "motion.npz") as z:
            assert not z["valid|full"].any()


# ----------------------------------------------------------------------------- smaller defects


def test_a_config_without_a_release_is_refused_at_plan_time(demo_copy, capsys):
    cfg_path = demo_copy()
    raw = yaml.safe_load(cfg_path.read_text())
    del raw["stages"]["release"]
    cfg_path.write_text(yaml.safe_dump(raw))
    assert cli(["run", str(cfg_path)]) == 2
    assert "stages.release: no release configured" in capsys.readouterr().err
    assert not list((cfg_path.parent / "out" / "cache").glob("*/ep_*"))
    assert cli(["run", str(cfg_path), "--until", "ingest", "--quiet"]) == 0


def test_a_damaged_record_is_a_named_error(demo_copy, capsys):
    cfg_path = demo_copy()
    cfg = load_run_config(cfg_path)
    assert run_plan(build_plan(cfg, until="ingest"), progress=False).ok
    rec = next((cfg.path(cfg.output_root) / "cache" / "ingest").glob("ep_000000/*/record.json"))
    rec.write_text('{"stage": "ingest", "fing')
    assert cli(["run", str(cfg_path), "--until", "ingest"]) == 2
    err = capsys.readouterr().err
    assert str(rec) in err and "damaged unit record" in err and "Traceback" not in err


def test_a_unit_another_run_finished_while_we_claimed_is_not_computed_again(demo_copy, monkeypatch):
    cfg = load_run_config(demo_copy())
    plan = build_plan(cfg, until="ingest")
    real = UnitStore.claim
    state = {"done": False}

    def claim_after_the_other_run(self, key, me):
        if not state["done"]:
            state["done"] = True
            assert run_plan(build_plan(cfg, until="ingest"), progress=False).ok  # the other run, to the end
        return real(self, key, me)

    monkeypatch.setattr(UnitStore, "claim", claim_after_the_other_run)
    report = run_plan(plan, progress=False)
    assert report.ok and report.results == [] and report.cached["ingest"] == 2


def test_commit_never_moves_a_committed_unit_aside(tmp_path):
    from focal_prep.atomic import commit_dir

    final = tmp_path / "unit"
    final.mkdir()
    (final / "record.json").write_text("first")
    tmp = tmp_path / ".tmp-unit"
    tmp.mkdir()
    (tmp / "record.json").write_text("second")
    assert commit_dir(tmp, final) is False
    assert (final / "record.json").read_text() == "first" and not tmp.exists()
    tmp.mkdir()
    (tmp / "record.json").write_text("forced")
    assert commit_dir(tmp, final, replace=True) is True and (final / "record.json").read_text() == "forced"


def test_atom_sums_accumulate_in_float64():
    from focal_prep.math.pooling import atom_sums

    rng = np.random.default_rng(0)
    P, D = 2025, 64
    base = rng.normal(size=(P, D)).astype(np.float32) * 1e3
    feats = np.concatenate([base, -base + rng.normal(size=(P, D)).astype(np.float32)])  # large values that cancel
    w = np.ones((1, 2 * P), np.float32)
    exact = feats.astype(np.float64).sum(axis=0)
    got = atom_sums(feats, w)[0]
    f32 = np.matmul(w, feats)[0].astype(np.float64)
    rel = lambda a: float(np.abs(a - exact).max() / np.abs(exact).max())  # noqa: E731
    assert rel(got) < 1e-9 < rel(f32)
    torch = pytest.importorskip("torch")
    assert rel(atom_sums(torch.from_numpy(feats), w)[0]) < 1e-9


def test_a_sidecar_with_garbage_inside_is_a_named_error(demo_copy, capsys):
    cfg_path = demo_copy()
    cfg = load_run_config(cfg_path)
    f = cfg.path(cfg.stages.masks.sidecar) / "episode_000000.npz"
    data = bytearray(f.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = b"\xff" * 64  # inside a member: the zip's directory still reads
    f.write_bytes(bytes(data))
    code = cli(["run", str(cfg_path), "--until", "masks"])
    out = capsys.readouterr()
    assert code in (1, 2) and "Traceback" not in out.out + out.err
    assert "episode_000000.npz" in out.out + out.err


def test_clip_frames_beyond_the_horizon_is_refused(demo_copy, capsys):
    cfg_path = demo_copy(horizon=5, clip_frames=10)
    assert cli(["run", str(cfg_path), "--dry-run"]) == 2
    assert "clip_frames (10) is more than horizon (5)" in capsys.readouterr().err


# ----------------------------------------------------------------------------- the README's table


def test_the_readme_s_invalidation_table_is_true(finished, tmp_path, monkeypatch, fresh_code_digests):
    """Rows of README's 'What invalidates what' table, done to a finished run: the stages that
    then really run (up to stats; the release runs when anything before it ran, or its own
    inputs changed) are exactly the ones the row names."""
    import re

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    rows: dict[str, set[str]] = {}
    for line in readme[readme.index("What invalidates what"):].splitlines()[1:]:
        line = line.strip()
        if not line.startswith("|"):
            if rows:
                break
            continue
        cells = [c.strip() for c in line.strip("|").split("|")]
        if set(cells[0]) <= set("-: ") or cells[0] == "change":
            continue
        rows[cells[0]] = set(re.findall(r"`(ingest|annotate|masks|geometry|motion|pool|stats|release)`", cells[1]))
    assert len(rows) >= 8, rows
    changes = {
        "one episode's entry in the manual annotation file": lambda d: _bump_start(d / "ground_truth.json"),
        "a teacher parameter": lambda d: _set(d / "run.yaml", ["stages", "motion", "teacher", "flow_size"], 105),
        "a mask source parameter that changes no mask": lambda d: _set(d / "run.yaml", ["stages", "masks", "near_full_fraction"], 0.5),
        "`audit.rows`": lambda d: _set(d / "run.yaml", ["stages", "geometry", "audit", "rows"], [[0, 1]]),
        "a library no configured backend declares (mujoco with `sim` masks)": lambda d: monkeypatch.setattr(
            "focal_prep.engine.planner.library_versions", _bumped("mujoco")),
    }
    for n, (change, apply) in enumerate(changes.items()):
        assert change in rows, f"README row {change!r} missing: {sorted(rows)}"
        cfg_path = copy_finished(finished, tmp_path / f"row{n}")
        apply(cfg_path.parent)
        cfg = load_run_config(cfg_path)
        release = build_plan(cfg).units["release"][0]
        report = run_plan(build_plan(cfg, until="stats"), progress=False)
        monkeypatch.undo()
        assert report.ok, (change, report.describe())
        got = set(ran(report))
        if got or (release.status == "run" and not release.pending):
            got.add("release")
        assert got == rows[change], (change, got, rows[change])


def _bump_start(gt: Path) -> None:
    d = json.loads(gt.read_text())
    d["episodes"]["0"][1]["start"] += 2
    gt.write_text(json.dumps(d))


def _set(cfg_path: Path, keys: list[str], value) -> None:
    raw = yaml.safe_load(cfg_path.read_text())
    node = raw
    for k in keys[:-1]:
        node = node.setdefault(k, {})
    node[keys[-1]] = value
    cfg_path.write_text(yaml.safe_dump(raw))


def _bumped(name: str):
    from focal_prep.engine.codehash import library_versions as real

    return lambda names: {n: ("99.0" if n == name else v) for n, v in real(names).items()}


@pytest.mark.parametrize("executor", ["serial", "local"])
def test_an_io_bound_backend_runs_several_units_at_once_in_one_worker(demo_copy, executor):
    """A backend that declares ``concurrency`` (a VLM server's client) has that many units
    running at once in one worker process, on threads."""
    from focal_prep.engine.stage import Resources

    cfg = load_run_config(demo_copy())
    plan = _swap(build_plan(cfg, until="ingest"), {"ingest": "tests.contract_stages:BarrierIngest"})
    plan.specs = [s.model_copy(update={"resources": Resources(concurrency=2)}) if s.name == "ingest" else s for s in plan.specs]
    report = run_plan(plan, SerialExecutor() if executor == "serial" else LocalProcessExecutor(1), progress=False)
    assert report.ok, report.describe()
    assert [r.summary["saw"] for r in report.results] == [True, True]
    assert len({r.summary["pid"] for r in report.results}) == 1 and len({r.summary["thread"] for r in report.results}) == 2
