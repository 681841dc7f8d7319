"""The DAG engine: caching, invalidation, resume after a crash, atomic units, selection."""

import json
from pathlib import Path

import pytest

from focal_prep.config import load_run_config
from focal_prep.engine import build_plan, run_plan
from focal_prep.engine.executors import LocalProcessExecutor
from focal_prep.engine.planner import select_stages
from focal_prep.engine.stage import load_stage_specs


def unit_files(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted((out / "cache").rglob("*")) if p.is_file()}


def statuses(plan) -> dict[str, dict[str, int]]:
    return {s: plan.counts(s) for s in plan.selected}


def test_stage_specs_form_the_pipeline():
    names = [s.name for s in load_stage_specs()]
    assert names == ["ingest", "annotate", "masks", "qc", "geometry", "motion", "pool", "stats", "release"]
    specs = load_stage_specs()
    assert select_stages(specs, "geometry", None)[0] == ["ingest", "masks", "geometry"]  # teachers never wait for annotations
    assert select_stages(specs, "pool", None)[0] == ["ingest", "annotate", "masks", "geometry", "motion", "pool"]
    assert select_stages(specs, None, "masks")[0] == ["ingest", "annotate", "masks"]
    with pytest.raises(KeyError, match="unknown stage 'maskz'"):
        select_stages(specs, "maskz", None)


def test_cache_and_invalidation(demo_copy):
    cfg_path = demo_copy()
    cfg = load_run_config(cfg_path)
    out = cfg.path(cfg.output_root)
    first = run_plan(build_plan(cfg, until="motion"), progress=False)
    assert first.ok, first.describe()
    files = unit_files(out)
    again = build_plan(cfg, until="motion")
    assert all(c == {"cached": 2} for c in statuses(again).values())
    assert run_plan(again, progress=False).results == []
    assert unit_files(out) == files

    # a motion parameter invalidates motion only; geometry stays cached
    cfg2 = cfg.model_copy(update={"stages": cfg.stages.model_copy(update={"motion": cfg.stages.motion.model_copy(
        update={"teacher": cfg.stages.motion.teacher.model_copy(update={"flow_size": 105})})})})
    plan = build_plan(cfg2, until="motion")
    st = statuses(plan)
    assert st["geometry"] == {"cached": 2} and st["masks"] == {"cached": 2}
    assert st["motion"] == {"run": 2}
    assert "parameter changed: teacher.preprocessing.flow_size: 210 -> 105" in plan.describe()
    # an annotation edit of episode 0 re-runs episode 0's annotation and pooling only
    gt = cfg.path(cfg.stages.annotate.path)
    d = json.loads(gt.read_text())
    d["episodes"]["0"][1]["start"] += 2
    gt.write_text(json.dumps(d))
    plan = build_plan(cfg, until="pool")
    st = statuses(plan)
    assert st["ingest"] == {"cached": 2} and st["masks"] == {"cached": 2} and st["geometry"] == {"cached": 2}
    assert st["annotate"] == {"cached": 1, "run": 1} and st["pool"] == {"run": 2}  # pool never ran before
    assert "per-episode input changed: entry_sha256" in plan.describe()
    # a stage's parameter flows downstream through the content of its output: pool waits for
    # motion's new bytes, and re-runs because they differ
    assert run_plan(build_plan(cfg, until="pool"), progress=False).ok
    plan = build_plan(cfg2, until="pool")
    assert st_of(plan, "pool") == {"run": 2} and all(u.pending for u in plan.units["pool"])
    assert "after motion (kept if the output it reads comes out the same)" in plan.describe()
    report = run_plan(plan, progress=False)
    assert report.ok and [r.stage for r in report.results].count("pool") == 2


def st_of(plan, stage):
    return statuses(plan)[stage]


def test_resume_after_crash_gives_the_same_bytes(demo_copy, tmp_path, monkeypatch):
    from focal_prep.stages.geometry import GeometryStage

    cfg = load_run_config(demo_copy())
    out = cfg.path(cfg.output_root)
    real_run = GeometryStage.run
    calls = {"n": 0}

    def crash_on_second(self, ctx):
        calls["n"] += 1
        if calls["n"] == 2:
            # simulate a kill halfway through writing a unit
            (ctx.out_dir / "atoms.npz").write_bytes(b"partial")
            raise KeyboardInterrupt
        return real_run(self, ctx)

    monkeypatch.setattr(GeometryStage, "run", crash_on_second)
    with pytest.raises(KeyboardInterrupt):
        run_plan(build_plan(cfg, until="geometry"), progress=False)
    monkeypatch.setattr(GeometryStage, "run", real_run)
    leftovers = [p for p in (out / "cache/geometry").rglob("*") if p.name.startswith(".tmp")]
    assert leftovers == []  # no partial unit is ever visible
    plan = build_plan(cfg, until="geometry")
    assert statuses(plan)["geometry"] == {"cached": 1, "run": 1}
    assert run_plan(plan, progress=False).ok
    resumed = unit_files(out)

    clean = load_run_config(_fresh(cfg, tmp_path / "clean"))
    run_plan(build_plan(clean, until="geometry"), progress=False)
    assert unit_files(clean.path(clean.output_root)) == resumed


