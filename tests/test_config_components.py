"""Pluggable components (issue 11, item 5): one config class per backend, discriminated unions
built from one registry per component kind, the flat YAML form and the old nested one, and the
central plan-time check for a missing optional dependency."""

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from pydantic import Field

from focal_prep import components
from focal_prep.cli import main
from focal_prep.components import Backend, ComponentParams, Registry, require_installed
from focal_prep.config import ANNOTATORS, COMPONENTS, GEOMETRY_TEACHERS, MASK_SOURCES, MOTION_TEACHERS, load_run_config
from focal_prep.errors import ConfigError
from focal_prep.hashing import sha256_json

BASE = {"dataset": {"root": "data"}, "views": {"geometry": ["image"], "motion": "image"}, "output_root": "out"}
REPO = Path(__file__).resolve().parents[1]


def write(tmp_path: Path, stages: dict, name: str = "run.yaml") -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump({**BASE, "stages": stages}))
    return p


def config_error(path: Path) -> str:
    with pytest.raises(ConfigError) as e:
        load_run_config(path)
    return str(e.value)


# ----------------------------------------------------------------------------- unknown names, field errors


@pytest.mark.parametrize("stages, field, registry, bad", [
    ({"masks": {"source": "samm3"}}, "stages.masks.source", MASK_SOURCES, "samm3"),
    ({"annotate": {"annotator": "vlmm"}}, "stages.annotate.annotator", ANNOTATORS, "vlmm"),
    ({"geometry": {"teacher": {"kind": "vgt"}}}, "stages.geometry.teacher.kind", GEOMETRY_TEACHERS, "vgt"),
    ({"motion": {"teacher": {"kind": "t4w"}}}, "stages.motion.teacher.kind", MOTION_TEACHERS, "t4w"),
])
def test_an_unknown_backend_is_one_line_naming_file_field_and_the_valid_names(tmp_path, stages, field, registry, bad):
    p = write(tmp_path, stages)
    assert config_error(p) == f"{p}: {field}: unknown {registry.what} {bad!r} (one of: {', '.join(registry.names)})"


