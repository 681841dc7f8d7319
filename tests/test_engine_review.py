"""A second reader's findings in the engine change of issue 24: each test failed on the
lead's commit 96c4a92 and passes with the fix beside it."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from focal_prep.config import load_run_config
from focal_prep.engine import build_plan, run_plan
from focal_prep.engine.executors import LocalProcessExecutor
from focal_prep.engine.lease import Holder, boot_id
from focal_prep.engine.store import UnitStore


@pytest.fixture(scope="module")
def finished(demo_release) -> Path:
    """The session's full run of the synthetic demo (copied before anything is changed)."""
    return demo_release[0].parent


def copy_finished(finished: Path, tmp_path: Path, **top) -> Path:
    dst = tmp_path / "demo"
    shutil.copytree(finished, dst, symlinks=True)
    cfg_path = dst / "run.yaml"
    raw = yaml.safe_load(cfg_path.read_text())
    raw.update(top)
    cfg_path.write_text(yaml.safe_dump(raw))
    return cfg_path


def _edit_sidecar(cfg_path: Path, episode: int, edit) -> None:
    cfg = load_run_config(cfg_path)
    f = cfg.path(cfg.stages.masks.sidecar) / f"episode_{episode:06d}.npz"
    with np.load(f) as z:
        arrays = {k: edit(z[k]) for k in z.files}
    np.savez_compressed(f, **arrays)


# ----------------------------------------------------------------------------- exclusions and dataset units


def test_an_episode_excluded_at_masks_leaves_stats_cached_on_the_next_run(finished, tmp_path):
    """An episode excluded at masks: its pool unit learnt it through geometry's exclusion and
    was given the reason 'excluded upstream: excluded upstream: ...', which the stats unit's
    fingerprint hashed; the next plan says 'excluded upstream: ...' once, so stats (and a
    release) planned to run again after every run with an exclusion."""
    cfg_path = copy_finished(finished, tmp_path, on_bad_episode="exclude")
    _edit_sidecar(cfg_path, 1, lambda a: a[:10])  # 10 frames of 38: masks finds bad input
    plan = build_plan(load_run_config(cfg_path), until="stats")
    report = run_plan(plan, progress=False)
    assert report.ok and sorted(report.excluded) == [1] and "sidecar has 10 frames" in report.excluded[1], report.describe()
    again = build_plan(load_run_config(cfg_path), until="stats")
    assert again.counts("stats") == {"cached": 1}, again.describe()
    assert plan.unit("pool", 1).reason == again.unit("pool", 1).reason == f"excluded upstream: {report.excluded[1]}"


def test_an_exclusion_after_a_later_stage_finished_leaves_the_release_cached(finished, tmp_path):
    """Episode 1's geometry is excluded after its motion unit (which does not read geometry)
    has finished: the release's fingerprint read that motion unit's output, while the next
    plan counts it excluded upstream (every later stage of an excluded episode is): the
    release planned to run again, and the release folder of that version exists."""
    cfg_path = copy_finished(finished, tmp_path, on_bad_episode="exclude")
    raw = yaml.safe_load(cfg_path.read_text())
    raw["stages"]["release"]["version"] = "2"
    cfg_path.write_text(yaml.safe_dump(raw))

    def blank_first_frame(a):
        a = a.copy()
        a[0] = 0
        return a

    _edit_sidecar(cfg_path, 1, blank_first_frame)  # episode 1's masks change: its teachers run again
    cfg = load_run_config(cfg_path)
    out = cfg.path(cfg.output_root)
    (out / "motion-records-before").write_text(str(len(list((out / "cache/motion/ep_000001").glob("*/record.json")))))
    plan = build_plan(cfg)
    plan.specs = [s.model_copy(update={"impl": "tests.engine_review_stages:GeometryExcludedAfterMotion"}) if s.name == "geometry" else s for s in plan.specs]
    report = run_plan(plan, LocalProcessExecutor(2), progress=False)
    assert report.ok, report.describe()
    assert sorted(report.excluded) == [1] and {r.stage for r in report.results if r.status == "ok"} >= {"motion", "release"}
    again = build_plan(load_run_config(cfg_path))
    assert again.counts("stats") == {"cached": 1} and again.counts("release") == {"cached": 1}, again.describe()


# ----------------------------------------------------------------------------- the local workers


def _dead(pid: int) -> bool:
    """Dead as its parent (this process) sees it: waitable, not yet reaped (WNOWAIT leaves it
    to the executor). /proc's "Z" is not enough: a killed multi-threaded process shows its
    leader as a zombie while its other threads still exit, and waitpid does not return it yet."""
    try:
        return os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None
    except ChildProcessError:
        return True  # already reaped


