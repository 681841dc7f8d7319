"""A multi-scene replay demo in plain MuJoCo, named the way robosuite and LIBERO name bodies.

Two scenes, one task each, in one LeRobot dataset, with a robosuite-style raw recording
(``raw/demo.hdf5``: ``data/demo_<i>/states`` = ``[time, qpos, qvel]`` per frame, ``actions``,
attributes ``model_file``) for the ``replay`` mask source:

- "put the red block on the plate": entities ``red_block_1``, ``plate_1`` (bodies
  ``red_block_1_main``, ``plate_1_main``; a distractor ``green_block_1``);
- "open the top drawer of the cabinet and put the bowl in it": entities ``bowl_1`` (a look-alike
  ``bowl_10`` stands beside it: ``_1`` must not take ``_10``), ``wooden_cabinet_1`` (a fixture of
  several bodies) and ``wooden_cabinet_1_top_region`` (a LIBERO-style region: the site sits on
  the drawer body ``wooden_cabinet_1_cabinet_top``, whose handle is a child body).

A three-joint arm (``robot0_*``, with a wrist camera ``robot0_eye_in_hand``) and the objects
follow scripted, seeded paths; states are set kinematically (``mj_forward``), so the images
show exactly the recorded states (``kinematics: state``). The dataset's frames are rendered
with other lights and floor colours than the recorded model (a renderer/lighting change the
replay's alignment check must accept), task 2's also through a gamma curve. Each frame's true
entity segmentation, from a geom -> entity table written here by hand, is saved in
``truth/episode_<i>.npz`` (``seg|<view>``, 0 = none, i+1 = ``ENTITIES[task][i]``, as stored:
top-down).

Also written: ``raw/demo_listdir.hdf5``, the same demos numbered the way robosuite's own
``gather_demonstrations_as_hdf5`` numbers them (``demo_1``.. in ``os.listdir`` order of the
timestamped episode folders, not in recording order), ``tasks.yaml`` and ``run.yaml``.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic import write_json_atomic, write_npz_atomic

FPS = 10
TASKS = {
    "put the red block on the plate": ["plate_1", "red_block_1"],
    "open the top drawer of the cabinet and put the bowl in it": ["bowl_1", "wooden_cabinet_1", "wooden_cabinet_1_top_region"],
}
CAMERAS = {"image": "agentview", "wrist_image": "robot0_eye_in_hand"}
LISTDIR_ORDER = [2, 1, 0, 3]  # recording index of demo_1, demo_2, ... as a directory listing returned them (episodes 0 and 2: one task)

ROBOT = """
    <body name="robot0_base" pos="-0.5 0 0.8">
      <geom type="cylinder" size="0.07 0.04" rgba="0.85 0.85 0.88 1"/>
      <body name="robot0_link1" pos="0 0 0.04">
        <joint name="robot0_joint1" type="hinge" axis="0 0 1"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.32" size="0.04" rgba="0.95 0.95 0.95 1"/>
        <body name="robot0_link2" pos="0 0 0.32">
          <joint name="robot0_joint2" type="hinge" axis="0 1 0"/>
          <geom type="capsule" fromto="0 0 0 0.36 0 0" size="0.032" rgba="0.9 0.9 0.92 1"/>
          <body name="robot0_link3" pos="0.36 0 0">
            <joint name="robot0_joint3" type="hinge" axis="0 1 0"/>
            <geom type="capsule" fromto="0 0 0 0.22 0 0" size="0.026" rgba="0.3 0.3 0.32 1"/>
            <body name="gripper0_hand" pos="0.24 0 0">
              <geom type="box" size="0.015 0.05 0.02" rgba="0.15 0.15 0.15 1"/>
              <geom type="box" pos="0.035 0.035 0" size="0.02 0.008 0.015" rgba="0.2 0.2 0.2 1"/>
              <geom type="box" pos="0.035 -0.035 0" size="0.02 0.008 0.015" rgba="0.2 0.2 0.2 1"/>
              <camera name="robot0_eye_in_hand" pos="0.01 0 0.03" xyaxes="0 -1 0 0.7 0 0.7" fovy="75"/>
            </body>
          </body>
        </body>
      </body>
    </body>"""

OBJECTS = {
    "blocks": """
    <body name="red_block_1_main" pos="0 0 0.83"><freejoint/><geom type="box" size="0.03 0.03 0.03" rgba="0.85 0.1 0.1 1"/></body>
    <body name="plate_1_main" pos="0 0 0.805"><freejoint/><geom type="cylinder" size="0.08 0.005" rgba="0.95 0.95 0.9 1"/>
      <geom type="cylinder" pos="0 0 0.004" size="0.05 0.003" rgba="0.8 0.8 0.78 1"/></body>
    <body name="green_block_1_main" pos="0 0 0.83"><freejoint/><geom type="box" size="0.025 0.025 0.025" rgba="0.1 0.7 0.2 1"/></body>""",
    "cabinet": """
    <body name="wooden_cabinet_1_main" pos="0.15 -0.32 0.8">
      <geom type="box" pos="0 0 0.005" size="0.12 0.1 0.005" rgba="0.45 0.28 0.15 1"/>
      <geom type="box" pos="0 -0.095 0.13" size="0.12 0.005 0.13" rgba="0.5 0.32 0.18 1"/>
      <geom type="box" pos="0 0.095 0.13" size="0.12 0.005 0.13" rgba="0.5 0.32 0.18 1"/>
      <geom type="box" pos="-0.115 0 0.13" size="0.005 0.1 0.13" rgba="0.42 0.26 0.14 1"/>
      <geom type="box" pos="0 0 0.255" size="0.12 0.1 0.005" rgba="0.55 0.35 0.2 1"/>
      <body name="wooden_cabinet_1_cabinet_bottom" pos="0.01 0 0.065">
        <joint name="wooden_cabinet_1_bottom_slide" type="slide" axis="1 0 0" range="0 0.16"/>
        <geom type="box" pos="0 0 -0.04" size="0.105 0.085 0.005" rgba="0.62 0.42 0.25 1"/>
        <geom type="box" pos="0.105 0 0" size="0.006 0.088 0.05" rgba="0.7 0.5 0.3 1"/>
        <site name="wooden_cabinet_1_bottom_region" pos="0 0 -0.02" size="0.05 0.05 0.01" type="box" group="3" rgba="0 0 0 0"/>
        <body name="wooden_cabinet_1_cabinet_bottom_handle" pos="0.118 0 0"><geom type="box" size="0.008 0.03 0.006" rgba="0.9 0.85 0.6 1"/></body>
      </body>
      <body name="wooden_cabinet_1_cabinet_top" pos="0.01 0 0.19">
        <joint name="wooden_cabinet_1_top_slide" type="slide" axis="1 0 0" range="0 0.16"/>
        <geom type="box" pos="0 0 -0.04" size="0.105 0.085 0.005" rgba="0.62 0.42 0.25 1"/>
        <geom type="box" pos="0.105 0 0" size="0.006 0.088 0.05" rgba="0.72 0.52 0.32 1"/>
        <site name="wooden_cabinet_1_top_region" pos="0 0 -0.02" size="0.05 0.05 0.01" type="box" group="3" rgba="0 0 0 0"/>
        <body name="wooden_cabinet_1_cabinet_top_handle" pos="0.118 0 0"><geom type="box" size="0.008 0.03 0.006" rgba="0.9 0.85 0.6 1"/></body>
      </body>
    </body>
    <body name="bowl_1_main" pos="0 0 0.83"><freejoint/><geom type="cylinder" size="0.045 0.025" rgba="0.15 0.2 0.75 1"/></body>
    <body name="bowl_10_main" pos="0 0 0.83"><freejoint/><geom type="cylinder" size="0.045 0.025" rgba="0.55 0.2 0.65 1"/></body>""",
}
SCENE_OF_TASK = dict(zip(TASKS, OBJECTS))


def scene_xml(scene: str, size: int, *, lights: str = "recorded") -> str:
    """The scene's MJCF. ``lights="dataset"``: the lights and floor colours the dataset's frames
    were drawn with (another 'renderer'), same geometry."""
    if lights == "recorded":
        head, lamp, floor = 'ambient="0.35 0.35 0.35" diffuse="0.55 0.55 0.55"', 'diffuse="0.5 0.5 0.5"', 'rgb1="0.32 0.33 0.36" rgb2="0.5 0.5 0.55"'
    else:
        head, lamp, floor = 'ambient="0.5 0.48 0.45" diffuse="0.35 0.35 0.33"', 'diffuse="0.75 0.7 0.6"', 'rgb1="0.22 0.22 0.26" rgb2="0.4 0.4 0.47"'
    return f"""<mujoco model="focal-prep-{scene}">
  <compiler angle="radian"/>
  <option timestep="0.002"/>
  <visual><headlight {head} specular="0.05 0.05 0.05"/><global offwidth="{size}" offheight="{size}"/></visual>
  <default><geom group="1" contype="0" conaffinity="0"/></default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" {floor} width="64" height="64"/>
    <material name="floor" texture="grid" texrepeat="6 6"/>
  </asset>
  <worldbody>
    <light pos="0.3 0.2 2.5" dir="-0.1 -0.1 -1" {lamp}/>
    <geom name="floor" type="plane" size="3 3 0.1" material="floor"/>
    <body name="table" pos="0 0 0.4"><geom type="box" size="0.45 0.55 0.4" rgba="0.78 0.74 0.66 1"/></body>
    <camera name="agentview" pos="0.75 0 1.32" xyaxes="0 1 0 -0.55 0 0.83" fovy="55"/>{ROBOT}{OBJECTS[scene]}
  </worldbody>
