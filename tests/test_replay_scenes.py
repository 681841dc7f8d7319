"""Replay masks for a multi-task dataset through ``focal-prep run``: per-episode entities, a
region entity, a cabinet with its drawer, an alignment check that accepts a renderer/lighting
and gamma change but refuses a one-frame shift and a wrong episode, and a robosuite-style
recording whose demos are numbered out of recording order (issues 25, 26 item 5, 28).

The data: ``focal_prep.demo.replay_scenes`` (plain MuJoCo, robosuite/LIBERO body names; two
scenes, two tasks, two episodes each, 16 frames, 64 px), generated once per session. Its true
entity segmentation comes from the generator's own geom table, not from the resolver tested.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml

from focal_prep.cli import main
from focal_prep.demo.replay_scenes import LISTDIR_ORDER, TASKS, make_scenes_demo, run_config, scene_xml
from focal_prep.masks.replay_entities import EntityResolutionError, SceneNames, resolve
from focal_prep.masks.replay_match import ActionIndex, structure, structure_distance

FRAMES = 16


@pytest.fixture(scope="session")
def scenes(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("scenes") / "scenes"
    make_scenes_demo(root, episodes_per_task=2, size=64, frames=FRAMES, seed=0)
    return root


def variant(scenes: Path, name: str, *, raw: str = "raw/demo.hdf5", tasks: dict | None = None, **masks) -> Path:
    """A run config beside the demo's data with its own output root and masks overrides."""
    cfg = run_config(raw)
    cfg["output_root"] = f"out_{name}"
    cfg["stages"]["masks"].update(masks)
    if tasks is not None:
        (scenes / f"tasks_{name}.yaml").write_text(yaml.safe_dump(tasks, sort_keys=False))
        cfg["tasks"] = f"tasks_{name}.yaml"
    path = scenes / f"{name}.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path


def run(cfg: Path, *extra: str) -> tuple[int, dict]:
    code = main(["run", str(cfg), "--until", "masks", "--quiet", *extra])
    out = cfg.parent / yaml.safe_load(cfg.read_text())["output_root"]
    report = out / "reports" / "last_run.json"
    return code, json.loads(report.read_text()) if report.exists() else {}


def masks_of(cfg: Path, ep: int) -> tuple[dict, dict]:
    """(masks npz, qa) of one episode's masks unit."""
    out = cfg.parent / yaml.safe_load(cfg.read_text())["output_root"]
    units = list((out / "cache" / "masks" / f"ep_{ep:06d}").glob("*/masks.npz"))
    assert len(units) == 1, units
    return dict(np.load(units[0])), json.loads((units[0].parent / "qa.json").read_text())


def truth(scenes: Path, ep: int, view: str) -> np.ndarray:
    return np.load(scenes / "truth" / f"episode_{ep:06d}.npz")[f"seg|{view}"]


def task_of(ep: int) -> str:
    return list(TASKS)[ep % 2]


def assert_masks_are_the_truth(scenes: Path, cfg: Path, ep: int) -> dict:
    from focal_prep.masks.storage import EpisodeMasks

    units = list((cfg.parent / yaml.safe_load(cfg.read_text())["output_root"] / "cache" / "masks" / f"ep_{ep:06d}").glob("*/masks.npz"))
    m = EpisodeMasks.load(units[0])
    entities = TASKS[task_of(ep)]
    assert m.entities == entities
    for view in ("image", "wrist_image"):
        true = truth(scenes, ep, view)
        for i, e in enumerate(entities):
            got, want = m.get(view, e), true == i + 1
            wrong = float((got != want).mean())
            assert wrong < 1e-3, f"episode {ep} {view} {e}: {wrong:.4%} of pixels differ from the truth"
    return json.loads((units[0].parent / "qa.json").read_text())


# ----------------------------------------------------------------------------- through `focal-prep run`


@pytest.fixture(scope="session")
def main_run(scenes):
    cfg = scenes / "run.yaml"
    code, report = run(cfg)
    assert code == 0, report
    return cfg


