"""The ``sim-events`` annotator: its rules on a replayed demo episode whose scripted phases are
known, on a hand-written MuJoCo scene (a drawer, a box, two fingers), and its pairing and
fingerprints."""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from pydantic import ValidationError

from focal_prep.config import SimEventsAnnotatorParams, TaskSpec, load_run_config
from focal_prep.errors import DataError

mujoco = pytest.importorskip("mujoco")

from focal_prep.annotators.sim_events import (  # noqa: E402
    SimEventsAnnotator, bddl_event, debounce, derive_events, replay_facts, scene_index, subtask_starts,
)

ROOT = Path(__file__).resolve().parents[1]
CFG = load_run_config(ROOT / "manifests/demo/robosuite_sim_events.yaml")
P = SimEventsAnnotatorParams()


@pytest.fixture(scope="module")
def demo():
    from focal_prep.sources import open_source
    from focal_prep.stages.common import task_spec_for

    src = open_source(CFG.path(CFG.dataset.root))
    eps = src.episodes()
    return src, eps, [task_spec_for(CFG, e) for e in eps]


@pytest.fixture(scope="module")
def episode0(demo):
    src, eps, tasks = demo
    ann = SimEventsAnnotator(CFG.stages.annotate, CFG)
    facts, info = ann.facts(src, eps[0])
    return ann, facts, info


def test_replayed_episode_events_and_starts_match_its_scripted_phases(demo, episode0):
    """Episode 0 was scripted as: pick red (closing done at 24), place it on green (released,
    gripper up 6 cm by 59), pick blue (closing done at 83), place it on red."""
    src, eps, tasks = demo
    ann, facts, info = episode0
    events = [(e.frame, str(e)) for e in derive_events(facts, ann.p)]
    assert events == [(24, "grasp(red_cube)"), (47, "on(red_cube, green_cube)"), (52, "release(red_cube)"),
                      (83, "grasp(blue_cube)"), (112, "release(blue_cube)"), (112, "on(blue_cube, red_cube)")]
    bounds = subtask_starts(tasks[0], derive_events(facts, ann.p), facts, ann.p)
    assert [b.frame for b in bounds] == [0, 24, 59, 83]  # ground_truth.json, exactly
    assert bounds[2].rule == "release(red_cube), then approach(blue_cube) from grasp(blue_cube)"
    assert info["pairing"] == {"by": "index", "checked": True, "action_distance": 0.0}
    rec = ann.annotate(src, eps[0], tasks[0])
    assert rec.starts == [0, 24, 59, 83] and not rec.validation.get("flagged")
    assert rec.raw_response["raw"] == "demo_0" and rec.subtasks[1].entities == ["red_cube", "green_cube"]


def test_starts_when_rules_and_an_event_that_never_happens(demo, episode0):
    src, eps, tasks = demo
    ann, facts, _ = episode0
    t = tasks[0].model_dump()
    t["subtasks"][1]["starts_when"] = "on(red_cube, green_cube)"
    t["subtasks"][2]["starts_when"] = "release(red_cube)"
    t["subtasks"][3]["starts_when"] = "approach(blue_cube)"
    ev = derive_events(facts, ann.p)
    assert [b.frame for b in subtask_starts(TaskSpec(**t), ev, facts, ann.p)] == [0, 47, 52, 59]
    t["subtasks"][2]["starts_when"] = "grasp(green_cube)"  # never grasped in this episode
    t["subtasks"][3].pop("starts_when")
    bounds = subtask_starts(TaskSpec(**t), ev, facts, ann.p)
    assert bounds[2].frame is None and bounds[3].frame == 83


def test_starts_when_is_validated_against_the_task():
    base = {"task": "t", "entities": ["a", "b"], "subtasks": [{"description": "p", "entities": ["a"]}, {"description": "q", "entities": ["b"]}]}
    for bad, msg in (("grasp(c)", "names entities ['c']"), ("hold(a)", "unknown event 'hold'"), ("on(a)", "on takes 2 entities")):
        base["subtasks"][1]["starts_when"] = bad
        with pytest.raises(ValidationError, match=msg.replace("(", r"\(").replace("[", r"\[")):
            TaskSpec(**base)
    base["subtasks"][1].pop("starts_when")
    base["subtasks"][0]["starts_when"] = "grasp(a)"
    with pytest.raises(ValidationError, match="the first subtask starts at frame 0"):
        TaskSpec(**base)
    assert "starts_when" not in TaskSpec(**{**base, "subtasks": base["subtasks"][1:]}).model_dump()  # unset: hashes unchanged
    assert bddl_event("On", ["akita_black_bowl_1", "plate_1"]) == "on(akita_black_bowl_1, plate_1)" and bddl_event("Open", ["d"]) == "open(d)"


# ----------------------------------------------------------------------------- a hand-written scene

SCENE = """
<mujoco>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.1"/>
    <body name="cabinet_base" pos="0 0 0.1">
      <geom type="box" size="0.2 0.2 0.02" pos="0 0 -0.02"/>
      <body name="cabinet_drawer" pos="0 0 0.02">
        <joint name="drawer_slide" type="slide" axis="1 0 0" range="0 0.2" limited="true"/>
        <geom type="box" size="0.1 0.1 0.005" pos="0 0 0.005"/>
        <geom type="box" size="0.005 0.1 0.04" pos="-0.095 0 0.045"/>
      </body>
    </body>
    <body name="box_main" pos="0.5 0.5 0.03"><freejoint/><geom type="box" size="0.02 0.02 0.02"/></body>
    <body name="gripper0_hand" pos="0.5 0.5 0.6">
      <joint name="hand_z" type="slide" axis="0 0 1" range="-1 1"/>
      <body name="gripper0_leftfinger" pos="0 0.0245 0"><geom type="box" size="0.01 0.005 0.02"/></body>
      <body name="gripper0_rightfinger" pos="0 -0.0245 0"><geom type="box" size="0.01 0.005 0.02"/></body>
    </body>
  </worldbody>
</mujoco>
"""


