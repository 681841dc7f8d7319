"""The engine under concurrency and kills, and the release paths that matter at scale
(issue 11): two runs on one output root, Ctrl-C, SIGKILL mid-stage and mid-release, several
shards per family, an excluded episode through release and verify, --force, v2.0 input."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from focal_prep.config import load_run_config
from focal_prep.engine import build_plan, run_plan
from focal_prep.release.verify import verify_release

ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(Path(__file__).resolve().parents[1])}


def cli(*args, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "focal_prep.cli", *map(str, args)], env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)


def tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def with_root(cfg_path: Path, name: str, **extra) -> Path:
    raw = yaml.safe_load(cfg_path.read_text())
    raw["output_root"] = name
    raw.update(extra)
    p = cfg_path.with_name(f"{name}.yaml")
    p.write_text(yaml.safe_dump(raw))
    return p


def clean_release(cfg_path: Path) -> dict[str, bytes]:
    """The release files of a clean, uninterrupted run of the same config in a fresh copy."""
    import shutil

    dst = cfg_path.parent.with_name(cfg_path.parent.name + "-clean")
    shutil.copytree(cfg_path.parent, dst, ignore=shutil.ignore_patterns("out", "clean*"))
    cfg = load_run_config(dst / cfg_path.name)
    assert run_plan(build_plan(cfg), progress=False).ok
    return tree_bytes(release_dir(dst / cfg_path.name))


def release_dir(cfg_path: Path) -> Path:
    cfg = load_run_config(cfg_path)
    return cfg.path(cfg.output_root) / "releases" / cfg.stages.release.name / cfg.stages.release.version


def test_two_concurrent_runs_do_the_work_once(demo_copy):
    cfg_path = demo_copy()
    a, b = cli("run", cfg_path, "--quiet"), cli("run", cfg_path, "--quiet")
    out_a, out_b = a.communicate(timeout=900)[0], b.communicate(timeout=900)[0]
    assert a.returncode == 0 and b.returncode == 0, out_a + out_b
    ran = {}
    for out in (out_a, out_b):
        for line in out.splitlines():
            parts = line.split()
            if len(parts) >= 4 and parts[1:3] and parts[2] == "ran,":
                ran[parts[0].rstrip(":")] = ran.get(parts[0].rstrip(":"), 0) + int(parts[1])
    assert ran["geometry"] == 2 and ran["motion"] == 2 and ran["release"] == 1, (ran, out_a, out_b)
    assert tree_bytes(release_dir(cfg_path)) == clean_release(cfg_path)
    cache = cfg_path.parent / "out" / "cache"
    assert not list(cache.glob(".claims/*")) and not list(cache.glob(".leases/*"))


def _wait_for(pattern_root: Path, pattern: str, p: subprocess.Popen, timeout: float = 600) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and p.poll() is None and not list(pattern_root.glob(pattern)):
        time.sleep(0.05)
    return bool(list(pattern_root.glob(pattern)))


def test_ctrl_c_stops_a_run_and_a_rerun_finishes_with_the_same_bytes(demo_copy):
    """SIGINT to the process group once a geometry unit is being written. No timing threshold
    (a loaded CI machine): the run must stop with 130, not finish its units (it did once, on
    a loaded machine); benchmarks/ctrl_c.py measures how fast."""
    cfg_path = demo_copy()
    assert run_plan(build_plan(load_run_config(cfg_path), until="masks"), progress=False).ok
    p = cli("run", cfg_path, "--workers", "2", "--quiet", start_new_session=True)
    cache = cfg_path.parent / "out" / "cache"
    assert _wait_for(cache, "geometry/*/.tmp-*", p), "the run never started its geometry units: " + (p.communicate()[0] if p.poll() is not None else "")
    os.killpg(p.pid, signal.SIGINT)  # Ctrl-C goes to the whole foreground process group
    out = p.communicate(timeout=300)[0]
    assert p.returncode == 130 and "interrupted" in out, out
    assert len(list(cache.glob("pool/*/*/record.json"))) < 2, "the run went on after Ctrl-C"
    rerun = cli("run", cfg_path, "--quiet")
    out = rerun.communicate(timeout=900)[0]
    assert rerun.returncode == 0, out
    assert tree_bytes(release_dir(cfg_path)) == clean_release(cfg_path)


def test_ctrl_c_while_workers_start_is_not_lost(demo_copy):
    """SIGINT as soon as the run holds its lease, while it plans and starts its worker
    processes: whenever it lands, the run stops with 130 (workers are born ignoring it)."""
    cfg_path = demo_copy()
    p = cli("run", cfg_path, "--workers", "2", "--quiet", start_new_session=True)
    assert _wait_for(cfg_path.parent / "out" / "cache", ".leases/*.json", p, timeout=300), p.communicate()[0] if p.poll() is not None else "no lease"
    os.killpg(p.pid, signal.SIGINT)
    out = p.communicate(timeout=300)[0]
    assert p.returncode == 130 and "interrupted" in out, out
    assert not list((cfg_path.parent / "out" / "cache").glob(".leases/*")), "the lease outlived its run"


def test_sigkill_mid_stage_then_rerun_gives_the_same_bytes(demo_copy):
    cfg_path = demo_copy()
    p = cli("run", cfg_path, "--quiet")
    tmp_seen = None
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and tmp_seen is None:
        tmp_seen = next(iter((cfg_path.parent / "out" / "cache").glob("geometry/*/.tmp-*")), None)
        time.sleep(0.02)
    assert tmp_seen is not None, "no geometry unit was being written"
    p.kill()
    p.wait()
    rerun = cli("run", cfg_path, "--quiet")
    out = rerun.communicate(timeout=900)[0]
    assert rerun.returncode == 0, out
    cache = cfg_path.parent / "out" / "cache"
    assert not list(cache.rglob(".tmp-*")) and not list(cache.glob(".claims/*"))
    assert tree_bytes(release_dir(cfg_path)) == clean_release(cfg_path)


def test_a_killed_release_write_is_cleaned_and_rewritten(demo_copy):
    cfg_path = demo_copy()
    cfg = load_run_config(cfg_path)
    assert run_plan(build_plan(cfg, until="stats"), progress=False).ok
    rel = release_dir(cfg_path)
    # what a SIGKILLed release write leaves: a temporary folder, a lease and a claim of a dead run
    from focal_prep.engine.lease import Holder, boot_id

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True).stdout.strip()
    h = Holder("20260101T000000-0000dead", os.uname().nodename, boot_id(), int(dead), None, 300, 0)
    leftover = rel.parent / f".tmp-{rel.name}-r{h.run_id}-p{dead}-abc123"
    (leftover / "shards").mkdir(parents=True)
    (leftover / "shards" / "geometry_subtask-00000.npy").write_bytes(b"partial")
    plan = build_plan(cfg)
    lease = plan.store.root / ".leases" / f"{h.run_id}.json"
    lease.parent.mkdir(parents=True, exist_ok=True)
    lease.write_text(json.dumps(h.to_json()))
    claim = plan.store.claim_path("dataset")
    claim.parent.mkdir(parents=True, exist_ok=True)
    claim.write_text(json.dumps(h.to_json()))
    assert run_plan(plan, progress=False).ok
    assert not leftover.exists() and not claim.exists()
    assert verify_release(rel).ok


def test_several_shards_per_family_and_an_excluded_episode_verify(demo_copy):
    cfg_path = demo_copy(**{"stages.release": {"name": "small-shards", "version": "1", "shard_rows": 7}, "on_bad_episode": "exclude"})
    gt = cfg_path.with_name("ground_truth.json")
    d = json.loads(gt.read_text())
    d["episodes"]["1"][1]["start"] = 0  # episode 1 is unusable: excluded, recorded, all-zero rows
    gt.write_text(json.dumps(d))
    cfg = load_run_config(cfg_path)
    report = run_plan(build_plan(cfg), progress=False)
    assert report.ok and list(report.excluded) == [1], report.describe()
    rel = release_dir(cfg_path)
    rep = verify_release(rel, config=cfg_path)
    assert rep.ok, rep.describe()
    man = json.loads((rel / "manifest.json").read_text())
    per_family = {}
    for s in man["shards"]:
        per_family[(s["branch"], s["scope"])] = per_family.get((s["branch"], s["scope"]), 0) + 1
    assert min(per_family.values()) > 1
    assert "1" in man["excluded_episodes"] and "backwards" in man["excluded_episodes"]["1"]
    from focal_prep.release import ReleaseReader

    r = ReleaseReader(rel, scopes=("subtask", "full"), raw=True)
    row = r.get(1, 3)
    assert not row["geometry_valid_full"] and np.all(row["geometry_full"] == 0)
    assert r.get(0, 8)["geometry_valid_full"]  # crosses a shard boundary (7 rows a shard)
    (rel / "notes.txt").write_text("an extra file")
    rep = verify_release(rel)
    assert not rep.ok and any("unlisted: notes.txt" in c.detail for c in rep.failures())


def test_force_recomputes_and_gives_the_same_bytes(demo_copy):
    cfg = load_run_config(demo_copy())
    assert run_plan(build_plan(cfg, until="masks"), progress=False).ok
    before = tree_bytes(cfg.path(cfg.output_root) / "cache" / "masks")
    report = run_plan(build_plan(cfg, stage="masks", force=True), progress=False)
    assert sorted(r.unit for r in report.results if r.stage == "masks") == ["ep_000000", "ep_000001"]
    assert tree_bytes(cfg.path(cfg.output_root) / "cache" / "masks") == before


def test_release_immutability_holds_for_root_too(demo_copy):
    """File modes prove nothing as root: what protects a release is the writer refusing to
    replace it, and verify catching any edit."""
    cfg_path = demo_copy()
    assert run_plan(build_plan(load_run_config(cfg_path)), progress=False).ok
    rel = release_dir(cfg_path)
    before = tree_bytes(rel)
    edited = with_root(cfg_path, "out", horizon=8)  # same output root and release version, other content
    report = run_plan(build_plan(load_run_config(edited)), progress=False)
    assert not report.ok and "releases are immutable" in report.failures[0].message
    assert tree_bytes(rel) == before
    shard = rel / "shards" / "motion_full-00000.npy"
    os.chmod(shard, 0o644)
    data = bytearray(shard.read_bytes())
    data[-1] ^= 1
    shard.write_bytes(bytes(data))  # root can write a 0444 file: verify must see it
    assert not verify_release(rel).ok


def test_v20_dataset_through_the_whole_dag(v20_dataset, tmp_path):
    cfg = {"dataset": {"root": str(v20_dataset)}, "views": {"geometry": ["image", "wrist_image"], "motion": "image"},
           "horizon": 4, "clip_frames": 2, "output_root": str(tmp_path / "out"),
           "stages": {"motion": {"teacher": {"flow_size": 105}}, "release": {"name": "v20", "version": "1"}}}
    p = tmp_path / "run.yaml"
    p.write_text(yaml.safe_dump(cfg))
    report = run_plan(build_plan(load_run_config(p)), progress=False)
    assert report.ok, report.describe()
    rep = verify_release(tmp_path / "out/releases/v20/1", config=p)
    assert rep.ok, rep.describe()