def test_multi_task_dataset_with_regions_and_nested_fixtures(scenes, main_run):
    """Two scenes, two tasks, one dataset: every episode's masks are its own task's entities,
    equal to the true segmentation (the drawer region is the drawer with its handle; the
    cabinet keeps the rest of itself; bowl_1 never takes its neighbour bowl_10)."""
    for ep in range(4):
        qa = assert_masks_are_the_truth(scenes, main_run, ep)
        first = qa["image"][TASKS[task_of(ep)][0]]["source"]["replay"]
        how = first["entities"]
        if task_of(ep).startswith("open"):
            assert how["wooden_cabinet_1_top_region"]["rule"] == "site 'wooden_cabinet_1_top_region' on body 'wooden_cabinet_1_cabinet_top'"
            assert how["wooden_cabinet_1_top_region"]["bodies"] == ["wooden_cabinet_1_cabinet_top"]
            assert how["bowl_1"]["bodies"] == ["bowl_1_main"]
            for view in ("image",):
                assert qa[view]["wooden_cabinet_1_top_region"]["empty_rate"] == 0.0
        # the lights, floor colours (and gamma, task 2) of the dataset differ from the model's:
        # the colours are far apart, the structure is not, and the optimum over shifts is sharp
        a = first["alignment"]
        assert a["best_offset"] == 0 and a["distance"] < 0.1 and a["sharpness"] > 0.7, a
        assert a["mean_abs_diff"] > 12, a  # the old colour threshold (12) would have refused every episode
        assert first["pairing"]["actions"] == "verified"


def test_a_one_frame_shift_is_refused(scenes, main_run):
    path = scenes / "raw" / "demo_shifted.hdf5"
    shutil.copy(scenes / "raw" / "demo.hdf5", path)
    with h5py.File(path, "r+") as f:  # episode 1's images show the state one frame later than recorded
        s = f["data/demo_2/states"][()]
        f["data/demo_2/states"][...] = np.concatenate([s[:1], s[:-1]])
    cfg = variant(scenes, "shifted", raw="raw/demo_shifted.hdf5")
    code, report = run(cfg, "--episodes", "1")
    assert code == 0  # on_bad_episode: exclude
    assert "states and images are shifted: frame t matches the render of state t+1" in report["excluded"]["1"], report


def test_wrong_episodes_are_refused_by_the_images_alone(scenes, main_run):
    """A recording numbered out of order and without actions: only the alignment check can
    tell; the two mispaired episodes (same task, other seed) are refused, the right ones pass."""
    path = scenes / "raw" / "demo_listdir_noactions.hdf5"
    shutil.copy(scenes / "raw" / "demo_listdir.hdf5", path)
    with h5py.File(path, "r+") as f:
        for g in f["data"].values():
            del g["actions"]
    cfg = variant(scenes, "noactions", raw="raw/demo_listdir_noactions.hdf5")
    code, report = run(cfg, "--episodes", "0-2")
    assert code == 0  # on_bad_episode: exclude
    wrong = {ep for ep, rec in enumerate(LISTDIR_ORDER) if rec != ep}
    assert set(map(int, report["excluded"])) == wrong == {0, 2}, report
    for ep in wrong:
        assert "sharpness" in report["excluded"][str(ep)] or "do not look like" in report["excluded"][str(ep)], report
    for ep in {1}:  # paired right (episode 3 likewise; not rerun to save time)
        qa = assert_masks_are_the_truth(scenes, cfg, ep)
        assert qa["image"][TASKS[task_of(ep)][0]]["source"]["replay"]["pairing"]["actions"].startswith("not compared")


def test_robosuite_listdir_numbering_index_refuses_and_actions_pairs_right(scenes, main_run):
    """Issue 26 item 5: robosuite numbers demos in directory-listing order. `index` refuses
    each mispaired episode naming the raw demo it looks like; `actions` pairs all right."""
    cfg = variant(scenes, "listdir", raw="raw/demo_listdir.hdf5")
    code, report = run(cfg, "--episodes", "0-2")
    assert code == 0  # on_bad_episode: exclude
    demo_of = {rec: f"demo_{n}" for n, rec in enumerate(LISTDIR_ORDER, start=1)}
    for ep in (0, 2):
        msg = report["excluded"][str(ep)]
        assert f"pairs it with raw demo_{ep + 1}, but its actions are those of raw {demo_of[ep]}" in msg and "episode_map: actions" in msg
    assert set(report["excluded"]) == {"0", "2"}
    qa = assert_masks_are_the_truth(scenes, cfg, 1)
    assert qa["image"][TASKS[task_of(1)][0]]["source"]["replay"]["pairing"]["actions"] == "verified"
    cfg = variant(scenes, "listdir_actions", raw="raw/demo_listdir.hdf5", episode_map="actions")
    code, report = run(cfg, "--episodes", "0,2")
    assert code == 0 and not report["excluded"], report
    for ep in (0, 2):
        qa = assert_masks_are_the_truth(scenes, cfg, ep)
        assert qa["image"][TASKS[task_of(ep)][0]]["source"]["replay"]["raw"] == demo_of[ep]


