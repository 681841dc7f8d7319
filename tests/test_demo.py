"""The shipped demo instance: it is what the generator makes, and its configs are valid."""

import json
from pathlib import Path

import numpy as np
import yaml

from focal_prep.config import TaskManifest, load_run_config
from focal_prep.demo import synthetic
from focal_prep.sources import open_source

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "demo" / "synthetic"


def test_shipped_instance_regenerates(tmp_path):
    meta = json.loads((SHIPPED / "sidecar/meta.json").read_text())
    g = meta["generator"]
    out = synthetic.make_synthetic_demo(tmp_path / "regen", g["episodes_per_task"], g["size"], g["seed"], write_config=False)
    assert (out / "ground_truth.json").read_bytes() == (SHIPPED / "ground_truth.json").read_bytes()
    for p in sorted((SHIPPED / "sidecar").iterdir()):
        assert (out / "sidecar" / p.name).read_bytes() == p.read_bytes(), p.name  # lossless masks: bit-identical
    a, b = open_source(out / "dataset"), open_source(SHIPPED / "dataset")
    ea, eb = a.episodes(), b.episodes()
    assert [e.length for e in ea] == [e.length for e in eb] and [e.task for e in ea] == [e.task for e in eb]
    fa, fb = a.frames(ea[0], "image"), b.frames(eb[0], "image")
    assert np.abs(fa.astype(int) - fb).mean() < 1.0  # video is lossy; the encoder may differ across machines


def test_shipped_configs_are_valid_and_in_sync():
    cfg = load_run_config(ROOT / "manifests/demo/synthetic.yaml")
    assert cfg.path(cfg.dataset.root) == SHIPPED / "dataset"
    man = TaskManifest.model_validate(yaml.safe_load((ROOT / "manifests/demo/synthetic_tasks.yaml").read_text()))
    assert man == TaskManifest.model_validate(synthetic.task_manifest())