def _fresh(cfg, out: Path) -> Path:
    """The same config with another output root (written next to the original)."""
    import yaml

    raw = yaml.safe_load(cfg.source_path.read_text())
    raw["output_root"] = str(out)
    p = cfg.source_path.with_name("clean.yaml")
    p.write_text(yaml.safe_dump(raw))
    return p


def test_force_and_episode_selection(demo_copy):
    cfg = load_run_config(demo_copy())
    plan = build_plan(cfg, until="masks", episodes=[1])
    assert [u.episode for u in plan.units["masks"]] == [1]
    assert run_plan(plan, progress=False).ok
    plan = build_plan(cfg, until="masks")
    assert plan.counts("masks") == {"cached": 1, "run": 1}
    plan = build_plan(cfg, stage="masks", episodes=[1], force=True)
    assert plan.counts("masks") == {"run": 1} and plan.counts("ingest") == {"cached": 1}
    assert "--force" in plan.describe()
    full = build_plan(cfg, episodes=[1])
    assert full.counts("stats") == {"skipped": 1}
    with pytest.raises(KeyError, match=r"episodes \[7\] are not in the dataset"):
        build_plan(cfg, episodes=[7])


def test_local_processes_match_serial(demo_copy, tmp_path):
    cfg = load_run_config(demo_copy())
    report = run_plan(build_plan(cfg, until="masks"), LocalProcessExecutor(2), progress=False)
    assert report.ok, report.describe()
    par = unit_files(cfg.path(cfg.output_root))
    serial = load_run_config(_fresh(cfg, tmp_path / "serial"))
    run_plan(build_plan(serial, until="masks"), progress=False)
    assert unit_files(serial.path(serial.output_root)) == par


def test_bad_episode_is_reported_or_excluded(demo_copy):
    cfg_path = demo_copy()
    cfg = load_run_config(cfg_path)
    gt = cfg.path(cfg.stages.annotate.path)
    d = json.loads(gt.read_text())
    d["episodes"]["1"][1]["start"] = 0  # goes backwards
    gt.write_text(json.dumps(d))
    report = run_plan(build_plan(cfg, until="pool"), progress=False)
    assert not report.ok
    assert len(report.failures) == 1 and "episode 1" in report.failures[0].message and "backwards" in report.failures[0].message
    # a failure blocks only what reads it: episode 1's qc and pool units, not its masks or teachers
    assert sorted(b[:2] for b in report.blocked) == [("pool", "ep_000001"), ("qc", "ep_000001")]
    assert {("masks", 1), ("geometry", 1), ("motion", 1)} <= {(r.stage, r.episode) for r in report.results if r.status == "ok"}
    excl = cfg.model_copy(update={"on_bad_episode": "exclude"})
    report = run_plan(build_plan(excl, until="stats"), progress=False)
    assert report.ok, report.describe()
    assert list(report.excluded) == [1] and "backwards" in report.excluded[1]
    assert "EXCLUDED episode 1" in report.describe()
    stats = json.loads(next((excl.path(excl.output_root) / "cache/stats/dataset").glob("*/stats.json")).read_text())
    assert stats["train_episodes"] == [0]


def test_dry_run_cli(demo_copy, capsys):
    from focal_prep.cli import main

    cfg_path = demo_copy()
    assert main(["run", str(cfg_path), "--dry-run", "--until", "annotate"]) == 0
    out = capsys.readouterr().out
    assert "ingest: 2 run" in out and "no earlier result" in out
    assert main(["run", str(cfg_path), "--until", "annotate", "--quiet"]) == 0
    capsys.readouterr()
    assert main(["status", str(cfg_path)]) == 0
    out = capsys.readouterr().out
    assert "annotate  2/2 done" in out and "masks     0/2 done (2 run)" in out


def test_unit_directories_are_complete(demo_copy):
    cfg = load_run_config(demo_copy())
    run_plan(build_plan(cfg, until="masks"), progress=False)
    for rec in (cfg.path(cfg.output_root) / "cache").rglob("record.json"):
        r = json.loads(rec.read_text())
        assert rec.parent.name == r["fingerprint"][:20]
        for name, size in r["outputs"].items():
            assert (rec.parent / name).stat().st_size == size


def test_planning_fails_early_on_a_missing_view_or_a_mismatched_sidecar(demo_copy):
    from focal_prep.errors import DataError

    cfg = load_run_config(demo_copy(**{"views": {"geometry": ["image", "agentview_rgb"], "motion": "image"}}))
    with pytest.raises(DataError, match="camera key 'agentview_rgb' is not in the dataset") as e:
        build_plan(cfg)
    assert "info.json" in str(e.value)
    import yaml

    raw = yaml.safe_load(cfg.source_path.read_text())
    raw["views"]["geometry"] = ["image", "wrist_image"]
    cfg.source_path.write_text(yaml.safe_dump(raw))
    cfg = load_run_config(cfg.source_path)
    side = cfg.path(cfg.stages.masks.sidecar) / "meta.json"
    meta = json.loads(side.read_text())
    meta["episodes"]["2"] = {"length": 5}
    side.write_text(json.dumps(meta))
    with pytest.raises(DataError, match="sidecar describes 3 episodes but the dataset has 2"):
        build_plan(cfg, until="masks")
