"""A corpus of bad inputs, tried as a new user would (issue 11): every one gets a named error
(file, episode, frame or field) and an exit code, never a Python traceback, and nothing is
computed before a config or argument problem is found.

Each case is one function registered with ``@case(kind, id, code, expect)``: it breaks a private
copy of the synthetic demo (or of its release) and returns the command line to try. The test
runs the CLI in-process and checks the exit code, that no traceback reached the user, that every
``expect`` string is in the output, and for plan-time cases that the cache holds no unit folder.

Exit codes: 2 a config, argument or data problem found before anything ran; 1 a unit that failed
on its episode's data (the others still run), a release that does not verify, or a flagged
recording. Cases marked ``BLOCK`` write the backend blocks (``masks:``, ``annotate:``, teacher
blocks), in their flat discriminated-union shape (``masks: {source: sim, sidecar: ...}``).
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
import yaml

from focal_prep.cli import main

from .conftest import copy_demo

BLOCK = "block"  # writes a backend block (masks/annotate/teacher) in its flat shape


# ----------------------------------------------------------------------------- machinery
def run_cli(capsys, *argv) -> tuple[int, str]:
    try:
        code = main([str(a) for a in argv])
    except SystemExit as e:  # argparse's usage errors
        code = e.code
    out = capsys.readouterr()
    text = out.out + out.err
    assert "Traceback" not in text, text
    return code, text


def edit_yaml(path: Path, fn) -> None:
    raw = yaml.safe_load(path.read_text())
    fn(raw)
    path.write_text(yaml.safe_dump(raw))


def edit_json(path: Path, fn) -> None:
    raw = json.loads(path.read_text())
    fn(raw)
    path.write_text(json.dumps(raw))


def unit_folders(out_root: Path) -> list[Path]:
    """Unit folders (cache/<stage>/<unit>) that a run left behind."""
    cache = out_root / "cache"
    return sorted(p for p in cache.glob("*/*") if p.is_dir()) if cache.exists() else []


def writable_copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    for p in [dst, *dst.rglob("*")]:
        os.chmod(p, 0o755 if p.is_dir() else 0o644)
    return dst


class Ctx:
    """What a case may break: a private copy of the demo (`cfg`, `dir`), a copy of a finished
    run with its release (`ran_cfg`, `rel`), and a scratch folder (`tmp`)."""

    def __init__(self, demo_src: Path, demo_release, tmp: Path) -> None:
        """``demo_release``: the (run config, release) pair, or a function returning it (the
        full pipeline runs once per session, only when a case first asks for it)."""
        self._demo_src, self._demo_release, self.tmp = demo_src, demo_release, tmp
        self._cfg = self._ran = None

    @property
    def cfg(self) -> Path:
        if self._cfg is None:
            self._cfg = copy_demo(self._demo_src, self.tmp / "demo")
        return self._cfg

    @property
    def dir(self) -> Path:
        return self.cfg.parent

    @property
    def ran_cfg(self) -> Path:
        if self._ran is None:
            pair = self._demo_release() if callable(self._demo_release) else self._demo_release
            self._ran = writable_copy(pair[0].parent, self.tmp / "ran") / "run.yaml"
        return self._ran

    @property
    def rel(self) -> Path:
        return self.ran_cfg.parent / "out/releases/synthetic-demo/1"

    @property
    def data_parquet(self) -> Path:
        return next((self.dir / "dataset/data").rglob("*.parquet"))

    def yaml(self, fn) -> None:
        edit_yaml(self.cfg, fn)

    def stage(self, stage_name: str, /, **kv) -> None:
        self.yaml(lambda r: r["stages"].setdefault(stage_name, {}).update(kv))

    def gt(self, fn) -> None:
        edit_json(self.dir / "ground_truth.json", fn)


@dataclass
class Case:
    kind: str
    name: str
    breaker: Callable[[Ctx], list | None]
    code: int | tuple[int, ...]
    expect: list[str]
    plan_time: bool
    marks: tuple[str, ...] = field(default_factory=tuple)


CASES: dict[str, Case] = {}


def case(kind: str, name: str, code: int | tuple[int, ...] = 2, expect: list[str] | str = (), plan_time: bool | None = None, marks=()):
    """Register a case; ``plan_time`` (default: code 2 on a `run`) asserts no unit folder exists."""

    def deco(fn):
        cid = f"{kind}: {name}" + (" [block shape]" if BLOCK in marks else "")
        assert cid not in CASES, cid
        CASES[cid] = Case(kind, name, fn, code, [expect] if isinstance(expect, str) else list(expect), plan_time, tuple(marks))
        return fn

    return deco


@pytest.fixture()
def ctx(demo_src, tmp_path, request) -> Ctx:
    return Ctx(demo_src, lambda: request.getfixturevalue("demo_release"), tmp_path)


# ============================================================================= run config
@case("config", "unknown key", expect="stages.geometry.teacher.mdoe: unknown key", marks=(BLOCK,))
def _(c):
    c.yaml(lambda r: r["stages"].setdefault("geometry", {}).setdefault("teacher", {}).update(mdoe="crop"))


@case("config", "unknown top-level key", expect="horizn: unknown key")
def _(c):
    c.yaml(lambda r: r.update(horizn=5))


@case("config", "unknown stage name", expect="stages.maskz: unknown key")
def _(c):
    c.yaml(lambda r: r["stages"].update(maskz={}))


@case("config", "duplicate key", expect="duplicate key 'horizon'")
def _(c):
    c.cfg.write_text(c.cfg.read_text() + "\nhorizon: 5\nhorizon: 6\n")


@case("config", "duplicate nested key", expect=["duplicate key 'motion'", "line"])
def _(c):
    c.cfg.write_text(c.cfg.read_text().replace("views:\n", "views:\n  motion: image\n", 1))


@case("config", "not a mapping", expect="expected a mapping")
def _(c):
    c.cfg.write_text("- just\n- a list\n")


@case("config", "empty file", expect=["run.yaml", "expected a mapping"])
def _(c):
    c.cfg.write_text("")


@case("config", "not YAML", expect="not valid YAML")
def _(c):
    c.cfg.write_text("views: [image\n")


@case("config", "tab indentation", expect=["run.yaml", "not valid YAML"])
def _(c):
    c.cfg.write_text("dataset:\n\troot: dataset\n")


@case("config", "binary file", expect="not a text file")
def _(c):
    c.cfg.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00\x00")


@case("config", "latin-1 file", expect=["run.yaml", "not a text file"])
def _(c):
    c.cfg.write_bytes(c.cfg.read_bytes() + "# caf\xe9\n".encode("latin-1"))


@case("config", "horizon 0", expect="horizon")
def _(c):
    c.yaml(lambda r: r.update(horizon=0))


@case("config", "negative horizon", expect=["horizon", "greater than or equal to 1"])
def _(c):
    c.yaml(lambda r: r.update(horizon=-3))


@case("config", "horizon not a number", expect=["horizon", "valid integer"])
def _(c):
    c.yaml(lambda r: r.update(horizon="ten"))


@case("config", "horizon a fraction", expect=["horizon", "valid integer"])
def _(c):
    c.yaml(lambda r: r.update(horizon=2.5))


@case("config", "horizon: yes (a YAML bool)", expect=["horizon", "valid integer"])
def _(c):
    c.cfg.write_text(c.cfg.read_text().replace("horizon: 10", "horizon: yes"))


@case("config", "clip_frames 0", expect="clip_frames")
def _(c):
    c.yaml(lambda r: r.update(clip_frames=0))


@case("config", "no views", expect="views: Field required")
def _(c):
    c.yaml(lambda r: r.pop("views"))


@case("config", "no dataset", expect="dataset: Field required")
def _(c):
    c.yaml(lambda r: r.pop("dataset"))


@case("config", "no output_root", expect="output_root: Field required")
def _(c):
    c.yaml(lambda r: r.pop("output_root"))


@case("config", "no dataset root", expect="dataset.root: Field required")
def _(c):
    c.yaml(lambda r: r["dataset"].pop("root"))


@case("config", "empty geometry views", expect="views.geometry")
def _(c):
    c.yaml(lambda r: r["views"].update(geometry=[]))


@case("config", "repeated view", expect="views repeat")
def _(c):
    c.yaml(lambda r: r["views"].update(geometry=["image", "image"]))


@case("config", "motion view is a list", expect="views.motion")
def _(c):
    c.yaml(lambda r: r["views"].update(motion=["image"]))


@case("config", "missing camera", expect="camera key 'agentview_rgb' is not in the dataset")
def _(c):
    c.yaml(lambda r: r["views"].update(motion="agentview_rgb"))


@case("config", "unknown geometry camera", expect="'side_cam'")
def _(c):
    c.yaml(lambda r: r["views"].update(geometry=["image", "side_cam"]))


@case("config", "camera key of a state column", expect="'state'")
def _(c):
    c.yaml(lambda r: r["views"].update(motion="state"))


@case("config", "on_bad_episode unknown", expect="on_bad_episode")
def _(c):
    c.yaml(lambda r: r.update(on_bad_episode="skip"))


@case("config", "missing dataset", expect="dataset folder does not exist")
def _(c):
    c.yaml(lambda r: r["dataset"].update(root="nowhere"))


@case("config", "dataset root is a file", expect="tasks.yaml")
def _(c):
    c.yaml(lambda r: r["dataset"].update(root="tasks.yaml"))


@case("config", "dataset root is an empty folder", expect="empty_dataset")
def _(c):
    (c.dir / "empty_dataset").mkdir()
    c.yaml(lambda r: r["dataset"].update(root="empty_dataset"))


@case("config", "wrong dataset format", expect="config says format 'v2.1'")
def _(c):
    c.yaml(lambda r: r["dataset"].update(format="v2.1"))


@case("config", "unknown dataset format", expect="dataset.format")
def _(c):
    c.yaml(lambda r: r["dataset"].update(format="v4.0"))


@case("config", "negative timestamp tolerance", expect="dataset.timestamp_tolerance_s")
def _(c):
    c.yaml(lambda r: r["dataset"].update(timestamp_tolerance_s=-1))


@case("config", "unknown video backend", expect="dataset.video_backend")
def _(c):
    c.yaml(lambda r: r["dataset"].update(video_backend="ffmpeg"))


@case("config", "decode_check not a bool", expect="stages.ingest.decode_check")
def _(c):
    c.stage("ingest", decode_check="sometimes")


@case("config", "negative std floor", expect="stages.stats.std_floor")
def _(c):
    c.stage("stats", std_floor=-1e-6)


@case("config", "output root under a file", expect="cannot be a folder here")
def _(c):
    (c.dir / "blocker").write_text("x")
    c.yaml(lambda r: r.update(output_root="blocker/out"))


@case("config", "output root is a file", expect=["output_root", "cannot be a folder here"])
def _(c):
    c.yaml(lambda r: r.update(output_root="tasks.yaml"))


@case("config", "bad release name", expect="stages.release.name")
def _(c):
    c.stage("release", name="../escape", version="1")


@case("config", "release version with a space", expect="stages.release.version")
def _(c):
    c.stage("release", version="1 0")


@case("config", "release without a version", expect="stages.release.version: Field required")
def _(c):
    c.yaml(lambda r: r["stages"]["release"].pop("version"))


@case("config", "release shard_rows 0", expect="stages.release.shard_rows")
def _(c):
    c.stage("release", shard_rows=0)


@case("config", "executor kind unknown", expect="executor.kind")
def _(c):
    c.yaml(lambda r: r.update(executor={"kind": "slurm"}))


@case("config", "executor address not an address", expect=["executor.address", "should match pattern"])
def _(c):
    c.yaml(lambda r: r.update(executor={"kind": "ray", "address": "http://head:8265"}))


@case("config", "executor pool_size 0", expect="executor.pool_size")
def _(c):
    c.yaml(lambda r: r.update(executor={"pool_size": 0}))


@case("config", "cost device unknown", expect="cost.device")
def _(c):
    c.yaml(lambda r: r.update(cost={"device": "tpu"}))


@case("config", "mask source unknown", expect="stages.masks.source", marks=(BLOCK,))
def _(c):
    c.stage("masks", source="sam4")


@case("config", "annotator unknown", expect="stages.annotate.annotator", marks=(BLOCK,))
def _(c):
    c.stage("annotate", annotator="llm")


@case("config", "geometry teacher kind unknown", expect="stages.geometry.teacher.kind", marks=(BLOCK,))
def _(c):
    c.stage("geometry", teacher={"kind": "dust3r"})


@case("config", "vggt without a checkpoint", expect="stages.geometry.teacher.checkpoint: Field required", marks=(BLOCK,))
def _(c):
    c.stage("geometry", teacher={"kind": "vggt"})


@case("config", "motion flow_size out of range", expect="stages.motion.teacher.flow_size", marks=(BLOCK,))
def _(c):
    c.stage("motion", teacher={"flow_size": 10})


@case("config", "teacher batch_frames 0", expect="stages.geometry.teacher.batch_frames", marks=(BLOCK,))
def _(c):
    c.stage("geometry", teacher={"batch_frames": 0})


@case("config", "vlm api key in api_key_env", expect="api_key_env is the NAME of an environment variable", marks=(BLOCK,))
def _(c):
    c.yaml(lambda r: r["stages"].update(annotate={"annotator": "vlm", "model": "m", "base_url": "http://127.0.0.1:1/v1", "views": ["image"], "api_key_env": "sk-abc123"}))


@case("config", "review_state unknown", expect="stages.annotate.review_state", marks=(BLOCK,))
def _(c):
    c.stage("annotate", review_state="approved")


# ----------------------------------------------------------------------------- splits and audit rows
@case("split", "names a missing episode", expect="split.assign.val names episodes [99]")
def _(c):
    c.yaml(lambda r: r.update(split={"default": "train", "assign": {"val": [99]}}))


@case("split", "episode in two splits", expect="episode 0 is in both split")
def _(c):
    c.yaml(lambda r: r.update(split={"assign": {"val": [0], "test": [0]}}))


@case("split", "negative episode", expect=["split.assign.val", "[-1]"])
def _(c):
    c.yaml(lambda r: r.update(split={"assign": {"val": [-1]}}))


@case("split", "episodes not a list", expect="split.assign.val")
def _(c):
    c.yaml(lambda r: r.update(split={"assign": {"val": "0"}}))


@case("split", "unknown key", expect="split.train: unknown key")
def _(c):
    c.yaml(lambda r: r.update(split={"train": [0]}))


@case("split", "empty split name", expect=["split", "split name '' must be"])
def _(c):
    c.yaml(lambda r: r.update(split={"assign": {"": [1]}}))


@case("audit", "row of a missing episode", expect="audit.rows names episode 99")
def _(c):
    c.stage("geometry", audit={"rows": [[99, 0]]})


@case("audit", "row past the episode", expect="names frame 9999 of episode 0")
def _(c):
    c.stage("motion", audit={"rows": [[0, 9999]]})


@case("audit", "negative frame", expect="names frame -1 of episode 0")
def _(c):
    c.stage("geometry", audit={"rows": [[0, -1]]})


@case("audit", "row without a frame", expect="stages.geometry.audit.rows")
def _(c):
    c.stage("geometry", audit={"rows": [[0]]})


@case("audit", "row of strings", expect="stages.motion.audit.rows")
def _(c):
    c.stage("motion", audit={"rows": [["first", 0]]})


# ----------------------------------------------------------------------------- task manifest
@case("tasks", "missing task manifest", expect="no_such_tasks.yaml: file not found")
def _(c):
    c.yaml(lambda r: r.update(tasks="no_such_tasks.yaml"))


@case("tasks", "manifest is a folder", expect=["sidecar", "is a folder"])
def _(c):
    c.yaml(lambda r: r.update(tasks="sidecar"))


@case("tasks", "manifest is a list", expect="a task manifest is a mapping")
def _(c):
    (c.dir / "tasks.yaml").write_text("- a\n")


@case("tasks", "manifest is empty", expect=["tasks.yaml", "a task manifest is a mapping"])
def _(c):
    (c.dir / "tasks.yaml").write_text("")


@case("tasks", "manifest is binary", expect=["tasks.yaml", "not a text file"])
def _(c):
    (c.dir / "tasks.yaml").write_bytes(b"\x00\xff\xfe\x00")


@case("tasks", "manifest duplicate key", expect=["tasks.yaml", "duplicate key 'entities'"])
def _(c):
    p = c.dir / "tasks.yaml"
    p.write_text(p.read_text().replace("  entities:\n", "  entities: [x]\n  entities:\n", 1))


@case("tasks", "manifest unknown key", expect=["tasks.yaml", "unknown key"])
def _(c):
    edit_yaml(c.dir / "tasks.yaml", lambda r: r["tasks"][0].update(objects=["bowl"]))


@case("tasks", "unknown entity", expect="names entities ['spoon'] that the task does not list")
def _(c):
    edit_yaml(c.dir / "tasks.yaml", lambda r: r["tasks"][0]["subtasks"][0].update(entities=["spoon"]))


@case("tasks", "empty subtask description", expect=["tasks.yaml", "tasks.0.subtasks.0.description"])
def _(c):
    edit_yaml(c.dir / "tasks.yaml", lambda r: r["tasks"][0]["subtasks"][0].update(description=""))


@case("tasks", "task without subtasks", expect=["tasks.yaml", "tasks.1.subtasks"])
def _(c):
    edit_yaml(c.dir / "tasks.yaml", lambda r: r["tasks"][1].update(subtasks=[]))


@case("tasks", "phrase of an unknown entity", expect="phrases name entities ['spoon']")
def _(c):
    edit_yaml(c.dir / "tasks.yaml", lambda r: r["tasks"][0].update(phrases={"spoon": "a spoon"}))


@case("tasks", "dataset task missing from the manifest", code=1, expect=["FAILED annotate ep_000001", "tasks.yaml", "task 'put the cube in the box' is not in the task manifest"])
def _(c):
    edit_yaml(c.dir / "tasks.yaml", lambda r: r["tasks"].pop(1))  # a unit error: on_bad_episode 'exclude' may drop it
    return ["run", c.cfg, "--until", "annotate", "--quiet"]


# ----------------------------------------------------------------------------- dataset files (found at plan time)
@case("dataset", "info.json not JSON", expect="info.json")
def _(c):
    (c.dir / "dataset/meta/info.json").write_text("{")


@case("dataset", "info.json missing", expect="info.json")
def _(c):
    (c.dir / "dataset/meta/info.json").unlink()


@case("dataset", "info.json without fps", expect=["info.json", "fps"])
def _(c):
    edit_json(c.dir / "dataset/meta/info.json", lambda i: i.pop("fps"))


@case("dataset", "info.json is a list", expect="info.json")
def _(c):
    (c.dir / "dataset/meta/info.json").write_text("[]")


@case("dataset", "unknown codebase version", expect="unknown codebase_version 'v9.9'")
def _(c):
    edit_json(c.dir / "dataset/meta/info.json", lambda i: i.update(codebase_version="v9.9"))


@case("dataset", "corrupt data parquet", expect=".parquet")
def _(c):
    c.data_parquet.write_bytes(b"PAR1garbage")


@case("dataset", "truncated data parquet", expect="file-000.parquet")
def _(c):
    p = c.data_parquet
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


@case("dataset", "empty data parquet", expect="file-000.parquet")
def _(c):
    c.data_parquet.write_bytes(b"")


@case("dataset", "missing data parquet", expect="file-000.parquet")
def _(c):
    c.data_parquet.unlink()


@case("dataset", "corrupt episodes parquet", expect=["episodes", ".parquet"])
def _(c):
    next((c.dir / "dataset/meta/episodes").rglob("*.parquet")).write_bytes(b"PAR1\x00\x00PAR1")


@case("dataset", "corrupt tasks parquet", expect="tasks.parquet")
def _(c):
    (c.dir / "dataset/meta/tasks.parquet").write_bytes(b"not parquet")


@case("dataset", "missing video file", expect="file-000.mp4", code=(1, 2), plan_time=False)
def _(c):
    next((c.dir / "dataset/videos/image").rglob("*.mp4")).unlink()
    return ["run", c.cfg, "--until", "ingest", "--quiet"]


@case("dataset", "truncated video", expect=["file-000.mp4"], code=(1, 2), plan_time=False)
def _(c):
    p = next((c.dir / "dataset/videos/wrist_image").rglob("*.mp4"))
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 3])
    return ["run", c.cfg, "--until", "ingest", "--quiet"]


@case("dataset", "garbage video", expect=["file-000.mp4"], code=(1, 2), plan_time=False)
def _(c):
    next((c.dir / "dataset/videos/image").rglob("*.mp4")).write_bytes(b"\x00" * 4096)
    return ["run", c.cfg, "--until", "ingest", "--quiet"]


# ----------------------------------------------------------------------------- annotation file
@case("annotation", "manual annotator without a file", expect="stages.annotate.path: Field required", marks=(BLOCK,))
def _(c):
    c.yaml(lambda r: r["stages"]["annotate"].pop("path"))


@case("annotation", "missing annotation file", expect="manual annotation file not found", marks=(BLOCK,))
def _(c):
    c.stage("annotate", path="none.json")


@case("annotation", "annotation path is a folder", expect=["sidecar", "folder"], marks=(BLOCK,))
def _(c):
    c.stage("annotate", path="sidecar")


@case("annotation", "not JSON", expect="invalid JSON")
def _(c):
    (c.dir / "ground_truth.json").write_text("{oops")


@case("annotation", "empty file", expect=["ground_truth.json", "invalid JSON"])
def _(c):
    (c.dir / "ground_truth.json").write_text("")


@case("annotation", "binary file", expect=["ground_truth.json"])
def _(c):
    (c.dir / "ground_truth.json").write_bytes(b"\xff\xfe\x00garbage\x80")


@case("annotation", "another format", expect="format must be")
def _(c):
    (c.dir / "ground_truth.json").write_text(json.dumps({"format": "x", "episodes": {}}))


@case("annotation", "episodes is a list", expect=["ground_truth.json", "episodes"])
def _(c):
    c.gt(lambda d: d.update(episodes=[]))


@case("annotation", "names an episode the dataset lacks", expect=["ground_truth.json", "7"])
def _(c):
    c.gt(lambda d: d["episodes"].update({"7": d["episodes"]["0"]}))


@case("annotation", "episode key not a number", expect=["ground_truth.json", "'first'"])
def _(c):
    c.gt(lambda d: d["episodes"].update({"first": d["episodes"]["0"]}))


def _gt_unit_case(name: str, edit, expect: list[str]):
    @case("annotation", name, code=1, expect=["FAILED annotate ep_000000", "ground_truth.json", "episode 0", *expect])
    def _(c):
        c.gt(lambda d: edit(d["episodes"]["0"]))
        return ["run", c.cfg, "--until", "annotate", "--quiet"]


_gt_unit_case("boundaries go backwards", lambda rows: rows[2].update(start=5), ["backwards"])
_gt_unit_case("boundaries overlap (same start twice)", lambda rows: rows[2].update(start=rows[1]["start"]), ["frame 12"])
_gt_unit_case("start past the episode", lambda rows: rows[2].update(start=999), ["999"])
_gt_unit_case("negative start", lambda rows: rows[1].update(start=-4), ["-4"])
_gt_unit_case("start is text", lambda rows: rows[1].update(start="twelve"), ["start"])
_gt_unit_case("start missing", lambda rows: rows[1].pop("start"), ["start"])
_gt_unit_case("empty subtask text", lambda rows: rows[1].update(description=""), ["description"])
_gt_unit_case("unknown entity", lambda rows: rows[0].update(entities=["spoon"]), ["spoon"])
_gt_unit_case("subtask is not an object", lambda rows: rows.__setitem__(1, 12), ["subtask 1"])
_gt_unit_case("no subtasks", lambda rows: rows.clear(), ["0 subtasks annotated, the task has 3"])


@case("annotation", "an episode has no entry", code=1, expect=["FAILED annotate ep_000001", "episode 1"])
def _(c):
    c.gt(lambda d: d["episodes"].pop("1"))
    return ["run", c.cfg, "--until", "annotate", "--quiet"]


@case("annotation", "review file not JSON", expect=["review.json", "invalid JSON"], marks=(BLOCK,))
def _(c):
    (c.dir / "review.json").write_text("{")
    c.stage("annotate", review="review.json")


@case("annotation", "review file of another format", expect=["review.json", "not a review file"], marks=(BLOCK,))
def _(c):
    (c.dir / "review.json").write_text(json.dumps({"episodes": {}}))
    c.stage("annotate", review="review.json")


@case("annotation", "review entry with an unknown decision", expect=["review.json", "episodes.0"], marks=(BLOCK,))
def _(c):
    (c.dir / "review.json").write_text(json.dumps({"format": "focal-prep/review@1", "episodes": {"0": {"decision": "maybe"}}}))
    c.stage("annotate", review="review.json")


@case("annotation", "review names an episode the dataset lacks", expect=["review.json", "42"], marks=(BLOCK,))
def _(c):
    from focal_prep.annotators.review import FORMAT

    (c.dir / "review.json").write_text(json.dumps({"format": FORMAT, "episodes": {"42": {"decision": "accept"}}}))
    c.stage("annotate", review="review.json")


@case("annotation", "review edit with wrong count of starts", code=1, expect=["FAILED annotate ep_000000", "review.json", "episode 0", "starts"], marks=(BLOCK,))
def _(c):
    from focal_prep.annotators.review import FORMAT

    (c.dir / "review.json").write_text(json.dumps({"format": FORMAT, "episodes": {"0": {"decision": "edit", "starts": [0, 10]}}}))
    c.stage("annotate", review="review.json")
    return ["run", c.cfg, "--until", "annotate", "--quiet"]


# ----------------------------------------------------------------------------- mask sidecar
@case("sidecar", "missing sidecar", expect="mask sidecar has no meta.json")
def _(c):
    shutil.rmtree(c.dir / "sidecar")


@case("sidecar", "meta.json not JSON", expect="meta.json")
def _(c):
    (c.dir / "sidecar/meta.json").write_text("{")


@case("sidecar", "of another size", expect="sidecar describes 3 episodes but the dataset has 2")
def _(c):
    edit_json(c.dir / "sidecar/meta.json", lambda m: m["episodes"].update({"7": {"length": 3}}))


@case("sidecar", "entity table lacks a manifest entity", code=1, expect=["meta.json", "entities ['drawer'] are not in the sidecar's entity table"])
def _(c):
    edit_json(c.dir / "sidecar/meta.json", lambda m: m.update(entities=[e for e in m["entities"] if e != "drawer"]))


@case("sidecar", "sidecar path is a file", expect=["tasks.yaml"], marks=(BLOCK,))
def _(c):
    c.stage("masks", sidecar="tasks.yaml")


def _sidecar_unit_case(name: str, edit, expect: list[str], ep: int = 0):
    @case("sidecar", name, code=1, expect=[f"FAILED masks ep_{ep:06d}", f"episode_{ep:06d}.npz", *expect])
    def _(c):
        from focal_prep.atomic import load_npz, write_npz_atomic

        p = c.dir / "sidecar" / f"episode_{ep:06d}.npz"
        z = dict(load_npz(p))
        edit(z)
        write_npz_atomic(p, z)
        return ["run", c.cfg, "--until", "masks", "--quiet"]


def _set_id(z, v):
    z["seg|image"] = z["seg|image"].copy()
    z["seg|image"][4, 0, 0] = v


_sidecar_unit_case("mask ids outside the entity table", lambda z: _set_id(z, 200), ["mask id 200 is outside the sidecar's entity table", "frame 4"])
_sidecar_unit_case("masks missing a view", lambda z: z.pop("seg|wrist_image"), ["wrist_image"])
_sidecar_unit_case("masks with too few frames", lambda z: z.update({"seg|image": z["seg|image"][:-5]}), ["frames"])
_sidecar_unit_case("masks of another image size", lambda z: z.update({"seg|image": z["seg|image"][:, :32, :32]}), ["sidecar masks are 32x32"])
_sidecar_unit_case("float masks with NaN", lambda z: z.update({"seg|image": np.where(np.arange(z["seg|image"].size).reshape(z["seg|image"].shape) == 7, np.nan, z["seg|image"]).astype(np.float32)}), ["seg|image", "masks must be integer entity ids"])
_sidecar_unit_case("negative mask ids", lambda z: z.update({"seg|image": z["seg|image"].astype(np.int16) - 1}), ["seg|image", "mask id -1 is negative", "frame 0"])


@case("sidecar", "corrupt npz", code=1, expect=["episode_000001.npz", "FAILED masks ep_000001"])
def _(c):
    (c.dir / "sidecar/episode_000001.npz").write_bytes(b"PK\x03\x04broken")
    return ["run", c.cfg, "--until", "masks", "--quiet"]


@case("sidecar", "truncated npz", code=1, expect=["episode_000000.npz", "FAILED masks ep_000000"])
def _(c):
    p = c.dir / "sidecar/episode_000000.npz"
    p.write_bytes(p.read_bytes()[:200])
    return ["run", c.cfg, "--until", "masks", "--quiet"]


@case("sidecar", "npz of one episode missing", code=(1, 2), expect=["episode_000001.npz"], plan_time=False)
def _(c):
    (c.dir / "sidecar/episode_000001.npz").unlink()
    return ["run", c.cfg, "--until", "masks", "--quiet"]


# ----------------------------------------------------------------------------- NaN / Inf in what a stage reads
def _edit_column(c: Ctx, col: str, episode: int, frame: int, dim: int, value: float) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    t = pq.read_table(c.data_parquet)
    ep = np.array(t["episode_index"].to_pylist())
    fr = np.array(t["frame_index"].to_pylist())
    typ = t.schema.field(col).type
    if pa.types.is_fixed_size_list(typ):
        arr = np.array(t[col].to_pylist(), np.float32)
        arr[(ep == episode) & (fr == frame), dim] = value
        new = pa.array(arr.tolist(), type=typ)
    else:
        arr = np.array(t[col].to_pylist(), np.float32)
        arr[(ep == episode) & (fr == frame)] = value
        new = pa.array(arr.tolist(), type=typ)
    pq.write_table(t.set_column(t.schema.get_field_index(col), col, new), c.data_parquet)


def _nan_case(name: str, col: str, dim: int, value: float, until: str, gripper: bool, ep: int = 0, frame: int = 3):
    @case("nan", name, code=(1, 2), expect=["NaN or Inf", f"episode {ep}", f"frame {frame}", col], plan_time=False, marks=(BLOCK,) if gripper else ())
    def _(c):
        if gripper:
            c.yaml(lambda r: r["stages"].update(annotate={"annotator": "gripper-events"}))
        _edit_column(c, col, ep, frame, dim, value)
        return ["run", c.cfg, "--until", until, "--quiet"]


_nan_case("NaN in the gripper state", "state", -1, np.nan, "annotate", True)
_nan_case("Inf in the gripper state", "state", -2, np.inf, "annotate", True, ep=1, frame=10)
_nan_case("NaN in an arm joint of the state", "state", 0, np.nan, "ingest", False, frame=0)
_nan_case("-Inf in the actions", "actions", 2, -np.inf, "ingest", False, ep=1, frame=5)
_nan_case("NaN in the timestamps", "timestamp", 0, np.nan, "ingest", False, frame=6)


@case("nan", "review QA on NaN state", code=(1, 2), expect=["NaN or Inf", "episode 0", "frame 3"], plan_time=False)
def _(c):
    cfg = c.ran_cfg
    c._cfg = None
    import pyarrow as pa
    import pyarrow.parquet as pq

    p = next((cfg.parent / "dataset/data").rglob("*.parquet"))
    t = pq.read_table(p)
    st = np.array(t["state"].to_pylist(), np.float32)
    st[3, -1] = np.nan
    pq.write_table(t.set_column(t.schema.get_field_index("state"), "state", pa.array(st.tolist(), type=t.schema.field("state").type)), p)
    return ["review", cfg, "--qa"]


# ============================================================================= CLI arguments: run
def _run_args(name: str, args: list[str], expect: list[str] | str):
    @case("cli run", name, expect=expect)
    def _(c):
        return ["run", c.cfg, *args]


_run_args("--workers 0", ["--workers", "0"], "--workers must be at least 1")
_run_args("--workers -1", ["--workers", "-1"], "--workers must be at least 1 (got -1)")
_run_args("--workers abc", ["--workers", "abc"], "argument --workers: invalid int value: 'abc'")
_run_args("--stage with --until", ["--stage", "masks", "--until", "pool"], "cannot be combined")
_run_args("unknown stage", ["--stage", "maskz"], "unknown stage 'maskz'")
_run_args("unknown --until stage", ["--until", "poool"], "'poool'")
_run_args("unknown executor", ["--executor", "slurm"], "argument --executor: invalid choice: 'slurm'")
_run_args("unknown flag", ["--frobnicate"], "unrecognized arguments: --frobnicate")
_run_args("malformed --episodes", ["--episodes", "a-b"], "'a-b' is not an episode index")
_run_args("fractional --episodes", ["--episodes", "1.5"], "'1.5' is not an episode index")
_run_args("negative --episodes", ["--episodes=-1"], "'-1' is not an episode index")
_run_args("open range", ["--episodes", "0-"], "'0-' is not an episode index")
_run_args("empty range", ["--episodes", "5-2"], "range '5-2' is empty")
_run_args("empty selection", ["--episodes", ","], "selects no episode")
_run_args("missing episode", ["--episodes", "0,7"], "episodes [7] are not in the dataset")
_run_args("range past the dataset", ["--episodes", "1-1000000"], "are not in the dataset")


@case("cli run", "no config argument", expect="the following arguments are required: config")
def _(c):
    return ["run"]


@case("cli run", "missing config", expect=["nope.yaml", "file not found"])
def _(c):
    return ["run", c.tmp / "nope.yaml"]


@case("cli run", "config is a folder", expect="is a folder")
def _(c):
    return ["run", c.tmp]


@case("cli", "unknown command", expect="invalid choice: 'rnu'")
def _(c):
    return ["rnu", "x.yaml"]


# ----------------------------------------------------------------------------- other commands
@case("cli status", "missing config", expect=["nope.yaml", "file not found"])
def _(c):
    return ["status", c.tmp / "nope.yaml"]


@case("cli status", "bad config", expect=["run.yaml", "horizon"])
def _(c):
    c.yaml(lambda r: r.update(horizon="x"))
    return ["status", c.cfg]


@case("cli status", "split naming a missing episode", expect="split.assign.val names episodes [5]")
def _(c):
    c.yaml(lambda r: r.update(split={"assign": {"val": [5]}}))
    return ["status", c.cfg]


@case("cli plan", "missing config", expect=["nope.yaml", "file not found"])
def _(c):
    return ["plan", c.tmp / "nope.yaml"]


@case("cli plan", "negative seconds per frame", expect="--geometry-s-per-frame")
def _(c):
    return ["plan", c.cfg, "--geometry-s-per-frame", "-1"]


@case("cli plan", "zero seconds per clip", expect="--motion-s-per-clip")
def _(c):
    return ["plan", c.cfg, "--motion-s-per-clip", "0"]


@case("cli plan", "seconds per clip not a number", expect="argument --motion-s-per-clip: invalid float value: 'fast'")
def _(c):
    return ["plan", c.cfg, "--motion-s-per-clip", "fast"]


@case("cli plan", "negative --calibrate", expect="--calibrate")
def _(c):
    return ["plan", c.cfg, "--calibrate", "-2"]


@case("cli plan", "bad config", expect=["run.yaml", "views.geometry"])
def _(c):
    c.yaml(lambda r: r["views"].update(geometry="image"))
    return ["plan", c.cfg]


@case("cli verify", "missing release", expect=["no_release", "no such release folder"])
def _(c):
    return ["verify", c.tmp / "no_release"]


@case("cli verify", "folder without a manifest", expect=["empty/manifest.json", "not a release"])
def _(c):
    (c.tmp / "empty").mkdir()
    return ["verify", c.tmp / "empty"]


@case("cli verify", "a run config instead of a release", expect=["run.yaml", "no such release folder"])
def _(c):
    return ["verify", c.cfg]


@case("cli verify", "--config missing", expect=["nope.yaml", "file not found"])
def _(c):
    return ["verify", c.rel, "--config", c.tmp / "nope.yaml"]


@case("cli verify", "--config of another run", code=1, expect=["fingerprint"])
def _(c):
    edit_yaml(c.ran_cfg, lambda r: r["stages"]["geometry"].setdefault("teacher", {}).update(seed=7))
    return ["verify", c.rel, "--config", c.ran_cfg]


@case("cli audit", "missing release", expect=["no_release", "no such release folder"])
def _(c):
    return ["audit", c.tmp / "no_release", c.cfg]


@case("cli audit", "missing config", expect=["nope.yaml", "file not found"])
def _(c):
    return ["audit", c.rel, c.tmp / "nope.yaml"]


@case("cli audit", "--rows 0", expect="--rows")
def _(c):
    return ["audit", c.rel, c.ran_cfg, "--rows", "0"]


@case("cli audit", "--rows -1", expect="--rows")
def _(c):
    return ["audit", c.rel, c.ran_cfg, "--rows", "-1"]


@case("cli audit", "negative --rtol", expect="--rtol")
def _(c):
    return ["audit", c.rel, c.ran_cfg, "--rtol", "-0.1"]


@case("cli audit", "--rtol not a number", expect="argument --rtol: invalid float value")
def _(c):
    return ["audit", c.rel, c.ran_cfg, "--rtol", "tight"]


@case("cli inspect", "episode not in the dataset", expect="episode 99 is not in the dataset")
def _(c):
    return ["inspect", c.ran_cfg, "--episode", "99", "--save", c.tmp / "x.rrd"]


@case("cli inspect", "no destination", expect="--save out.rrd, --spawn or --serve")
def _(c):
    return ["inspect", c.ran_cfg, "--episode", "0"]


@case("cli inspect", "missing target", expect=["nope.yaml", "file not found"])
def _(c):
    return ["inspect", c.tmp / "nope.yaml", "--episode", "0", "--save", c.tmp / "x.rrd"]


@case("cli inspect", "release without --config", expect="pass --config RUN_CONFIG too")
def _(c):
    return ["inspect", c.rel, "--episode", "0", "--save", c.tmp / "x.rrd"]


@case("cli inspect", "episode not a number", expect="argument --episode: invalid int value: 'first'")
def _(c):
    return ["inspect", c.ran_cfg, "--episode", "first", "--save", c.tmp / "x.rrd"]


@case("cli inspect", "unknown scope", expect="argument --scope: invalid choice: 'atom'")
def _(c):
    return ["inspect", c.ran_cfg, "--episode", "0", "--scope", "atom", "--save", c.tmp / "x.rrd"]


@case("cli inspect", "missing ground truth", expect=["none.json"])
def _(c):
    return ["inspect", c.ran_cfg, "--episode", "0", "--ground-truth", c.tmp / "none.json", "--save", c.tmp / "x.rrd"]


@case("cli inspect", "ground truth not JSON", expect=["bad_gt.json"])
def _(c):
    (c.tmp / "bad_gt.json").write_text("{")
    return ["inspect", c.ran_cfg, "--episode", "0", "--ground-truth", c.tmp / "bad_gt.json", "--save", c.tmp / "x.rrd"]


@case("cli inspect", "--save under a file", expect=["blocker", "cannot write there"])
def _(c):
    (c.tmp / "blocker").write_text("x")
    return ["inspect", c.ran_cfg, "--episode", "0", "--save", c.tmp / "blocker/x.rrd"]


@case("cli inspect", "stage has not run", expect=["episode 0", "has not run"])
def _(c):
    return ["inspect", c.cfg, "--episode", "0", "--save", c.tmp / "x.rrd"]


def _review_case(name: str, args: list[str], expect, needs_review_file: bool = True, code=2):
    @case("cli review", name, expect=expect, code=code)
    def _(c):
        if needs_review_file:
            edit_yaml(c.ran_cfg, lambda r: r["stages"]["annotate"].update(review="review.json"))
        return ["review", c.ran_cfg, *args]


_review_case("decision for a missing episode", ["--episode", "99", "--accept"], ["episode 99"])
_review_case("edit starts not numbers", ["--episode", "0", "--edit-starts", "a,b,c"], ["--edit-starts", "'a'"])
_review_case("edit starts unsorted", ["--episode", "0", "--edit-starts", "0,30,20"], ["--edit-starts", "30"])
_review_case("edit starts past the episode", ["--episode", "0", "--edit-starts", "0,12,999"], ["--edit-starts", "999", "episode 0"])
_review_case("edit starts of the wrong count", ["--episode", "0", "--edit-starts", "0,12"], ["episode 0", "3 subtasks"])
_review_case("edit entities without edit starts", ["--episode", "0", "--accept", "--edit-entities", "bowl"], ["--edit-entities"])
_review_case("edit entity unknown", ["--episode", "0", "--edit-starts", "0,12,28", "--edit-entities", "bowl;bowl,plate;spoon"], ["spoon"])
_review_case("decision without an episode", ["--accept"], "need --episode N")
_review_case("accept and reject together", ["--episode", "0", "--accept", "--reject"], "not allowed with argument")
_review_case("decision without a review file", ["--episode", "0", "--accept"], "names no review file", needs_review_file=False)
_review_case("QA with a missing ground truth", ["--qa", "--ground-truth", "/nonexistent/gt.json"], ["gt.json"], needs_review_file=False)
_review_case("negative tolerance", ["--qa", "--tolerance", "-1"], ["--tolerance"], needs_review_file=False)
_review_case("episode not in the dataset", ["--episode", "99"], ["episode 99"], needs_review_file=False)


@case("cli review", "no annotate stage", expect="no `stages.annotate` to review")
def _(c):
    edit_yaml(c.ran_cfg, lambda r: r["stages"].pop("annotate"))
    return ["review", c.ran_cfg]


@case("cli review", "QA with a ground truth that is not JSON", expect=["gt.json"])
def _(c):
    (c.tmp / "gt.json").write_text("[")
    return ["review", c.ran_cfg, "--qa", "--ground-truth", c.tmp / "gt.json"]


@case("cli manifest", "check a missing file", expect=["nope.yaml", "file not found"])
def _(c):
    return ["manifest", "check", c.tmp / "nope.yaml"]


@case("cli manifest", "check a binary file", expect=["blob.yaml", "not a text file"])
def _(c):
    (c.tmp / "blob.yaml").write_bytes(b"\x00\x01\xff")
    return ["manifest", "check", c.tmp / "blob.yaml"]


@case("cli manifest", "check a folder", expect="is a folder")
def _(c):
    return ["manifest", "check", c.tmp]


@case("cli manifest", "check against a missing dataset", expect=["nowhere"])
def _(c):
    return ["manifest", "check", c.dir / "tasks.yaml", "--dataset", c.tmp / "nowhere"]


@case("cli manifest", "from-bddl of a missing file", expect=["missing.bddl"])
def _(c):
    return ["manifest", "from-bddl", c.tmp / "missing.bddl", "-o", c.tmp / "m.yaml"]


@case("cli manifest", "from-bddl of a file that is not BDDL", expect=["junk.bddl"])
def _(c):
    (c.tmp / "junk.bddl").write_text("(define (problem")
    return ["manifest", "from-bddl", c.tmp / "junk.bddl", "-o", c.tmp / "m.yaml"]


@case("cli manifest", "from-bddl of an empty folder", expect=["bddl_empty"])
def _(c):
    (c.tmp / "bddl_empty").mkdir()
    return ["manifest", "from-bddl", c.tmp / "bddl_empty", "-o", c.tmp / "m.yaml"]


@case("cli manifest", "instantiate without --dataset", expect="the following arguments are required: --dataset")
def _(c):
    return ["manifest", "instantiate", c.dir / "tasks.yaml", "-o", c.tmp / "m.yaml"]


@case("cli manifest", "instantiate against a missing dataset", expect=["nowhere"])
def _(c):
    return ["manifest", "instantiate", c.dir / "tasks.yaml", "--dataset", c.tmp / "nowhere", "-o", c.tmp / "m.yaml"]


@case("cli export", "missing release", expect=["no_release"])
def _(c):
    return ["export", "lerobot", c.tmp / "no_release", "--dataset", c.dir / "dataset", "--out", c.tmp / "x"]


@case("cli export", "--out exists", expect=["x: already exists"])
def _(c):
    (c.tmp / "x").mkdir()
    return ["export", "lerobot", c.rel, "--dataset", c.ran_cfg.parent / "dataset", "--out", c.tmp / "x"]


@case("cli export", "missing dataset", expect=["nowhere"])
def _(c):
    return ["export", "lerobot", c.rel, "--dataset", c.tmp / "nowhere", "--out", c.tmp / "x"]


@case("cli export", "dataset of another release", expect=["dataset"])
def _(c):
    edit_json(c.ran_cfg.parent / "dataset/meta/info.json", lambda i: i.update(total_episodes=5))
    return ["export", "lerobot", c.rel, "--dataset", c.ran_cfg.parent / "dataset", "--out", c.tmp / "x"]


@case("cli export", "unknown kind", expect="invalid choice: 'rlds'")
def _(c):
    return ["export", "rlds", c.tmp, "--dataset", c.tmp, "--out", c.tmp / "x"]


def _mcap_config(c: Ctx, **over) -> Path:
    cfg = {"recordings": "rec", "output": "lerobot", "fps": 10, "task": "pick up the banana",
           "cameras": {"image": {"topic": "/camera/image/compressed"}},
           "state": {"topic": "/joint_states", "joints": ["j1", "j2"]}} | over
    p = c.tmp / "convert.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


@case("cli convert", "missing config", expect=["nope.yaml", "file not found"])
def _(c):
    return ["convert", "mcap", c.tmp / "nope.yaml"]


@case("cli convert", "missing recordings", expect=["rec"])
def _(c):
    return ["convert", "mcap", _mcap_config(c)]


@case("cli convert", "fps 0", expect="fps")
def _(c):
    return ["convert", "mcap", _mcap_config(c, fps=0)]


@case("cli convert", "unknown key", expect="topics: unknown key")
def _(c):
    return ["convert", "mcap", _mcap_config(c, topics=[])]


@case("cli convert", "no cameras", expect="cameras")
def _(c):
    return ["convert", "mcap", _mcap_config(c, cameras={})]


@case("cli convert", "state without joints", expect="state.joints")
def _(c):
    return ["convert", "mcap", _mcap_config(c, state={"topic": "/joint_states", "joints": []})]


@case("cli convert", "actions from a topic without one", expect="source 'topic' needs")
def _(c):
    return ["convert", "mcap", _mcap_config(c, actions={"source": "topic"})]


@case("cli convert", "empty recordings folder", expect=["rec"])
def _(c):
    (c.tmp / "rec").mkdir()
    return ["convert", "mcap", _mcap_config(c)]


@case("cli convert", "garbage mcap", expect=["broken.mcap", "no recording could be converted"])
def _(c):
    (c.tmp / "rec").mkdir()
    (c.tmp / "rec/broken.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 64)
    return ["convert", "mcap", _mcap_config(c)]


@case("cli convert", "empty mcap", expect=["empty.mcap", "no recording could be converted"])
def _(c):
    (c.tmp / "rec").mkdir()
    (c.tmp / "rec/empty.mcap").write_bytes(b"")
    return ["convert", "mcap", _mcap_config(c)]


@case("cli convert", "output under a file", expect=["blocker", "cannot be written here"])
def _(c):
    from .mcap_writers import write_ros2

    write_ros2(c.tmp / "rec/a.mcap")
    (c.tmp / "blocker").write_text("x")
    from .mcap_writers import JOINTS

    return ["convert", "mcap", _mcap_config(c, output="blocker/lerobot", state={"topic": "/joint_states", "joints": JOINTS})]


@case("cli demo", "--size 0", expect="--size must be at least 32 pixels (got 0)")
def _(c):
    return ["demo", c.tmp / "d", "--kind", "synthetic", "--size", "0"]


@case("cli demo", "--size too small for the encoder", expect="--size must be at least 32 pixels (got 16)")
def _(c):
    return ["demo", c.tmp / "d", "--kind", "synthetic", "--size", "16"]


@case("cli demo", "--episodes-per-task 0", expect="--episodes-per-task must be at least 1")
def _(c):
    return ["demo", c.tmp / "d", "--kind", "synthetic", "--episodes-per-task", "0"]


@case("cli demo", "--max-frames 0", expect="--max-frames must be at least 2")
def _(c):
    return ["demo", c.tmp / "d", "--max-frames", "0"]


@case("cli demo", "unknown kind", expect="argument --kind: invalid choice: 'mujoco'")
def _(c):
    return ["demo", c.tmp / "d", "--kind", "mujoco"]


# ============================================================================= tampered releases
def _rel_case(name: str, breaker, expect, code=1, cmd="verify"):
    @case("release", name, code=code, expect=expect)
    def _(c):
        breaker(c.rel)
        if cmd == "verify":
            return ["verify", c.rel]
        if cmd == "audit":
            return ["audit", c.rel, c.ran_cfg]
        return ["export", "lerobot", c.rel, "--dataset", c.ran_cfg.parent / "dataset", "--out", c.tmp / "exported"]


def _flip(p: Path) -> None:
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0x01
    p.write_bytes(bytes(data))


def _shard(rel: Path, family: str = "geometry_full") -> Path:
    return rel / f"shards/{family}-00000.npy"


_rel_case("changed shard byte", lambda r: _flip(_shard(r)), ["geometry_full-00000.npy", "SHA-256"])
_rel_case("missing shard", lambda r: _shard(r, "motion_subtask").unlink(), ["motion_subtask-00000.npy"])
_rel_case("renamed shard", lambda r: _shard(r).rename(r / "shards/geometry_full-00009.npy"), ["geometry_full-00000.npy", "geometry_full-00009.npy"])
_rel_case("extra file", lambda r: (r / "notes.txt").write_text("mine"), ["notes.txt"])
_rel_case("extra shard", lambda r: shutil.copyfile(_shard(r), r / "shards/geometry_full-00001.npy"), ["geometry_full-00001.npy"])
_rel_case("truncated shard", lambda r: _shard(r, "motion_full").write_bytes(_shard(r, "motion_full").read_bytes()[:-100]), ["motion_full-00000.npy"])
_rel_case("edited manifest", lambda r: edit_json(r / "manifest.json", lambda m: m["counts"]["geometry"].update(full=m["counts"]["geometry"]["full"] + 1)), ["manifest digest"])
_rel_case("wrong schema version", lambda r: edit_json(r / "manifest.json", lambda m: m.update(schema_version=m.get("schema_version", 1) + 99 if isinstance(m.get("schema_version"), int) else "focal-prep/release@99")), ["schema"])
_rel_case("manifest not JSON", lambda r: (r / "manifest.json").write_text('{"shards": ['), ["manifest.json"], code=(1, 2))
_rel_case("manifest missing", lambda r: (r / "manifest.json").unlink(), ["manifest.json"], code=(1, 2))
_rel_case("manifest is a list", lambda r: (r / "manifest.json").write_text("[]"), ["manifest.json"], code=(1, 2))
_rel_case("rows table corrupt", lambda r: (r / "rows.parquet").write_bytes(b"PAR1 not really PAR1"), ["rows.parquet"])
_rel_case("statistics corrupt", lambda r: (r / "stats.npz").write_bytes(b"PK\x03\x04 broken"), ["stats.npz"])
_rel_case("shard replaced by a folder", lambda r: (_shard(r).unlink(), _shard(r).mkdir()), ["geometry_full-00000.npy"])
_rel_case("audit of a release without a manifest", lambda r: (r / "manifest.json").unlink(), ["manifest.json"], code=(1, 2), cmd="audit")
_rel_case("export of a changed shard", lambda r: _flip(_shard(r, "geometry_subtask")), ["geometry_subtask-00000.npy"], code=(1, 2), cmd="export")
_rel_case("export of a release with a corrupt rows table", lambda r: (r / "rows.parquet").write_bytes(b"junk"), ["rows.parquet"], code=(1, 2), cmd="export")


# ============================================================================= the tests
@pytest.mark.parametrize("cid", list(CASES))
def test_bad_input(cid, ctx, capsys):
    c = CASES[cid]
    argv = c.breaker(ctx)
    if argv is None:
        argv = ["run", ctx.cfg]
    code, text = run_cli(capsys, *argv)
    codes = c.code if isinstance(c.code, tuple) else (c.code,)
    assert code in codes, (code, text)
    for e in c.expect:
        assert e in text, (e, text)
    plan_time = c.plan_time if c.plan_time is not None else (code == 2 and argv and argv[0] == "run")
    if plan_time and ctx._cfg is not None:
        assert unit_folders(ctx.dir / "out") == [], "a unit ran before the error"


def test_the_corpus_is_large():
    kinds: dict[str, int] = {}
    for c in CASES.values():
        kinds[c.kind] = kinds.get(c.kind, 0) + 1
    assert len(CASES) >= 110, kinds



# ============================================================================= other checks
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


def test_bad_episodes_fail_their_units_with_names_and_the_rest_runs(demo_copy, capsys):
    cfg_path = demo_copy()
    edit_json(cfg_path.with_name("ground_truth.json"), lambda d: d["episodes"]["1"][1].update(start=0))
    code, text = run_cli(capsys, "run", cfg_path, "--until", "annotate", "--quiet")
    assert code == 1 and "FAILED annotate ep_000001" in text and "episode 1" in text and "backwards" in text
    assert "annotate: 1 ran" in text


def test_a_warning_is_printed_once(demo_copy, capfd):
    """lerobot's import calls logging.debug(), which installs a root handler: the focal_prep
    logger must not also propagate to it (every warning was printed twice)."""
    import logging

    logging.getLogger().addHandler(logging.StreamHandler())  # what logging.basicConfig() leaves behind
    try:
        cfg_path = demo_copy(on_bad_episode="exclude")
        edit_json(cfg_path.with_name("ground_truth.json"), lambda d: d["episodes"]["1"][1].update(start=0))
        assert main(["run", str(cfg_path), "--until", "annotate", "--quiet"]) == 0
    finally:
        logging.getLogger().handlers.pop()
    err = capfd.readouterr().err
    assert err.count("episode excluded") == 1, err
