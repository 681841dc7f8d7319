"""focal-prep plan: a cost plan from metadata only (a LIBERO-sized v2.0 index with no data files)."""

import json
from pathlib import Path

import pytest
import yaml

from focal_prep.cli import main
from focal_prep.config import load_run_config
from focal_prep.costplan import clips_of, estimate, plan_cost, read_metadata, vggt_anchor_s
from focal_prep.errors import DataError

LIBERO_EPISODES, LIBERO_FRAMES = 1693, 273465


def write_libero_sized_metadata(root: Path, episodes: int = LIBERO_EPISODES, frames: int = LIBERO_FRAMES, tasks: int = 40) -> Path:
    """meta/info.json + meta/episodes.jsonl of openpi's LIBERO shape; no data or video files."""
    (root / "meta").mkdir(parents=True)
    base, extra = divmod(frames, episodes)
    img = {"dtype": "image", "shape": [256, 256, 3], "names": ["height", "width", "channel"]}
    info = {"codebase_version": "v2.0", "robot_type": "panda", "fps": 10, "total_episodes": episodes, "total_frames": frames,
            "total_tasks": tasks, "chunks_size": 1000, "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "features": {"image": img, "wrist_image": img, "state": {"dtype": "float32", "shape": [8], "names": ["state"]},
                         "actions": {"dtype": "float32", "shape": [7], "names": ["actions"]}}}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    lines = [json.dumps({"episode_index": e, "tasks": [f"libero task {e % tasks}"], "length": base + (e < extra)}) for e in range(episodes)]
    (root / "meta" / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    return root


def libero_config(tmp_path: Path, **extra) -> Path:
    ds = write_libero_sized_metadata(tmp_path / "libero")
    tasks = {"tasks": [{"task": f"libero task {i}", "entities": ["object_1", "target_1"],
                        "subtasks": [{"description": "pick", "entities": ["object_1"]}, {"description": "place", "entities": ["object_1", "target_1"]}]} for i in range(40)]}
    (tmp_path / "tasks.yaml").write_text(yaml.safe_dump(tasks))
    cfg = {"dataset": {"root": "libero", "repo_id": "physical-intelligence/libero"}, "tasks": "tasks.yaml",
           "views": {"geometry": ["image", "wrist_image"], "motion": "image"}, "output_root": "out", **extra}
    (tmp_path / "libero.yaml").write_text(yaml.safe_dump(cfg))
    return tmp_path / "libero.yaml"


def test_libero_sized_plan_from_metadata_only(tmp_path, capsys):
    cfg_path = libero_config(tmp_path)
    assert not (tmp_path / "libero" / "data").exists()  # nothing but metadata
    assert main(["plan", str(cfg_path), "--json"]) == 0
    plan = json.loads(capsys.readouterr().out)
    assert plan["dataset"]["episodes"] == LIBERO_EPISODES and plan["dataset"]["frames"] == LIBERO_FRAMES
    assert plan["teacher_calls"]["geometry"]["calls"] == LIBERO_FRAMES
    assert plan["teacher_calls"]["motion"]["calls"] == LIBERO_FRAMES - 10 * LIBERO_EPISODES  # H=10: the last 10 anchors have no clip
    assert plan["time"]["geometry"]["hours"] == pytest.approx(LIBERO_FRAMES * 0.05 / 3600)
    assert plan["time"]["motion"]["hours"] == pytest.approx((LIBERO_FRAMES - 16930) * 1.0 / 3600)
    assert plan["time"]["gpu_hours"] == pytest.approx(plan["time"]["geometry"]["hours"] + plan["time"]["motion"]["hours"])
    assert plan["release_bytes"]["shards"] == LIBERO_FRAMES * 3 * (2048 + 256) * 4
    assert plan["cache_bytes"]["geometry_atom_sums"] == LIBERO_FRAMES * 2 * 4 * 2049 * 4
    assert plan["cache_bytes"]["masks_bitpacked_upper_bound"] == LIBERO_FRAMES * 2 * 2 * (256 * 256 // 8)  # 2 entities, 2 views
    assert plan["vlm_requests"]["requests"] == 0
    assert main(["plan", str(cfg_path)]) == 0
    text = capsys.readouterr().out
    assert "1,693 episodes, 273,465 frames" in text and "GPU-hours" in text and "4 atoms" in text


def test_overrides_from_the_config_and_flags(tmp_path, capsys):
    cfg_path = libero_config(tmp_path, cost={"geometry_s_per_frame": 0.1, "motion_s_per_clip": 2.0, "atoms_per_view": 2})
    cfg = load_run_config(cfg_path)
    plan = plan_cost(cfg)
    assert plan["time"]["geometry"]["s_per_unit"] == 0.1 and "config" in plan["time"]["geometry"]["source"]
    assert plan["cache_bytes"]["geometry_atom_sums"] == LIBERO_FRAMES * 2 * 2 * 2049 * 4
    assert "cost" not in cfg.resolved()  # planning numbers are not provenance
    assert main(["plan", str(cfg_path), "--json", "--motion-s-per-clip", "0.5"]) == 0
    plan = json.loads(capsys.readouterr().out)
    assert plan["time"]["motion"]["s_per_unit"] == 0.5 and plan["time"]["geometry"]["s_per_unit"] == 0.1


def test_vlm_requests_are_one_per_episode():
    from focal_prep.costplan import DatasetMeta, EpisodeMeta, UnitTime

    from focal_prep.config import VLMAnnotatorParams

    vlm = VLMAnnotatorParams(model="m", base_url="http://127.0.0.1:9/v1", views=["image"])
    cfg = load_run_config(Path(__file__).parents[1] / "manifests" / "demo" / "robosuite.yaml")
    cfg = cfg.model_copy(update={"stages": cfg.stages.model_copy(update={"annotate": vlm})})
    meta = DatasetMeta("v3.0", 10.0, [EpisodeMeta(i, 20 + i, "t") for i in range(7)], {"image": (128, 128), "wrist_image": (128, 128)})
    times = {"geometry": UnitTime(0.05, "x", "gpu"), "motion": UnitTime(1.0, "x", "cpu")}
    plan = estimate(meta, cfg, times, 4.0)
    assert plan["vlm_requests"]["requests"] == 7
    assert plan["teacher_calls"]["motion"]["calls"] == sum(20 + i - 10 for i in range(7))
    assert plan["time"]["cpu_hours"] == pytest.approx(plan["time"]["motion"]["hours"]) and "masks_bitpacked_upper_bound" not in plan["cache_bytes"]


def test_the_demo_plan_matches_its_release_counts(tmp_path, capsys):
    cfg = Path(__file__).parents[1] / "manifests" / "demo" / "robosuite.yaml"
    assert main(["plan", str(cfg), "--json"]) == 0
    plan = json.loads(capsys.readouterr().out)
    assert plan["dataset"] == {**plan["dataset"], "episodes": 4, "frames": 378, "format": "v3.0"}
    assert plan["teacher_calls"]["motion"]["calls"] == 378 - 4 * 10


def test_anchors_and_clip_counts():
    assert vggt_anchor_s(2) == 0.05 and vggt_anchor_s(1) == 0.04 and vggt_anchor_s(8) == pytest.approx(0.11)
    assert 0.05 < vggt_anchor_s(3) < 0.11
    assert clips_of(5, 10, 10) == 0 and clips_of(11, 10, 10) == 1 and clips_of(100, 8, 4) == 92


def test_calibrate_times_the_configured_teachers(demo_src):
    cfg = load_run_config(demo_src / "run.yaml")
    plan = plan_cost(cfg, calibrate_units=1)
    for b in ("geometry", "motion"):
        assert plan["time"][b]["s_per_unit"] > 0 and plan["time"][b]["source"].startswith("calibrated: 1 ")
        assert plan["time"][b]["device"] == "cpu"  # the reference teachers run on the CPU


def test_bad_metadata_is_named(tmp_path):
    root = write_libero_sized_metadata(tmp_path / "ds", episodes=3, frames=30)
    info = json.loads((root / "meta" / "info.json").read_text())
    (root / "meta" / "info.json").write_text(json.dumps({**info, "total_frames": 31}))
    with pytest.raises(DataError, match="total_frames 31") as e:
        read_metadata(root)
    assert "info.json" in str(e.value)
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "episodes.jsonl").write_text('{"episode_index": 0, "length": 10}\n{"episode_index": 1\n')
    with pytest.raises(DataError, match="line 2") as e:
        read_metadata(root)
    assert "episodes.jsonl" in str(e.value)
    cfg = libero_config(tmp_path / "c")
    text = cfg.read_text().replace("motion: image", "motion: top_camera")
    cfg.write_text(text)
    with pytest.raises(DataError, match="top_camera"):
        plan_cost(load_run_config(cfg))
