"""The ``replay`` mask source on the shipped robosuite demo's recorded states (raw/demo.hdf5).

Needs the replay extra (h5py, mujoco 3.3.7) and OSMesa; scripts/test.sh installs both. To stay
fast, rendering tests replay the first frames of an episode (the whole demo's figures come
from benchmarks/replay_speed.py --agreement).
"""

import dataclasses
import gzip
import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from focal_prep.config import load_run_config
from focal_prep.errors import DataError
from focal_prep.masks import make_mask_source
from focal_prep.masks.replay import ReplaySource
from focal_prep.masks.replay_match import action_hash, frame_alignment, match_episodes
from focal_prep.masks.replay_readers import open_reader
from focal_prep.sources import open_source

ROOT = Path(__file__).resolve().parents[1]
CFG = load_run_config(ROOT / "manifests/demo/robosuite_replay.yaml")
PARAMS = CFG.stages.masks
HDF5 = CFG.path(PARAMS.path)
SIDECAR = ROOT / "demo/robosuite/sidecar"
VIEWS = ["image", "wrist_image"]
ENTITIES = ["red_cube", "green_cube", "blue_cube"]
FRAMES = 12


@pytest.fixture(scope="module")
def dataset():
    src = open_source(CFG.path(CFG.dataset.root))
    return src, src.episodes()


def source(**changes) -> ReplaySource:
    return ReplaySource(PARAMS.model_copy(update=changes), CFG)


def prefix(ep, n=FRAMES):
    return dataclasses.replace(ep, length=n)


def sidecar_labels(ep: int, view: str, n: int) -> np.ndarray:
    return np.load(SIDECAR / f"episode_{ep:06d}.npz")[f"seg|{view}"][:n, ::-1]  # stored as rendered (flipud)


def labels(masks, view: str) -> np.ndarray:
    out = np.zeros((masks.length, *masks.shapes[view]), np.uint8)
    for i, e in enumerate(ENTITIES):
        out[masks.get(view, e)] = i + 1
    return out


def edited_copy(tmp_path: Path, edit) -> Path:
    p = tmp_path / "demo.hdf5"
    shutil.copy(HDF5, p)
    with h5py.File(p, "r+") as f:
        edit(f["data"])
    return p


def test_replay_reproduces_the_shipped_sidecar(dataset):
    src, eps = dataset
    rs = make_mask_source(CFG.stages.masks, CFG)
    rs.check(eps)
    for ep in (eps[1], eps[2]):  # one episode of each task
        m = rs.episode_masks(src, prefix(ep), VIEWS, ENTITIES)
        for v in VIEWS:
            differ = (labels(m, v) != sidecar_labels(ep.episode_index, v, FRAMES)).reshape(FRAMES, -1).sum(axis=1)
            assert not differ.any(), f"episode {ep.episode_index} {v}: pixels differing per frame {differ.tolist()}"
        a = rs.reports[ep.episode_index]["alignment"]
        assert a["best_offset"] == 0 and a["distance"] < 0.02 and a["sharpness"] > 0.8, a
        assert a["mean_abs_diff"] < 4 and a["psnr_min_db"] > 28, a
        # the live-recorded demo: the substep-corrected pose is measurably closer than the recorded one
        assert a["kinematics"]["previous-substep"] < 0.8 * a["kinematics"]["state"], a
        qa = m.source_qa["image"]["red_cube"]["replay"]
        assert qa["raw"] == f"demo_{ep.episode_index}" and qa["pairing"]["actions"] == "verified"


def test_state_pose_without_the_substep_correction_differs_only_at_edges(dataset):
    src, eps = dataset
    m = source(kinematics="state").episode_masks(src, prefix(eps[1]), ["wrist_image"], ENTITIES)
    agree = (labels(m, "wrist_image") == sidecar_labels(1, "wrist_image", FRAMES)).mean()
    assert 0.995 < agree < 1.0  # robosuite draws one physics substep behind the recorded state


