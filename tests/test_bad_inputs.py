"""A corpus of bad inputs, tried as a new user would (issue 11): every one gets a named error
(file, episode, frame or field) and an exit code, never a Python traceback, and nothing is
computed before a config or argument problem is found."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from focal_prep.cli import main


def run_cli(capsys, *argv) -> tuple[int, str]:
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    text = out.out + out.err
    assert "Traceback" not in text, text
    return code, text


def edit_yaml(path: Path, fn) -> None:
    raw = yaml.safe_load(path.read_text())
    fn(raw)
    path.write_text(yaml.safe_dump(raw))


def nothing_computed(cfg_path: Path) -> bool:
    cache = cfg_path.parent / "out" / "cache"
    return not cache.exists() or not list(cache.rglob("record.json"))


# ----------------------------------------------------------------------------- config and CLI
CONFIG_CASES = {
    "unknown key": (lambda p: edit_yaml(p, lambda r: r["stages"].setdefault("geometry", {}).setdefault("teacher", {}).update(mdoe="crop")), "stages.geometry.teacher.mdoe: unknown key"),
    "duplicate key": (lambda p: p.write_text(p.read_text() + "\nhorizon: 5\nhorizon: 6\n"), "duplicate key 'horizon'"),
    "not a mapping": (lambda p: p.write_text("- just\n- a list\n"), "expected a mapping"),
    "not YAML": (lambda p: p.write_text("views: [image\n"), "not valid YAML"),
    "binary file": (lambda p: p.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00\x00"), "not a text file"),
    "horizon 0": (lambda p: edit_yaml(p, lambda r: r.update(horizon=0)), "horizon"),
    "repeated view": (lambda p: edit_yaml(p, lambda r: r["views"].update(geometry=["image", "image"])), "views repeat"),
    "split names a missing episode": (lambda p: edit_yaml(p, lambda r: r.update(split={"default": "train", "assign": {"val": [99]}})), "split.assign.val names episodes [99]"),
    "episode in two splits": (lambda p: edit_yaml(p, lambda r: r.update(split={"assign": {"val": [0], "test": [0]}})), "episode 0 is in both split"),
    "audit row of a missing episode": (lambda p: edit_yaml(p, lambda r: r["stages"].setdefault("geometry", {}).update(audit={"rows": [[99, 0]]})), "audit.rows names episode 99"),
    "audit row past the episode": (lambda p: edit_yaml(p, lambda r: r["stages"].setdefault("motion", {}).update(audit={"rows": [[0, 9999]]})), "names frame 9999 of episode 0"),
    "missing camera": (lambda p: edit_yaml(p, lambda r: r["views"].update(motion="agentview_rgb")), "camera key 'agentview_rgb' is not in the dataset"),
    "missing dataset": (lambda p: edit_yaml(p, lambda r: r["dataset"].update(root="nowhere")), "dataset folder does not exist"),
    "wrong dataset format": (lambda p: edit_yaml(p, lambda r: r["dataset"].update(format="v2.1")), "config says format 'v2.1'"),
    "missing task manifest": (lambda p: edit_yaml(p, lambda r: r.update(tasks="no_such_tasks.yaml")), "no_such_tasks.yaml: file not found"),
    "task manifest is a list": (lambda p: (p.with_name("tasks.yaml").write_text("- a\n")), "a task manifest is a mapping"),
    "task manifest unknown entity": (lambda p: edit_yaml(p.with_name("tasks.yaml"), lambda r: r["tasks"][0]["subtasks"][0].update(entities=["spoon"])), "names entities ['spoon'] that the task does not list"),
    "output root under a file": (lambda p: (p.with_name("blocker").write_text("x"), edit_yaml(p, lambda r: r.update(output_root="blocker/out"))), "cannot be a folder here"),
    "bad release name": (lambda p: edit_yaml(p, lambda r: r["stages"].update(release={"name": "../escape", "version": "1"})), "stages.release.name"),
    "manual annotator without a file": (lambda p: edit_yaml(p, lambda r: r["stages"]["annotate"].pop("path")), "stages.annotate.path: Field required"),
    "missing annotation file": (lambda p: edit_yaml(p, lambda r: r["stages"]["annotate"].update(path="none.json")), "manual annotation file not found"),
    "annotation file not JSON": (lambda p: (p.with_name("ground_truth.json").write_text("{oops")), "invalid JSON"),
    "annotation file of another format": (lambda p: (p.with_name("ground_truth.json").write_text(json.dumps({"format": "x", "episodes": {}}))), "format must be"),
    "missing sidecar": (lambda p: shutil.rmtree(p.parent / "sidecar"), "mask sidecar has no meta.json"),
    "sidecar of another size": (lambda p: (lambda m: (p.parent / "sidecar/meta.json").write_text(json.dumps({**m, "episodes": {**m["episodes"], "7": {"length": 3}}})))(json.loads((p.parent / "sidecar/meta.json").read_text())), "sidecar describes 3 episodes but the dataset has 2"),
    "info.json not JSON": (lambda p: (p.parent / "dataset/meta/info.json").write_text("{"), "info.json"),
    "unknown codebase version": (lambda p: (lambda i: (p.parent / "dataset/meta/info.json").write_text(json.dumps({**i, "codebase_version": "v9.9"})))(json.loads((p.parent / "dataset/meta/info.json").read_text())), "unknown codebase_version 'v9.9'"),
    "corrupt data parquet": (lambda p: next((p.parent / "dataset/data").rglob("*.parquet")).write_bytes(b"PAR1garbage"), ".parquet"),
}


@pytest.mark.parametrize("case", sorted(CONFIG_CASES))
def test_bad_config_and_files_are_named_before_anything_runs(case, demo_copy, capsys):
    cfg_path = demo_copy()
    breaker, expect = CONFIG_CASES[case]
    breaker(cfg_path)
    code, text = run_cli(capsys, "run", cfg_path)
    assert code == 2, (code, text)
    assert expect in text, text
    assert nothing_computed(cfg_path)


CLI_CASES = {
    "--workers 0": (["--workers", "0"], "--workers must be at least 1"),
    "--stage with --until": (["--stage", "masks", "--until", "pool"], "cannot be combined"),
    "unknown stage": (["--stage", "maskz"], "unknown stage 'maskz'"),
    "malformed --episodes": (["--episodes", "a-b"], "'a-b' is not an episode index"),
    "empty range": (["--episodes", "5-2"], "range '5-2' is empty"),
    "empty selection": (["--episodes", ","], "selects no episode"),
    "missing episode": (["--episodes", "0,7"], "episodes [7] are not in the dataset"),
}


@pytest.mark.parametrize("case", sorted(CLI_CASES))
def test_bad_arguments_are_named(case, demo_copy, capsys):
    cfg_path = demo_copy()
    args, expect = CLI_CASES[case]
    code, text = run_cli(capsys, "run", cfg_path, *args)
    assert code == 2 and expect in text, (code, text)
    assert nothing_computed(cfg_path)


def test_missing_or_folder_config(tmp_path, capsys):
    code, text = run_cli(capsys, "run", tmp_path / "nope.yaml")
    assert code == 2 and "file not found" in text
    code, text = run_cli(capsys, "run", tmp_path)
    assert code == 2 and "is a folder" in text


# ----------------------------------------------------------------------------- bad data, found when a unit runs
def test_bad_episodes_fail_their_units_with_names_and_the_rest_runs(demo_copy, capsys):
    cfg_path = demo_copy()
    gt = cfg_path.with_name("ground_truth.json")
    d = json.loads(gt.read_text())
    d["episodes"]["1"][1]["start"] = 0  # goes backwards
    gt.write_text(json.dumps(d))
    code, text = run_cli(capsys, "run", cfg_path, "--until", "annotate", "--quiet")
    assert code == 1 and "FAILED annotate ep_000001" in text and "episode 1" in text and "backwards" in text
    assert "annotate: 1 ran" in text


def test_mask_ids_outside_the_entity_table(demo_copy, capsys):
    from focal_prep.atomic import load_npz, write_npz_atomic

    cfg_path = demo_copy()
    side = cfg_path.parent / "sidecar" / "episode_000000.npz"
    z = load_npz(side)
    key = next(k for k in z if k.startswith("seg|"))
    z[key] = z[key].copy()
    z[key][4, 0, 0] = 200
    write_npz_atomic(side, z)
    code, text = run_cli(capsys, "run", cfg_path, "--until", "masks", "--quiet")
    assert code == 1 and "mask id 200 is outside the sidecar's entity table" in text and "frame 4" in text


def test_corrupt_sidecar_file(demo_copy, capsys):
    cfg_path = demo_copy()
    (cfg_path.parent / "sidecar" / "episode_000001.npz").write_bytes(b"PK\x03\x04broken")
    code, text = run_cli(capsys, "run", cfg_path, "--until", "masks", "--quiet")
    assert code == 1 and "episode_000001.npz" in text and "FAILED masks ep_000001" in text


def test_nan_in_the_gripper_state(demo_copy, capsys):
    import pyarrow as pa
    import pyarrow.parquet as pq

    cfg_path = demo_copy()
    edit_yaml(cfg_path, lambda r: r["stages"].update(annotate={"annotator": "gripper-events"}))
    data = next((cfg_path.parent / "dataset/data").rglob("*.parquet"))
    t = pq.read_table(data)
    state = np.array(t["state"].to_pylist(), np.float32)
    ep = np.array(t["episode_index"].to_pylist())
    fr = np.array(t["frame_index"].to_pylist())
    state[(ep == 0) & (fr == 3), -1] = np.nan
    t = t.set_column(t.schema.get_field_index("state"), "state", pa.array(state.tolist(), type=t.schema.field("state").type))
    pq.write_table(t, data)
    code, text = run_cli(capsys, "run", cfg_path, "--until", "annotate", "--quiet")
    assert code in (1, 2), text
    assert "NaN or Inf" in text and "episode 0" in text and "frame 3" in text, text


def test_unexpected_errors_are_one_line_without_debug(demo_copy, capsys, monkeypatch):
    import focal_prep.engine.planner as planner

    def boom():
        raise RuntimeError("boom")

    monkeypatch.setattr(planner, "load_stage_specs", boom)
    cfg_path = demo_copy()
    code, text = run_cli(capsys, "run", cfg_path, "--dry-run")
    assert code == 3 and "RuntimeError: boom" in text and "--debug" in text
    with pytest.raises(RuntimeError, match="boom"):
        main(["--debug", "run", str(cfg_path), "--dry-run"])