</mujoco>"""


def entity_of_geom(model, entities: list[str]) -> np.ndarray:
    """geom id + 1 -> entity index + 1, from this module's own table of which bodies make up
    which entity (independent of the replay source's resolver, so tests can compare)."""
    import mujoco

    members = {
        "red_block_1": {"red_block_1_main"}, "plate_1": {"plate_1_main"}, "bowl_1": {"bowl_1_main"},
        "wooden_cabinet_1": {"wooden_cabinet_1_main", "wooden_cabinet_1_cabinet_bottom", "wooden_cabinet_1_cabinet_bottom_handle"},
        "wooden_cabinet_1_top_region": {"wooden_cabinet_1_cabinet_top", "wooden_cabinet_1_cabinet_top_handle"},
    }
    lut = np.zeros(model.ngeom + 1, np.uint8)
    for g in range(model.ngeom):
        body = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(model.geom_bodyid[g])) or ""
        for i, e in enumerate(entities):
            if body in members[e]:
                lut[g + 1] = i + 1
    return lut


def free_base(scene: str) -> int:
    """qpos index of the first free joint: the arm's 3 hinges, then (cabinet) the 2 drawer slides."""
    return 3 if scene == "blocks" else 5


def trajectory(model, scene: str, seed: int, frames: int) -> np.ndarray:
    """qpos per frame [T, nq]: the arm sweeps, objects are placed by the seed and move."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, frames)
    q = np.zeros((frames, model.nq))
    phase = rng.uniform(0, np.pi, 3)
    q[:, 0] = rng.uniform(-0.5, 0.5) + 0.6 * np.sin(2.2 * np.pi * t + phase[0])
    q[:, 1] = 0.1 + 0.15 * np.sin(1.7 * np.pi * t + phase[1])
    q[:, 2] = 0.45 + 0.2 * np.sin(2.6 * np.pi * t + phase[2])
    base = free_base(scene)

    def place(i: int, xyz) -> None:  # free joint i: position + identity quaternion
        q[:, base + 7 * i : base + 3 + 7 * i] = xyz
        q[:, base + 3 + 7 * i] = 1.0

    ramp = np.clip((t - 0.25) / 0.5, 0, 1)[:, None]
    if scene == "blocks":
        block0 = np.array([rng.uniform(-0.05, 0.15), rng.uniform(0.05, 0.3), 0.83])
        plate = np.array([rng.uniform(0.0, 0.2), rng.uniform(-0.35, -0.1), 0.805])
        lift = 0.12 * np.sin(np.pi * ramp)
        place(0, block0 + ramp * (plate + [0, 0, 0.035] - block0) + lift * [0, 0, 1])
        place(1, plate)
        place(2, [rng.uniform(-0.25, -0.1), rng.uniform(-0.1, 0.3), 0.825])
    else:
        q[:, 4] = 0.15 * ramp[:, 0]  # the top drawer opens; the bottom one (q[:, 3]) stays shut
        bowl0 = np.array([rng.uniform(0.0, 0.2), rng.uniform(0.0, 0.25), 0.825])
        place(0, bowl0 + ramp * (np.array([0.3, -0.32, 1.02]) - bowl0))
        place(1, [rng.uniform(-0.2, -0.05), rng.uniform(0.15, 0.35), 0.825])
    return q


def states_of(model, qpos: np.ndarray) -> np.ndarray:
    """robosuite's flattened state per frame: [time, qpos, qvel], qvel by finite differences."""
    import mujoco

    T = len(qpos)
    dt = 1.0 / FPS
    qvel = np.zeros((T, model.nv))
    for i in range(1, T):
        mujoco.mj_differentiatePos(model, qvel[i], dt, qpos[i - 1], qpos[i])
    return np.concatenate([np.arange(T)[:, None] * dt, qpos, qvel], axis=1)