def test_states_shifted_by_one_frame_are_refused_unless_configured(dataset, tmp_path):
    src, eps = dataset

    def shift(data):  # state t becomes the recorded state t-1
        s = data["demo_0"]["states"][()]
        data["demo_0"]["states"][...] = np.concatenate([s[:1], s[:-1]])

    path = edited_copy(tmp_path, shift)
    rs = source(path=path)
    with pytest.raises(DataError, match=r"shifted: frame t matches the render of state t\+1") as e:
        rs.episode_masks(src, prefix(eps[0]), VIEWS, ENTITIES)
    assert e.value.episode == 0 and e.value.field == "alignment"
    a = rs.reports[0]["alignment"]
    scores = {int(k): v for k, v in a["distance_by_offset"].items()}
    assert scores[1] < 0.8 * scores[0]
    ok = source(path=path, alignment=PARAMS.alignment.model_copy(update={"offset": 1}))
    m = ok.episode_masks(src, prefix(eps[0]), ["image"], ENTITIES)
    assert (labels(m, "image") == sidecar_labels(0, "image", FRAMES)).all()
    assert ok.reports[0]["alignment"]["best_offset"] == 1


def test_frame_alignment_finds_a_constant_offset():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (20, 16, 16, 3), dtype=np.uint8)
    renders = dict(enumerate(frames))
    a = frame_alignment(renders, {t: frames[t] for t in range(2, 18)}, 0, 2)
    assert a.offset == 0 and a.sharpness > 0.9 and max(a.distance) < 1e-6
    assert frame_alignment(renders, {t: frames[t + 2] for t in range(2, 16)}, 0, 3).offset == 2  # stored frame t is render t + 2
    assert frame_alignment({s: f for s, f in renders.items() if s >= 1}, {t: frames[t] for t in range(3, 15)}, 0, 2).offset == 0


def test_shuffled_episodes_are_matched_back_by_actions(dataset, tmp_path):
    src, eps = dataset
    order = [2, 0, 3, 1]

    def shuffle(data):
        for k in list(data):
            data.move(k, f"old_{k}")
        for new, old in enumerate(order):
            data.move(f"old_demo_{old}", f"demo_{new}")

    rs = source(path=edited_copy(tmp_path, shuffle), episode_map="actions")
    for ep in eps:
        m = rs.pairing(ep.episode_index, src)
        assert (m.how, m.raw) == ("exact", f"demo_{order.index(ep.episode_index)}")
    # the pure matcher: nearest under the threshold, ambiguous, unmatched
    acts = {ep.episode_index: src.column(ep, "actions").astype(np.float32) for ep in eps}
    raw = {"a": acts[0] + 1e-6, "b": acts[1], "b2": acts[1].copy(), "c": acts[2] + 0.5}
    got = {m.episode: m for m in match_episodes(acts, raw, threshold=1e-4)}
    assert (got[0].how, got[0].raw) == ("nearest", "a") and got[0].distance < 1e-5
    assert got[1].how == "ambiguous" and got[1].candidates == ["b", "b2"]
    assert got[2].how == "unmatched" and got[3].how == "unmatched"
    assert action_hash(acts[1]) == action_hash(acts[1].astype(np.float64))


def test_robocasa_extras_layout_reads_the_same_episode(dataset, tmp_path):
    src, eps = dataset
    hdf = open_reader("robomimic-hdf5", HDF5)
    for i, key in enumerate(hdf.keys()[:2]):
        raw = hdf.read(key)
        d = tmp_path / "extras" / f"episode_{i:06d}"
        d.mkdir(parents=True)
        np.savez(d / "states.npz", states=raw.states)
        (d / "model.xml.gz").write_bytes(gzip.compress(raw.model_xml.encode()))
        (d / "ep_meta.json").write_text(json.dumps(raw.ep_meta))
    extras = open_reader("robocasa-extras", tmp_path)
    assert extras.keys() == ["episode_000000", "episode_000001"]
    a, b = extras.read("episode_000001"), hdf.read("demo_1")
    assert np.array_equal(a.states, b.states) and a.model_xml == b.model_xml and a.ep_meta == b.ep_meta
    rs = source(format="robocasa-extras", path=tmp_path)
    rs.check(eps[:2])
    with pytest.raises(DataError, match="no raw episode for dataset episode 2"):
        rs.check(eps)


# ----------------------------------------------------------------------------- bad input