def test_the_cli_shows_it_as_one_line(tmp_path, capsys):
    p = write(tmp_path, {"masks": {"source": "samm3"}})
    assert main(["run", str(p), "--dry-run"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(p) in err and "stages.masks.source: unknown mask source 'samm3'" in err and "sim" in err


def test_field_errors_point_at_the_flat_key_not_the_union_tag(tmp_path):
    assert config_error(write(tmp_path, {"masks": {"source": "sim"}})).endswith(": stages.masks.sidecar: Field required")
    msg = config_error(write(tmp_path, {"geometry": {"teacher": {"kind": "vggt", "checkpoint": "m.pt", "seed": 1}}}))
    assert msg.endswith("stages.geometry.teacher.seed: unknown key for geometry teacher 'vggt' (a field of 'patch-stats-reference')")
    msg = config_error(write(tmp_path, {"annotate": {"annotator": "gripper-events", "path": "gt.json"}}))
    assert msg.endswith("stages.annotate.path: unknown key for annotator 'gripper-events' (a field of 'manual', 'sim-events')")
    msg = config_error(write(tmp_path, {"motion": {"teacher": {"kind": "track4world", "repo": "r"}}}))
    assert "(2 errors)" in msg and "stages.motion.teacher.checkpoint: Field required" in msg and "stages.motion.teacher.da3_snapshot: Field required" in msg


# ----------------------------------------------------------------------------- flat and nested forms

FLAT_AND_NESTED = {
    "sim": ({"masks": {"source": "sim", "sidecar": "sc", "near_full_fraction": 0.8}},
            {"masks": {"source": "sim", "sim": {"sidecar": "sc"}, "near_full_fraction": 0.8}}),
    "replay": ({"masks": {"source": "replay", "format": "robomimic-hdf5", "path": "d.hdf5", "cameras": {"image": "agentview"}, "entities": {"cube": ["cubeA_"]}}},
               {"masks": {"source": "replay", "replay": {"format": "robomimic-hdf5", "path": "d.hdf5", "cameras": {"image": "agentview"}, "entities": {"cube": ["cubeA_"]}},
                          "sim": {"sidecar": "unused"}}}),  # another source's block: accepted and unused, as before
    "grounded-sam2": ({"masks": {"source": "grounded-sam2", "detector": "d", "segmenter": "s", "near_full_fraction": 0.95}},
                      {"masks": {"source": "grounded-sam2", "grounded_sam2": {"detector": "d", "segmenter": "s", "near_full_fraction": 0.95}}}),
    "manual": ({"annotate": {"annotator": "manual", "path": "gt.json", "review_state": "accepted"}},
               {"annotate": {"annotator": "manual", "manual": {"path": "gt.json"}, "review_state": "accepted"}}),
    "gripper-events": ({"annotate": {"annotator": "gripper-events", "state_key": "observation.state", "gripper_dims": [-1]}},
                       {"annotate": {"annotator": "gripper-events", "gripper_events": {"state_key": "observation.state", "gripper_dims": [-1]}}}),
    "vlm": ({"annotate": {"annotator": "vlm", "model": "m", "base_url": "http://127.0.0.1:9/v1", "views": ["image"], "review": "r.json"}},
            {"annotate": {"annotator": "vlm", "vlm": {"model": "m", "base_url": "http://127.0.0.1:9/v1", "views": ["image"]}, "review": "r.json"}}),
}


@pytest.mark.parametrize("backend", sorted(FLAT_AND_NESTED))
def test_the_old_nested_form_resolves_to_the_flat_one(tmp_path, backend):
    flat, nested = FLAT_AND_NESTED[backend]
    a, b = load_run_config(write(tmp_path, flat, "flat.yaml")), load_run_config(write(tmp_path, nested, "nested.yaml"))
    assert a.stages == b.stages and a.resolved() == b.resolved()
    stage = next(iter(flat))
    assert getattr(a.stages, stage).own_params() == getattr(b.stages, stage).own_params()


def test_a_legacy_block_that_disagrees_with_the_flat_field_is_an_error(tmp_path):
    msg = config_error(write(tmp_path, {"masks": {"source": "grounded-sam2", "near_full_fraction": 0.8,
                                                  "grounded_sam2": {"detector": "d", "segmenter": "s", "near_full_fraction": 0.95}}}))
    assert "stages.masks:" in msg and "near_full_fraction given both" in msg


def test_flat_and_nested_demo_configs_plan_the_same_fingerprints(demo_copy):
    """Stage.params (and so every unit's fingerprint) are equal for equal meaning."""
    from focal_prep.engine import build_plan

    flat = demo_copy()
    raw = yaml.safe_load(flat.read_text())
    assert raw["stages"]["masks"] == {"source": "sim", "sidecar": "sidecar"} and raw["stages"]["annotate"] == {"annotator": "manual", "path": "ground_truth.json"}
    raw["stages"]["masks"] = {"source": "sim", "sim": {"sidecar": "sidecar"}}
    raw["stages"]["annotate"] = {"annotator": "manual", "manual": {"path": "ground_truth.json"}}
    nested = flat.with_name("nested.yaml")
    nested.write_text(yaml.safe_dump(raw))
    pa, pb = build_plan(load_run_config(flat)), build_plan(load_run_config(nested))
    fps = lambda plan: {s: [u.fingerprint for u in us] for s, us in plan.units.items()}  # noqa: E731
    assert fps(pa) == fps(pb) and len(fps(pa)["masks"]) == 2


def test_every_shipped_config_is_in_the_flat_form():
    for path in sorted((REPO / "manifests").rglob("*.yaml")):
        raw = yaml.safe_load(path.read_text())
        if "stages" not in raw:
            continue
        for stage, registry in (("masks", MASK_SOURCES), ("annotate", ANNOTATORS)):
            block = raw["stages"].get(stage) or {}
            assert not set(block) & set(registry.legacy_blocks), (path, stage)
        load_run_config(path)


# ----------------------------------------------------------------------------- registries


def test_each_backend_config_holds_only_its_own_fields():
    from focal_prep.config import SimMaskParams, VGGTTeacherParams

    assert set(SimMaskParams.model_fields) == {"source", "near_full_fraction", "sidecar", "resources"}
    assert set(VGGTTeacherParams.model_fields) == {"kind", "mode", "batch_frames", "prepare_workers", "checkpoint", "dtype", "device", "resize", "resources"}
    assert SimMaskParams(sidecar=Path("s")).own_params() == {"sidecar": "s"}
    for registry in COMPONENTS:
        for name, b in registry.backends.items():
            assert b.params.model_fields[registry.discriminator].default == name
            assert importlib.util.find_spec(b.module) is not None, b.impl  # the implementation's module exists


def test_a_registry_refuses_a_config_class_without_its_discriminator():
    class Widget(ComponentParams):
        size: int = 1

    with pytest.raises(TypeError, match="needs `kind: Literal"):
        Registry("widget", "kind", {"w": Backend(Widget, "nowhere:Widget")})


def test_importing_the_config_imports_no_backend():
    code = ("import sys, focal_prep.config as c; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'transformers', 'mujoco', 'cv2', 'numpy') "
            "or m.startswith(('focal_prep.masks', 'focal_prep.annotators', 'focal_prep.teachers'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    assert out.stdout.strip() == "[]", out.stdout


def test_no_if_elif_on_a_backend_name():
    names = "|".join(re.escape(n) for r in COMPONENTS for n in r.backends)
    field = r"\b(source|annotator|kind)\b[\w.'\"\]\)]*"  # p.source, cfg["kind"], getattr(p, "kind")
    pattern = re.compile(rf"""{field}\s*(==|!=|\bnot in\b|\bin\b)\s*[\(\[\{{]?\s*["']({names})["']|["']({names})["']\s*(==|!=)\s*[\w.]*\b(source|annotator|kind)\b""")
    hits = [f"{f.relative_to(REPO)}:{i}: {line.strip()}" for f in (REPO / "focal_prep").rglob("*.py")
            for i, line in enumerate(f.read_text().splitlines(), 1) if pattern.search(line)]
    assert not hits, hits


# ----------------------------------------------------------------------------- missing extras


def _without(monkeypatch, *modules):
    real = importlib.util.find_spec
    monkeypatch.setattr(components.importlib.util, "find_spec", lambda name, *a: None if name in modules else real(name, *a))


def test_a_missing_extra_is_named_at_plan_time_before_anything_runs(demo_copy, capsys, monkeypatch):
    cfg_path = demo_copy(**{"stages.masks": {"source": "sam3", "model": "models/sam3"}})
    _without(monkeypatch, "transformers")
    assert main(["run", str(cfg_path)]) == 2
    err = capsys.readouterr().err
    assert "stages.masks.source: mask source 'sam3' needs transformers, which is not installed: pip install 'focal-prep[segment]'" in err
    assert not list((cfg_path.parent / "out" / "cache").rglob("record.json"))  # nothing computed


@pytest.mark.parametrize("field, registry, params, missing, extra", [
    ("stages.masks.source", MASK_SOURCES, {"source": "replay", "format": "robomimic-hdf5", "path": "x", "cameras": {}, "entities": {}}, "mujoco", "replay"),
    ("stages.annotate.annotator", ANNOTATORS, {"annotator": "vlm", "backend": "transformers", "model": "m", "views": ["image"]}, "transformers", "vlm"),
    ("stages.annotate.annotator", ANNOTATORS, {"annotator": "vlm", "model": "m", "base_url": "http://127.0.0.1:9/v1", "views": ["image"]}, "openai", "vlm"),
])
def test_the_missing_module_and_its_extra(monkeypatch, field, registry, params, missing, extra):
    from pydantic import TypeAdapter

    p = TypeAdapter(registry.field_type()).validate_python(params)
    require_installed(field, registry, p)  # installed here
    _without(monkeypatch, missing)
    with pytest.raises(ConfigError) as e:
        require_installed(field, registry, p)
    assert str(e.value).startswith(f"{field}: {registry.what} {p.model_dump()[registry.discriminator]!r} needs {missing}")
    assert f"pip install 'focal-prep[{extra}]'" in str(e.value)


def test_the_vggt_hint_says_it_comes_from_git(monkeypatch):
    from focal_prep.config import VGGTTeacherParams

    _without(monkeypatch, "vggt")
    with pytest.raises(ConfigError, match=r"needs vggt, .*focal-prep\[vggt\].*git source"):
        require_installed("stages.geometry.teacher.kind", GEOMETRY_TEACHERS, VGGTTeacherParams(checkpoint=Path("m.pt")))
    assert MOTION_TEACHERS["track4world"].extra is None  # imported from its checkout (`repo:`), checked by its adapter


def test_a_new_backend_is_one_config_class_and_one_registry_line(monkeypatch):
    from typing import Literal

    from pydantic import TypeAdapter

    class GadgetParams(ComponentParams):
        kind: Literal["gadget"] = "gadget"
        gain: float = Field(1.0, gt=0)

    gadgets = Registry("gadget", "kind", {"gadget": Backend(GadgetParams, "focal_prep.masks.none:NoMaskSource", extra="gadget", needs=("no_such_module_xyz",))},
                       default="gadget")
    p = TypeAdapter(gadgets.field_type()).validate_python({"gain": 2})
    assert p == GadgetParams(gain=2) and gadgets.implementation(p).__name__ == "NoMaskSource"
    with pytest.raises(ConfigError, match=r"^stages.gadget: gadget 'gadget' needs no_such_module_xyz, which is not installed: pip install 'focal-prep\[gadget\]'$"):
        require_installed("stages.gadget", gadgets, p)
    assert sha256_json(p.own_params()) == sha256_json({"gain": 2.0})