def make_scenes_demo(out: Path, episodes_per_task: int = 2, size: int = 64, frames: int = 20, seed: int = 0, write_config: bool = True,
                     video: bool = False) -> Path:
    """Write dataset/ (LeRobot v3.0; images as PNG, or AV1 video with ``video``), raw/demo.hdf5,
    raw/demo_listdir.hdf5, truth/, tasks.yaml and run.yaml under ``out``; returns the run
    config's path."""
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import mujoco
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    kind = "video" if video else "image"
    features = {k: {"dtype": kind, "shape": (size, size, 3), "names": ["height", "width", "channel"]} for k in CAMERAS}
    features["actions"] = {"dtype": "float32", "shape": (7,), "names": None}
    ds = LeRobotDataset.create("focal-prep/scenes-demo", fps=FPS, features=features, root=out / "dataset", use_videos=video)
    raw: list[dict[str, Any]] = []
    plan = [(task, seed * 1000 + 10 * k + i) for k in range(episodes_per_task) for i, task in enumerate(TASKS)]
    for ep, (task, ep_seed) in enumerate(plan):
        scene = SCENE_OF_TASK[task]
        rec_xml, ds_xml = scene_xml(scene, size), scene_xml(scene, size, lights="dataset")
        rec_model, ds_model = mujoco.MjModel.from_xml_string(rec_xml), mujoco.MjModel.from_xml_string(ds_xml)
        qpos = trajectory(rec_model, scene, ep_seed, frames)
        states = states_of(rec_model, qpos)
        data = mujoco.MjData(ds_model)
        seg_data = mujoco.MjData(rec_model)
        renderer = mujoco.Renderer(ds_model, size, size)
        seg_renderer = mujoco.Renderer(rec_model, size, size)
        seg_renderer.enable_segmentation_rendering()
        lut = entity_of_geom(rec_model, TASKS[task])
        truth: dict[str, list[np.ndarray]] = {v: [] for v in CAMERAS}
        gamma = 1.0 if scene == "blocks" else 0.8
        opt = mujoco.MjvOption()
        for t in range(frames):
            for d in (data, seg_data):
                d.qpos[:] = qpos[t]
                mujoco.mj_forward(ds_model if d is data else rec_model, d)
            row: dict[str, Any] = {"task": task, "actions": _action(qpos, t, free_base(scene))}
            for view, cam in CAMERAS.items():
                renderer.update_scene(data, camera=cam, scene_option=opt)
                img = renderer.render()  # top-down, as datasets store images
                if gamma != 1.0:
                    img = np.round(255.0 * (img / 255.0) ** gamma).astype(np.uint8)
                row[view] = img
                seg_renderer.update_scene(seg_data, camera=cam, scene_option=opt)
                s = seg_renderer.render()
                ids = np.where(s[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), s[..., 0], -1)
                truth[view].append(lut[ids + 1])
            ds.add_frame(row)
        ds.save_episode()
        renderer.close()
        seg_renderer.close()
        write_npz_atomic(out / "truth" / f"episode_{ep:06d}.npz", {f"seg|{v}": np.stack(truth[v]) for v in CAMERAS})
        raw.append({"states": states, "actions": np.stack([_action(qpos, t, free_base(scene)) for t in range(frames)]), "model_file": rec_xml,
                    "task": task, "seed": ep_seed})
    ds.finalize()
    write_robosuite_hdf5(out / "raw" / "demo.hdf5", raw, list(range(len(raw))))
    write_robosuite_hdf5(out / "raw" / "demo_listdir.hdf5", raw, [i for i in LISTDIR_ORDER if i < len(raw)] + list(range(len(LISTDIR_ORDER), len(raw))))
    manifest = {"tasks": [{"task": t, "entities": ents, "subtasks": [{"description": t, "entities": ents}]} for t, ents in TASKS.items()]}
    import yaml

    (out / "tasks.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    if write_config:
        (out / "run.yaml").write_text(yaml.safe_dump(run_config(), sort_keys=False))
    write_json_atomic(out / "truth" / "meta.json", {"entities": TASKS, "episodes": {str(i): {"task": r["task"], "seed": r["seed"]} for i, r in enumerate(raw)},
                                                    "listdir_order": LISTDIR_ORDER})
    return out / "run.yaml"


def _action(qpos: np.ndarray, t: int, base: int) -> np.ndarray:
    """A per-frame command: the arm's joint step, the first object's step, the gripper."""
    nxt = qpos[min(t + 1, len(qpos) - 1)]
    a = np.zeros(7, np.float32)
    a[:3] = (nxt[:3] - qpos[t, :3]) * 10
    a[3:6] = (nxt[base : base + 3] - qpos[t, base : base + 3]) * 10
    a[6] = 1.0 if t >= len(qpos) // 2 else -1.0
    return a


def write_robosuite_hdf5(path: Path, episodes: list[dict[str, Any]], order: list[int]) -> None:
    """robosuite's gather layout: ``data/demo_<n>`` numbered from 1 in ``order`` (recording
    indices), attributes ``model_file``; ``data`` attributes ``env`` and ``date``."""
    import h5py

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        data.attrs["env"] = "FocalPrepScenes"
        data.attrs["env_info"] = json.dumps({"fps": FPS})
        for n, i in enumerate(order, start=1):
            e = episodes[i]
            g = data.create_group(f"demo_{n}")
            g.create_dataset("states", data=e["states"])
            g.create_dataset("actions", data=e["actions"])
            g.attrs["model_file"] = e["model_file"]
            g.attrs["ep_meta"] = json.dumps({"task": e["task"], "seed": e["seed"], "recorded_as": i})
    os.replace(tmp, path)


def run_config(raw: str = "raw/demo.hdf5", episode_map: str = "index") -> dict[str, Any]:
    return {
        "dataset": {"root": "dataset", "repo_id": "focal-prep/scenes-demo"},
        "tasks": "tasks.yaml",
        "views": {"geometry": ["image", "wrist_image"], "motion": "image"},
        "horizon": 5, "clip_frames": 4,
        "output_root": "out",
        "on_bad_episode": "exclude",
        "stages": {
            "annotate": {"annotator": "gripper-events", "state_key": "actions", "gripper_dims": [6]},
            "masks": {"source": "replay", "format": "robomimic-hdf5", "path": raw, "cameras": dict(CAMERAS), "orientation": "flipud",
                      "episode_map": episode_map, "kinematics": "state", "alignment": {"view": "image", "max_offset": 2}},
            "geometry": {"teacher": {"kind": "patch-stats-reference", "mode": "crop"}},
            "motion": {"teacher": {"kind": "dis-flow-reference", "flow_size": 64}},
            "release": {"name": "scenes-demo", "version": "1"},
        },
    }