def test_missing_and_unreadable_hdf5(dataset, tmp_path):
    _, eps = dataset
    with pytest.raises(DataError, match="replay HDF5 file not found") as e:
        source(path=tmp_path / "nope.hdf5").check(eps)
    assert e.value.file == str(tmp_path / "nope.hdf5")
    bad = tmp_path / "bad.hdf5"
    bad.write_bytes(b"not an hdf5 file" * 10)
    with pytest.raises(DataError, match="cannot read the HDF5 file") as e:
        source(path=bad).check(eps)
    assert e.value.file == str(bad)


def test_model_xml_mujoco_rejects(dataset, tmp_path):
    _, eps = dataset

    def bad_xml(data):
        data["demo_0"].attrs["model_file"] = '<mujoco><worldbody><body><joint type="sideways"/></body></worldbody></mujoco>'

    with pytest.raises(DataError, match="MuJoCo rejects the model XML") as e:
        source(path=edited_copy(tmp_path, bad_xml)).check(eps)
    assert e.value.field == "model_file" and e.value.file.endswith("demo.hdf5")


def test_missing_mesh_is_named(dataset, tmp_path):
    _, eps = dataset
    xml = open_reader("robomimic-hdf5", HDF5).read("demo_0").model_xml
    gone = "robosuite/models/assets/grippers/meshes/panda_gripper/finger_vis_missing.stl"

    def drop_mesh(data):
        data["demo_0"].attrs["model_file"] = xml.replace("robosuite/models/assets/grippers/meshes/panda_gripper/finger_vis.stl", gone)

    with pytest.raises(DataError, match=f"asset '{gone}' not found") as e:
        source(path=edited_copy(tmp_path, drop_mesh)).check(eps)
    assert e.value.episode == 0
    with pytest.raises(DataError, match="not found in the search folders"):
        source(asset_paths=[]).check(eps)


def test_state_vector_of_the_wrong_length(dataset, tmp_path):
    _, eps = dataset

    def cut(data):
        s = data["demo_0"]["states"][()]
        del data["demo_0"]["states"]
        data["demo_0"].create_dataset("states", data=s[:, :-1])

    with pytest.raises(DataError, match=r"state vectors have 57 values, the model needs 1 \+ nq \+ nv = 1 \+ 30 \+ 27 = 58") as e:
        source(path=edited_copy(tmp_path, cut)).check(eps)
    assert e.value.field == "states"


def test_unknown_camera_and_unmatched_entity_prefix(dataset):
    _, eps = dataset
    with pytest.raises(DataError, match=r"the model has no camera 'frontview_typo'") as e:
        source(cameras={"image": "frontview_typo", "wrist_image": "robot0_eye_in_hand"}).check(eps)
    assert e.value.field == "cameras.frontview_typo"
    with pytest.raises(DataError, match=r"entity 'red_cube': no body name starts with \['cubeZ_'\]") as e:
        source(entities={"red_cube": ["cubeZ_"], "green_cube": ["cubeB_"], "blue_cube": ["cubeC_"]}).check(eps)
    assert e.value.field == "entities.red_cube"


def test_entity_the_task_names_but_the_scene_lacks(dataset):
    src, eps = dataset
    with pytest.raises(DataError, match=r"entity 'yellow_cube': no body is named 'yellow_cube' or starts with 'yellow_cube_', and no site") as e:
        source().episode_masks(src, prefix(eps[0], 2), VIEWS, ["yellow_cube"])
    assert e.value.field == "entities.yellow_cube" and "stages.masks.entities.yellow_cube" in str(e.value)


def test_config_needs_replay_params():
    from pydantic import TypeAdapter

    from focal_prep.config import MasksParams

    with pytest.raises(ValueError, match=r"replay.format\n  Field required"):
        TypeAdapter(MasksParams).validate_python({"source": "replay"})


def test_too_few_states_for_the_episode_is_caught_at_plan_time(dataset, tmp_path):
    _, eps = dataset

    def truncate(data):
        s = data["demo_1"]["states"][()]
        del data["demo_1"]["states"]
        data["demo_1"].create_dataset("states", data=s[:-3])

    with pytest.raises(DataError, match="61 recorded states for 64 frames with offset 0") as e:
        source(path=edited_copy(tmp_path, truncate)).check(eps)
    assert e.value.episode == 1