def test_plan_time_errors_name_the_task_entity_scene_and_actions_key(scenes, capsys):
    tasks = yaml.safe_load((scenes / "tasks.yaml").read_text())
    tasks["tasks"][1]["entities"].append("plate_1")  # the cabinet scene has no plate
    cfg = variant(scenes, "badentity", tasks=tasks)
    assert main(["run", str(cfg), "--until", "masks", "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert "task 'open the top drawer of the cabinet and put the bowl in it': entity 'plate_1'" in err
    assert "in the scene of raw episode demo_2" in err and "stages.masks.entities.plate_1" in err
    cfg = variant(scenes, "badkey", episode_map="actions", actions_key="action")
    assert main(["run", str(cfg), "--until", "masks", "--dry-run"]) == 2
    assert "stages.masks.actions_key: the dataset has no column 'action'" in capsys.readouterr().err


def test_fingerprints_follow_the_raw_episode_replayed(scenes):
    """Editing one raw episode invalidates the dataset episode that replays it, no other, in
    both formats and both episode maps."""
    from focal_prep.config import load_run_config
    from focal_prep.engine import build_plan, run_plan

    work = scenes.parent / "fp"
    if work.exists():
        shutil.rmtree(work)
    (work / "raw").mkdir(parents=True)
    shutil.copy(scenes / "raw" / "demo.hdf5", work / "raw" / "demo.hdf5")
    (work / "dataset").symlink_to(scenes / "dataset")
    shutil.copy(scenes / "tasks.yaml", work / "tasks.yaml")
    with h5py.File(work / "raw" / "demo.hdf5") as f:  # the robocasa-extras layout of the same episodes
        for i in range(4):
            d = work / "extras" / "extras" / f"episode_{i:06d}"
            d.mkdir(parents=True)
            np.savez(d / "states.npz", states=f[f"data/demo_{i + 1}/states"][()])
            import gzip

            (d / "model.xml.gz").write_bytes(gzip.compress(f[f"data/demo_{i + 1}"].attrs["model_file"].encode(), mtime=0))
    layouts = {"index": {}, "actions": {"episode_map": "actions"}, "extras": {"format": "robocasa-extras", "path": "extras"}}

    from focal_prep.sources import source_for

    episodes = source_for(load_run_config(variant(work, "index"))).episodes()

    def fingerprints(name: str) -> dict[int, str]:
        cfg = load_run_config(variant(work, name, **layouts[name]))
        # a masks unit's fingerprint is known once the ingest output it reads exists
        assert run_plan(build_plan(cfg, stage="ingest", all_episodes=episodes), progress=False).ok
        plan = build_plan(cfg, stage="masks", all_episodes=episodes)
        assert not any(u.pending for u in plan.units["masks"])
        return {u.episode: u.fingerprint for u in plan.units["masks"]}

    before = {n: fingerprints(n) for n in layouts}
    with h5py.File(work / "raw" / "demo.hdf5", "r+") as f:
        f["data/demo_2/states"][3, 1] += 1e-3  # dataset episode 1's raw states
    s = np.load(work / "extras" / "extras" / "episode_000001" / "states.npz")["states"]
    s[3, 1] += 1e-3
    np.savez(work / "extras" / "extras" / "episode_000001" / "states.npz", states=s)
    for name in layouts:
        after = fingerprints(name)
        assert [ep for ep in range(4) if after[ep] != before[name][ep]] == [1], name


# ----------------------------------------------------------------------------- pure parts


def test_entity_resolution_most_specific_match_wins():
    import mujoco

    scene = SceneNames.from_model(mujoco.MjModel.from_xml_string(scene_xml("cabinet", 32)))
    assert scene == SceneNames.from_xml(scene_xml("cabinet", 32))  # plan time (XML) and run time (model) agree
    ents = ["bowl_1", "wooden_cabinet_1", "wooden_cabinet_1_top_region"]
    label, how = resolve(scene, ents, {})
    by_name = {n: label[b] for b, n in enumerate(scene.bodies)}
    assert by_name["bowl_1_main"] == 1 and by_name["bowl_10_main"] == 0  # `_1` never takes `_10`
    assert by_name["wooden_cabinet_1_cabinet_top"] == by_name["wooden_cabinet_1_cabinet_top_handle"] == 3  # the drawer, with its subtree
    assert by_name["wooden_cabinet_1_main"] == by_name["wooden_cabinet_1_cabinet_bottom_handle"] == 2
    assert how["wooden_cabinet_1"]["rule"] == "instance name"
    # configured prefixes: the longer one wins where two entities' prefixes match a body
    label, _ = resolve(scene, ["cabinet", "drawer"], {"cabinet": ["wooden_cabinet_1"], "drawer": ["wooden_cabinet_1_cabinet_bottom"]})
    by_name = {n: label[b] for b, n in enumerate(scene.bodies)}
    assert by_name["wooden_cabinet_1_cabinet_bottom_handle"] == 2 and by_name["wooden_cabinet_1_cabinet_top"] == 1
    with pytest.raises(EntityResolutionError, match="matches both 'a' and 'b' equally"):
        resolve(scene, ["a", "b"], {"a": ["bowl_"], "b": ["bowl_"]})
    with pytest.raises(EntityResolutionError, match="every body it matches belongs to a more specific entity"):
        resolve(scene, ["handle", "knob"], {"handle": ["wooden_cabinet_1_cabinet_top_h"], "knob": ["wooden_cabinet_1_cabinet_top_handle"]})
    with pytest.raises(EntityResolutionError, match="no body is named 'stove_1'"):
        resolve(scene, ["stove_1"], {})
    # RoboCasa: a task's reference name resolves through the episode's ep_meta["fixture_refs"]
    label, how = resolve(scene, ["cab", "bowl_1"], {}, {"cab": "wooden_cabinet_1"})
    by_name = {n: label[b] for b, n in enumerate(scene.bodies)}
    assert by_name["wooden_cabinet_1_cabinet_top_handle"] == 1 and by_name["bowl_1_main"] == 2
    assert how["cab"]["rule"] == "instance name 'wooden_cabinet_1' (episode metadata)"


def test_structure_distance_ignores_photometry_not_geometry():
    rng = np.random.default_rng(0)
    base = np.zeros((1, 48, 48, 3), np.uint8)
    for _ in range(6):  # a few flat rectangles: edges at known places
        y, x, h, w = rng.integers(0, 36, 4)
        base[0, y : y + h % 12 + 4, x : x + w % 12 + 4] = rng.integers(40, 255, 3)
    f = base.astype(np.float32) / 255
    dark = np.round(255 * (0.6 * f + 0.05)).astype(np.uint8)
    gamma = np.round(255 * f**1.8).astype(np.uint8)
    moved = np.roll(base, 3, axis=2)
    s = structure(np.concatenate([base, dark, gamma, moved]))
    d = structure_distance(np.repeat(s[:1], 3, axis=0), s[1:])
    assert d[0] < 1e-3 and d[1] < 0.1 and d[2] > 0.5, d  # gain/offset: nothing; gamma: little; a 3 px move: much


def test_action_index_claims():
    a = {k: np.full((5, 2), v, np.float32) for k, v in (("r0", 0.0), ("r1", 1.0))}
    idx = ActionIndex(a)
    got = idx.match_all({0: a["r0"], 1: a["r0"].copy(), 2: a["r1"] + 1e-6, 3: a["r1"] + 2e-6}, threshold=1e-4)
    assert got[0].raw == got[1].raw == "r0"  # a duplicated dataset episode: both replay the same demo
    assert got[2].how == got[3].how == "ambiguous"  # two near matches claim one raw demo
    assert idx.match(9, np.zeros((4, 2)), 1e-4).how == "unmatched"  # no raw episode of that shape