def _states(model, frames):
    """Flattened [time, qpos, qvel] per frame from (drawer opening, box xyz, hand z) settings."""
    out = []
    for drawer, box, hand in frames:
        q = model.qpos0.copy()
        q[0], q[1:4], q[8] = drawer, box, hand
        out.append(np.concatenate([[0.0], q, np.zeros(model.nv)]))
    return np.array(out)


def test_articulation_containment_and_grasp_from_a_hand_written_scene():
    m = mujoco.MjModel.from_xml_string(SCENE)
    idx = scene_index(m, {"drawer": ["cabinet_drawer"], "box": ["box_main"]}, [["leftfinger"], ["rightfinger"]], ["gripper"], file="scene", episode=0)
    assert list(idx.movable) == [False, True] and len(idx.joints[0]) == 1
    floor, up = [0.5, 0.5, 0.019], [0.5, 0.5, 0.069]  # on the floor (1 mm into it); 5 cm up
    in_drawer = [0.18, 0.0, 0.1495]  # on the opened drawer's bottom, inside its walls' box
    frames = [(0.0, floor, 0.0)] * 3  # drawer closed, the hand high above the box
    frames += [(0.05, floor, 0.0), (0.15, floor, 0.0), (0.18, floor, 0.0)]  # opened past 60 % of its range at frame 4
    frames += [(0.18, floor, -0.581)] * 2  # both fingers on the box, the box on the floor: no grasp yet
    frames += [(0.18, up, -0.531)] * 3  # lifted: grasp at 8
    frames += [(0.18, in_drawer, 0.0)] * 3  # in the drawer, the hand back up: release and in() at 11
    frames += [(0.0, in_drawer, 0.0)] * 3  # drawer closed at 14
    f = replay_facts(m, _states(m, frames), idx, file="scene", episode=0)
    assert np.allclose(f.openness[:, 0], [min(1, d / 0.2) for d, _, _ in frames])
    ev = [(e.frame, str(e)) for e in derive_events(f, P)]
    assert ev == [(4, "open(drawer)"), (8, "grasp(box)"), (11, "release(box)"), (11, "in(box, drawer)"), (14, "close(drawer)")]
    task = TaskSpec(task="t", entities=["box", "drawer"], subtasks=[
        {"description": "open the drawer", "entities": ["drawer"]}, {"description": "pick up the box", "entities": ["box"]},
        {"description": "put the box in the drawer", "entities": ["box", "drawer"]}, {"description": "close the drawer", "entities": ["drawer"]}])
    bounds = subtask_starts(task, derive_events(f, P), f, P)
    assert [b.frame for b in bounds] == [0, 4, 8, 14]
    assert bounds[1].rule.startswith("open(drawer)") and bounds[3].rule.startswith("release(box)")


def test_debounce_drops_flickers_and_keeps_onsets():
    x = np.array([0, 1, 0, 0, 1, 1, 0, 1, 1, 1, 0, 0, 0], bool)
    assert debounce(x, 2).astype(int).tolist() == [0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 0, 0, 0]
    assert debounce(x, 1).tolist() == x.tolist()


# ----------------------------------------------------------------------------- pairing and fingerprints


def _copy_with(tmp_path: Path, edit) -> Path:
    p = tmp_path / "demo.hdf5"
    shutil.copy(CFG.path(CFG.stages.annotate.path), p)
    with h5py.File(p, "r+") as f:
        edit(f["data"])
    return p


def _annotator(path: Path) -> SimEventsAnnotator:
    return SimEventsAnnotator(CFG.stages.annotate.model_copy(update={"path": path}), CFG)


def test_raw_demos_out_of_order_are_refused_by_index_and_paired_by_actions(demo, tmp_path):
    src, eps, tasks = demo

    def swap(data):  # raw demos numbered out of recording order
        data.move("demo_0", "tmp")
        data.move("demo_1", "demo_0")
        data.move("tmp", "demo_1")

    ann = _annotator(_copy_with(tmp_path, swap))
    with pytest.raises(DataError, match="paired by index with raw episode 'demo_1', whose actions differ .* its actions match raw episode 'demo_0'"):
        ann.annotate(src, eps[1], tasks[1])
    by_actions = SimEventsAnnotator(CFG.stages.annotate.model_copy(update={"path": tmp_path / "demo.hdf5", "episode_map": "actions"}), CFG)
    key, how = by_actions.raw_key(src, eps[1])
    assert key == "demo_0" and how["how"] == "exact"


def test_fingerprint_covers_only_the_episode_s_own_states(demo, tmp_path):
    src, eps, tasks = demo
    before = _annotator(CFG.path(CFG.stages.annotate.path))

    def nudge(data):
        s = data["demo_2"]["states"]
        s[5, 1] += 1e-3

    after = _annotator(_copy_with(tmp_path, nudge))
    changed = [e.episode_index for e in eps if before.episode_inputs(e, tasks[e.episode_index]) != after.episode_inputs(e, tasks[e.episode_index])]
    assert changed == [2]
    assert "sim-events" in before.identity()["kind"] and before.identity()["params"]["entities"]["red_cube"] == ["cubeA_"]
