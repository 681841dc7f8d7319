"""The simulator demo: scripted experts in robosuite (MuJoCo), as LIBERO and RoboCasa use.

Needs the ``sim`` extra (robosuite 1.5.1, mujoco 3.3.7) and headless rendering (OSMesa:
``MUJOCO_GL=osmesa`` with Debian's libosmesa6; set by this module when unset).

Environment: robosuite's ``Stack`` (Panda, table, red cube A, green cube B) extended with a
blue cube C. Tasks and subtasks (entities in brackets):

- "stack the red cube on the green cube, then the blue cube on the red cube":
  pick up the red cube [red_cube]; place the red cube on the green cube [red_cube,
  green_cube]; pick up the blue cube [blue_cube]; place the blue cube on the red cube
  [blue_cube, red_cube];
- "put the blue cube on the green cube": pick up the blue cube [blue_cube]; place the blue
  cube on the green cube [blue_cube, green_cube].

Cameras ``image`` (agentview) and ``wrist_image`` (robot0_eye_in_hand), 128 px, recorded at
10 fps (control at 20 Hz). Per frame: RGB (stored top-down, as LIBERO conversions do),
MuJoCo element segmentation mapped to entities with a lookup table (stored as rendered,
bottom-up: the sidecar declares ``flipud``), state f32[8] (eef position, eef axis-angle,
two finger positions), actions f32[7] (the OSC_POSE command). Ground truth: a subtask
starts on the first frame after the previous subtask's gripper motion has finished.

Also written: ``raw/demo.hdf5``, a robomimic-style file of the same episodes (per recorded
frame the simulator state robosuite flattens as ``[time, qpos, qvel]``, the model XML, the
episode metadata) for the ``replay`` mask source; its layout is in docs/replay.md.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic import write_json_atomic, write_npz_atomic

FPS = 10
CONTROL_HZ = 20
ENTITIES = ["red_cube", "green_cube", "blue_cube"]
INSTANCE_OF = {"red_cube": "cubeA", "green_cube": "cubeB", "blue_cube": "cubeC"}
TASKS = {
    "stack the red cube on the green cube, then the blue cube on the red cube": [
        ("pick up the red cube", ["red_cube"], ("pick", "red_cube")),
        ("place the red cube on the green cube", ["red_cube", "green_cube"], ("place", "red_cube", "green_cube")),
        ("pick up the blue cube", ["blue_cube"], ("pick", "blue_cube")),
        ("place the blue cube on the red cube", ["blue_cube", "red_cube"], ("place", "blue_cube", "red_cube")),
    ],
    "put the blue cube on the green cube": [
        ("pick up the blue cube", ["blue_cube"], ("pick", "blue_cube")),
        ("place the blue cube on the green cube", ["blue_cube", "green_cube"], ("place", "blue_cube", "green_cube")),
    ],
}
HALF = {"red_cube": 0.02, "green_cube": 0.025, "blue_cube": 0.02}
CAMERAS = {"image": "agentview", "wrist_image": "robot0_eye_in_hand"}


def make_env(size: int, seed: int):
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    import robosuite as suite
    from robosuite.environments.manipulation.stack import Stack
    from robosuite.models.objects import BoxObject

    class ThreeCubeStack(Stack):
        """robosuite's Stack with a third (blue) cube on the table."""

        def _load_model(self) -> None:
            super()._load_model()
            self.cubeC = BoxObject(name="cubeC", size_min=[0.02] * 3, size_max=[0.02] * 3, rgba=[0.1, 0.2, 1, 1])
            self.model.merge_objects([self.cubeC])
            self.placement_initializer.add_objects([self.cubeC])

    # (robosuite registers every environment subclass by its class name)
    np.random.seed(seed)
    env = suite.make(
        "ThreeCubeStack", robots="Panda", has_renderer=False, has_offscreen_renderer=True, use_camera_obs=True,
        camera_names=list(CAMERAS.values()), camera_heights=size, camera_widths=size, camera_segmentations="element",
        control_freq=CONTROL_HZ, horizon=2000, ignore_done=True,
    )
    # Warm up: robosuite's numba kernels compile on first use (unless cached); an episode
    # that ran while they compiled came out different from one run with them compiled.
    env.reset()
    for _ in range(3):
        env.step(np.zeros(env.action_dim))
    return env


def entity_lut(env) -> np.ndarray:
    """geom id -> entity index + 1 (0: no entity: table, robot, gripper, floor)."""
    m = env.sim.model
    lut = np.zeros(m.ngeom + 1, np.uint8)  # index 0 is geom id -1 (background)
    for g in range(m.ngeom):
        body = m.body_id2name(m.geom_bodyid[g]) or ""
        for i, ent in enumerate(ENTITIES):  # an entity is its object's body subtree: names share the prefix
            if body.startswith(f"{INSTANCE_OF[ent]}_"):
                lut[g + 1] = i + 1
    for i, ent in enumerate(ENTITIES):
        if not (lut == i + 1).any():
            raise RuntimeError(f"no geom of entity {ent} ({INSTANCE_OF[ent]}_*) in the model")
    return lut


