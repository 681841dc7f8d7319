"""Shared fixtures: small datasets made by the tests themselves (nothing is downloaded)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from focal_prep.demo import synthetic  # noqa: E402

from .lerobot_layouts import write_layout  # noqa: E402

SIZE = 64


@pytest.fixture(scope="session")
def demo_src(tmp_path_factory) -> Path:
    """A synthetic demo (v3.0 written by lerobot): 1 episode per task, 64 px."""
    return synthetic.make_synthetic_demo(tmp_path_factory.mktemp("demo") / "demo", episodes_per_task=1, size=SIZE, seed=3)


def copy_demo(src: Path, dst: Path, **overrides) -> Path:
    """A private copy of the demo with its run config edited (stage overrides merged)."""
    shutil.copytree(src, dst)
    cfg = yaml.safe_load((dst / "run.yaml").read_text())
    for key, val in overrides.items():
        node = cfg
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = val
    (dst / "run.yaml").write_text(yaml.safe_dump(cfg))
    return dst / "run.yaml"


@pytest.fixture()
def demo_copy(demo_src, tmp_path):
    def make(**overrides) -> Path:
        return copy_demo(demo_src, tmp_path / "demo", **overrides)

    return make


@pytest.fixture(scope="session")
def demo_release(demo_src, tmp_path_factory) -> tuple[Path, Path]:
    """(run config, release folder) of the full pipeline on the demo."""
    from focal_prep.config import load_run_config
    from focal_prep.engine import build_plan, run_plan

    cfg_path = copy_demo(demo_src, tmp_path_factory.mktemp("rel") / "demo", **{"stages.geometry.audit.rows": [[0, 5], [1, 0]], "stages.motion.audit.rows": [[0, 5]]})
    cfg = load_run_config(cfg_path)
    report = run_plan(build_plan(cfg), progress=False)
    assert report.ok, report.describe()
    return cfg_path, cfg.path(cfg.output_root) / "releases" / "synthetic-demo" / "1"


def episodes_for_layouts(n_frames: int = 12, size: int = 32) -> list[dict]:
    rng = np.random.default_rng(0)
    out = []
    for task in synthetic.TASKS:
        frames, _ = synthetic._script(task, rng)
        frames = frames[:n_frames]
        r = synthetic.render_episode(frames, size)
        st, act = synthetic.state_actions(frames)
        out.append({"task": task, "image": r["image"], "wrist_image": r["wrist_image"], "state": st, "actions": act})
    return out


@pytest.fixture(scope="session")
def layout_episodes() -> list[dict]:
    return episodes_for_layouts()


@pytest.fixture()
def v20_dataset(tmp_path, layout_episodes) -> Path:
    return write_layout(tmp_path / "v20", "v2.0", layout_episodes)


@pytest.fixture()
def v21_dataset(tmp_path, layout_episodes) -> Path:
    return write_layout(tmp_path / "v21", "v2.1", layout_episodes)