def test_a_worker_that_died_while_idle_charges_no_unit_a_retry(demo_copy):
    """A worker killed while it held no unit (the OOM killer picks the idle worker that keeps
    a large model) was handed the next unit, which then failed as 'worker died' and used one
    of its retries."""
    from focal_prep.engine.runner import RunReport, _task

    cfg = load_run_config(demo_copy())
    plan = build_plan(cfg, until="ingest")
    spec = plan.spec("ingest").model_copy(update={"impl": "tests.review_stages:NoopIngest"})  # a unit that does nothing
    units = plan.units["ingest"]

    def task(u):
        return _task(plan, spec, u, plan.store.unit_dir("ingest", u.unit, u.fingerprint), plan.episode_info, {"ingest": {}}, RunReport(), "")

    def result():
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline:
            got = ex.poll(1.0)
            if got:
                return got
        raise AssertionError("no result")

    ex = LocalProcessExecutor(1)
    ex.start([spec], {"ingest": 2})
    try:
        ex.submit(task(units[0]))
        (first,) = result()
        assert first.status == "ok", first.message
        os.kill(first.worker["pid"], signal.SIGKILL)
        deadline = time.monotonic() + 600
        while not _dead(first.worker["pid"]) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert ex.free_slots(spec) == 1
        ex.submit(task(units[1]))
        (second,) = result()
        assert second.status == "ok", second.message
        assert second.worker["pid"] != first.worker["pid"]
    finally:
        ex.abort()


# ----------------------------------------------------------------------------- leases


def _pid_namespace() -> str:
    return os.readlink("/proc/self/ns/pid")


def _a_pid_that_does_not_run_here() -> int:
    pid = 2**22 - 7
    while True:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return pid
        except PermissionError:
            pass
        pid -= 1


@pytest.mark.skipif(not Path("/proc/self/ns/pid").exists(), reason="no pid namespaces here (not Linux)")
def test_a_live_run_in_another_container_on_this_host_keeps_its_claims(tmp_path):
    """Two containers on one machine with host networking (usual for NCCL on GPU nodes)
    share the host name and the boot id but not the process ids: a run in the other one was
    judged by a pid that does not exist here, found dead while its heartbeat renewed its
    lease, and its claims were broken, its temporaries removed and its lease deleted."""
    store = UnitStore(tmp_path)
    other = {"run_id": "20260101T000000-0c0a7a17", "host": socket.gethostname(), "boot_id": boot_id(), "pid": _a_pid_that_does_not_run_here(),
             "start": 1, "ttl_s": 600.0, "since": time.time(), "command": "focal-prep run", "pid_namespace": "pid:[1]"}
    assert other["pid_namespace"] != _pid_namespace()
    lease = store.root / ".leases" / f"{other['run_id']}.json"
    lease.parent.mkdir(parents=True)
    lease.write_text(json.dumps(other))  # renewed just now
    claim = store.claim_path("ep_000000")
    claim.parent.mkdir(parents=True)
    claim.write_text(json.dumps(other))
    tmp = store.unit_parent("geometry", "ep_000000") / f".tmp-abc-r{other['run_id']}-p{other['pid']}-x1"
    tmp.mkdir(parents=True)

    st = store.claim_state("ep_000000")
    assert st.alive, st.why
    assert store.claim("ep_000000", Holder.me("20260101T000001-00000001", 60)) is not None  # not taken over
    assert store.clean_temporaries("geometry") == 0 and tmp.exists()
    assert store.clean_dead_leases() == 0 and lease.exists()
    old = time.time() - 3600  # its heartbeat stopped an hour ago: expired, taken over
    os.utime(lease, (old, old))
    assert not store.claim_state("ep_000000").alive
    # a lease of this run's own pid namespace is still judged by its process; so is one
    # written before the namespace was kept, whose dead claim is taken over
    me = Holder.me("20260101T000001-00000001", 60)
    for gone in (dict(other, run_id="20260101T000000-00000de1", pid_namespace=_pid_namespace()),
                 {k: v for k, v in other.items() if k != "pid_namespace"} | {"run_id": "20260101T000000-00000de2"}):
        (store.root / ".leases" / f"{gone['run_id']}.json").write_text(json.dumps(gone))
        claim.write_text(json.dumps(gone))
        assert not store.claim_state("ep_000000").alive
        assert store.claim("ep_000000", me) is None and store.claim_state("ep_000000").holder == me
        store.release_claim("ep_000000", me)


# ----------------------------------------------------------------------------- fingerprints


def test_video_backend_auto_keys_the_decoding_stages_on_the_decoder_it_resolves_to(demo_copy, monkeypatch):
    """Under ``video_backend: auto`` frames decode with torchcodec when it loads (a system
    FFmpeg is installed) and PyAV otherwise. Ingest's parameters record which; its
    fingerprint used to chain into the teachers', but they now key on ingest's output, which
    is the same either way: a decoder switch re-ran ingest and left every teacher's result,
    computed from the other decoder's pixels, cached."""
    from focal_prep.sources import decode

    cfg = load_run_config(demo_copy(**{"dataset.video_backend": "auto"}))
    base = {}
    for loads in (False, True):
        monkeypatch.setattr(decode, "torchcodec_available", lambda loads=loads: loads)
        plan = build_plan(cfg)
        base[loads] = {s: plan.base[s][1] for s in plan.selected}
    changed = {s for s in base[False] if base[False][s] != base[True][s]}
    assert {"ingest", "geometry", "motion"} <= changed, changed
    assert not changed & {"annotate", "masks", "pool", "stats", "release"}, changed  # they decode no frame (manual annotator, sim masks)