def _body_pos(env, ent: str) -> np.ndarray:
    return np.array(env.sim.data.body_xpos[env.sim.model.body_name2id(f"{INSTANCE_OF[ent]}_main")])


def _axis_angle(quat_xyzw: np.ndarray) -> np.ndarray:
    x, y, z, w = quat_xyzw
    w = np.clip(w, -1, 1)
    s = np.sqrt(max(1 - w * w, 1e-12))
    return np.array([x, y, z]) / s * 2 * np.arccos(w)


class Recorder:
    def __init__(self, env, lut: np.ndarray, max_frames: int | None) -> None:
        self.env, self.lut, self.max_frames = env, lut, max_frames
        self.rgb: dict[str, list] = {k: [] for k in CAMERAS}
        self.seg: dict[str, list] = {k: [] for k in CAMERAS}
        self.state: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []
        self.sim_states: list[np.ndarray] = []  # robosuite's flattened [time, qpos, qvel] when each frame was observed
        self.model_xml = ""
        self.step_i = 0
        self.obs = None

    @property
    def frames(self) -> int:
        return len(self.state)

    @property
    def full(self) -> bool:
        return self.max_frames is not None and self.frames >= self.max_frames

    def step(self, action: np.ndarray) -> None:
        if self.step_i % (CONTROL_HZ // FPS) == 0 and not self.full:
            o = self.obs
            for k, cam in CAMERAS.items():
                self.rgb[k].append(o[f"{cam}_image"][::-1].copy())  # OpenGL bottom-up -> top-down
                self.seg[k].append(self.lut[o[f"{cam}_segmentation_element"][..., 0].astype(np.int64) + 1])  # as rendered
            self.state.append(np.concatenate([o["robot0_eef_pos"], _axis_angle(o["robot0_eef_quat"]), o["robot0_gripper_qpos"]]).astype(np.float32))
            self.actions.append(action.astype(np.float32))
            self.sim_states.append(self.env.sim.get_state().flatten())
        self.obs, _, _, _ = self.env.step(action)
        self.step_i += 1


def _go(rec: Recorder, target: np.ndarray, grip: float, tol: float = 0.008, max_steps: int = 80) -> None:
    for _ in range(max_steps):
        err = target - rec.obs["robot0_eef_pos"]
        if np.linalg.norm(err) < tol or rec.full:
            return
        a = np.zeros(7)
        a[:3] = np.clip(err * 12.0, -1, 1)
        a[6] = grip
        rec.step(a)


def _grip(rec: Recorder, grip: float, steps: int = 10) -> None:
    for _ in range(steps):
        if rec.full:
            return
        a = np.zeros(7)
        a[6] = grip
        rec.step(a)


def run_episode(env, task: str, lut: np.ndarray, seed: int, max_frames: int | None = None) -> tuple[Recorder, list[int]]:
    np.random.seed(seed)
    rec = Recorder(env, lut, max_frames)
    rec.obs = env.reset()
    rec.model_xml = env.sim.model.get_xml()  # hard reset: robosuite rebuilt the model
    OPEN, CLOSE = -1.0, 1.0
    starts = [0]
    for i, (_, _, op) in enumerate(TASKS[task]):
        if i > 0:
            starts.append(rec.frames)
        if op[0] == "pick":
            p = _body_pos(env, op[1])
            _go(rec, p + [0, 0, 0.08], OPEN)
            _go(rec, p + [0, 0, 0.0], OPEN, tol=0.005)
            _grip(rec, CLOSE, 12)
        else:
            obj, onto = op[1], op[2]
            _go(rec, rec.obs["robot0_eef_pos"] + [0, 0, 0.10], CLOSE)
            q = _body_pos(env, onto)
            top = q[2] + HALF[onto] + HALF[obj] + 0.012
            _go(rec, np.array([q[0], q[1], top + 0.06]), CLOSE)
            _go(rec, np.array([q[0], q[1], top]), CLOSE, tol=0.005)
            _grip(rec, OPEN, 10)
            _go(rec, rec.obs["robot0_eef_pos"] + [0, 0, 0.06], OPEN)
        if rec.full:
            break
    # rest: hold still for a second
    for _ in range(CONTROL_HZ):
        if rec.full:
            break
        a = np.zeros(7)
        a[6] = -1.0
        rec.step(a)
    return rec, [s for s in starts if s < rec.frames]


def task_manifest() -> dict:
    return {"tasks": [
        {"task": t, "entities": sorted({e for _, ents, _ in subs for e in ents}),
         "success_when": [f"on({op[1]}, {op[2]})" for _, _, op in subs if op[0] == "place"],  # the placements hold at the end
         "subtasks": [{"description": d, "entities": e} for d, e, _ in subs]}
        for t, subs in TASKS.items()
    ]}


def episode_plan(episodes_per_task: int, seed: int) -> list[tuple[str, int]]:
    return [(task, seed * 1000 + 10 * k + i) for k in range(episodes_per_task) for i, task in enumerate(TASKS)]


def make_robosuite_demo(out: Path, episodes_per_task: int = 2, size: int = 128, seed: int = 0, max_frames: int | None = None) -> dict[str, Any]:
    """Write dataset/ (LeRobot v3.0), sidecar/ and ground_truth.json under ``out``."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    env = make_env(size, seed)
    lut = entity_lut(env)
    features = {k: {"dtype": "video", "shape": (size, size, 3), "names": ["height", "width", "channel"]} for k in CAMERAS}
    features |= {"state": {"dtype": "float32", "shape": (8,), "names": None}, "actions": {"dtype": "float32", "shape": (7,), "names": None}}
    ds = LeRobotDataset.create("focal-prep/robosuite-demo", fps=FPS, features=features, root=out / "dataset", use_videos=True)
    gt, meta_eps, timings, raw_eps = {}, {}, [], []
    for ep, (task, ep_seed) in enumerate(episode_plan(episodes_per_task, seed)):
        t0 = time.perf_counter()
        rec, starts = run_episode(env, task, lut, ep_seed, max_frames)
        for t in range(rec.frames):
            ds.add_frame({"image": rec.rgb["image"][t], "wrist_image": rec.rgb["wrist_image"][t], "state": rec.state[t], "actions": rec.actions[t], "task": task})
        ds.save_episode()
        write_npz_atomic(out / "sidecar" / f"episode_{ep:06d}.npz", {f"seg|{k}": np.stack(rec.seg[k]) for k in CAMERAS})
        meta_eps[str(ep)] = {"length": rec.frames, "seed": ep_seed}
        subs = TASKS[task]
        gt[str(ep)] = [{"start": s, "description": subs[i][0], "entities": subs[i][1]} for i, s in enumerate(starts)]
        raw_eps.append({"states": np.stack(rec.sim_states), "actions": np.stack(rec.actions), "model_file": rec.model_xml,
                        "ep_meta": {"task": task, "lang": task, "seed": ep_seed, "episode_index": ep}})
        timings.append(time.perf_counter() - t0)
    ds.finalize()
    env.close()
    write_json_atomic(out / "sidecar" / "meta.json", {
        "format": "focal-prep/sim-sidecar@1",
        "entities": ENTITIES,
        "views": {k: {"height": size, "width": size, "orientation": "flipud", "camera": cam} for k, cam in CAMERAS.items()},
        "episodes": meta_eps,
        "generator": {"name": "focal_prep.demo.robosuite_demo", "seed": seed, "episodes_per_task": episodes_per_task, "size": size,
                      "max_frames": max_frames, "robosuite": _version("robosuite"), "mujoco": _version("mujoco")},
    })
    write_robomimic_hdf5(out / "raw" / "demo.hdf5", raw_eps, env_args={"env_name": "ThreeCubeStack", "type": 1, "env_kwargs": {
        "robots": "Panda", "camera_names": list(CAMERAS.values()), "camera_heights": size, "camera_widths": size, "control_freq": CONTROL_HZ}})
    write_json_atomic(out / "ground_truth.json", {"format": "focal-prep/manual-annotations@1", "episodes": gt})
    return {"seconds_per_episode": timings, "frames": [m["length"] for m in meta_eps.values()]}


def _portable_xml(xml: str) -> str:
    """Asset paths relative to robosuite's asset folder, so the file does not depend on where
    robosuite is installed (the replay source resolves them against its search folders)."""
    import robosuite

    assets = str(Path(robosuite.__file__).parent / "models" / "assets") + "/"
    return xml.replace(f'"{assets}', '"robosuite/models/assets/')


def write_robomimic_hdf5(path: Path, episodes: list[dict], env_args: dict) -> None:
    """robomimic's layout: data/demo_<i>/{states, actions}, attrs model_file (here gzip-compressed
    bytes, to keep the file small; plain text is read too) and ep_meta (JSON), data.attrs
    env_args (JSON) and total. Written to a temporary file, then renamed."""
    import gzip
    import json

    import h5py

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w", track_order=True) as f:
        data = f.create_group("data", track_order=True)
        data.attrs["env_args"] = json.dumps(env_args, sort_keys=True)
        data.attrs["total"] = int(sum(len(e["states"]) for e in episodes))
        for i, e in enumerate(episodes):
            g = data.create_group(f"demo_{i}")
            g.create_dataset("states", data=e["states"].astype(np.float64), compression="gzip", compression_opts=9, shuffle=True)
            g.create_dataset("actions", data=e["actions"].astype(np.float32), compression="gzip", compression_opts=9, shuffle=True)
            g.attrs["num_samples"] = len(e["states"])
            g.attrs["model_file"] = np.void(gzip.compress(_portable_xml(e["model_file"]).encode(), mtime=0))
            g.attrs["ep_meta"] = json.dumps(e["ep_meta"], sort_keys=True)
    os.replace(tmp, path)


def _version(name: str) -> str | None:
    from importlib import metadata

    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None
