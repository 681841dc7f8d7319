"""A synthetic tabletop: drawn shapes with exact segmentation and known subtask boundaries.

This is *not* a simulator (the robosuite demo is separate). It is small, fast and fully
deterministic for a seed, and writes exactly what a simulator demo writes: a LeRobot v3.0
dataset (through lerobot's writer), a lossless mask sidecar in the renderer's bottom-up
orientation (declared ``flipud``), the ground-truth subtask starts as a manual annotation
file, a task manifest and a run config.

Tasks:
- "put the bowl on the plate and close the drawer": pick the bowl (bowl), place it on the
  plate (bowl, plate), close the drawer (drawer);
- "put the cube in the box": pick the cube (cube), put it in the box (cube, box).
Two cameras: ``image`` (agent view, the whole table) and ``wrist_image`` (a 2x zoom that
follows the gripper). State f32[8] (gripper xy, zeros, two finger positions of opposite sign), actions f32[7].
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from ..atomic import write_json_atomic, write_npz_atomic

FPS = 10
ENTITIES = ["bowl", "plate", "drawer", "cube", "box"]
TASKS = {
    "put the bowl on the plate and close the drawer": [
        ("pick up the bowl", ["bowl"]),
        ("place the bowl on the plate", ["bowl", "plate"]),
        ("close the drawer", ["drawer"]),
    ],
    "put the cube in the box": [
        ("pick up the cube", ["cube"]),
        ("put the cube in the box", ["cube", "box"]),
    ],
}
OPEN, CLOSED = 0.04, 0.0
COLORS = {"bowl": (200, 60, 50), "plate": (235, 235, 225), "drawer": (120, 80, 40), "cube": (50, 90, 200), "box": (90, 150, 70)}


@dataclass
class Scene:
    gripper: np.ndarray  # xy in [0,1]
    finger: float
    objects: dict[str, np.ndarray]  # name -> xy centre
    drawer_open: float  # 0 closed .. 1 open
    task: str


def _render(scene: Scene, size: int, zoom: float = 1.0, center: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """RGB [S,S,3] uint8 and entity ids [S,S] uint8 (0 none, i+1 = ENTITIES[i]); gripper drawn
    last (it occludes entities but is not one)."""
    S = size
    c = np.array([0.5, 0.5]) if center is None else center

    def px(p: np.ndarray) -> tuple[int, int]:
        q = (np.asarray(p) - c) * zoom + 0.5
        return int(round(q[0] * S)), int(round(q[1] * S))

    def r(v: float) -> int:
        return max(1, int(round(v * S * zoom)))

    yy, xx = np.mgrid[0:S, 0:S]
    rgb = np.stack([120 + 40 * xx / S, 110 + 30 * yy / S, 90 + 0 * xx], axis=-1).astype(np.uint8)
    rgb[(xx // 8 + yy // 8) % 2 == 0] += 8  # a texture so that patches differ
    seg = np.zeros((S, S), np.uint8)

    def draw(name: str, fn) -> None:
        fn(rgb, COLORS[name])
        fn(seg, ENTITIES.index(name) + 1)

    if "drawer" in scene.objects:
        d = scene.objects["drawer"]
        depth = 0.05 + 0.15 * scene.drawer_open
        x0, y0 = px(d - np.array([0.12, 0.02]))
        x1, y1 = px(d + np.array([0.12, depth]))
        draw("drawer", lambda img, col: cv2.rectangle(img, (x0, y0), (x1, y1), col, -1))
    if "box" in scene.objects:
        b = scene.objects["box"]
        x0, y0 = px(b - 0.09)
        x1, y1 = px(b + 0.09)
        draw("box", lambda img, col: cv2.rectangle(img, (x0, y0), (x1, y1), col, -1))
    if "plate" in scene.objects:
        draw("plate", lambda img, col: cv2.circle(img, px(scene.objects["plate"]), r(0.1), col, -1))
    for name, rad in (("bowl", 0.06), ("cube", 0.045)):
        if name in scene.objects:
            p = scene.objects[name]
            if name == "bowl":
                draw(name, lambda img, col, p=p, rad=rad: cv2.circle(img, px(p), r(rad), col, -1))
            else:
                x0, y0 = px(p - rad)
                x1, y1 = px(p + rad)
                draw(name, lambda img, col, a=(x0, y0), b=(x1, y1): cv2.rectangle(img, a, b, col, -1))
    g = scene.gripper
    spread = 0.015 + scene.finger * 0.6
    for side in (-1, 1):
        a = px(g + np.array([side * spread, -0.03]))
        b = px(g + np.array([side * spread, 0.03]))
        cv2.line(rgb, a, b, (60, 60, 60), r(0.012))
        cv2.line(seg, a, b, 0, r(0.012))
    cv2.line(rgb, px(g + np.array([-spread, -0.03])), px(g + np.array([spread, -0.03])), (60, 60, 60), r(0.012))
    cv2.line(seg, px(g + np.array([-spread, -0.03])), px(g + np.array([spread, -0.03])), 0, r(0.012))
    return rgb, seg


def _moves(a: np.ndarray, b: np.ndarray, speed: float) -> list[np.ndarray]:
    n = max(2, int(np.ceil(np.linalg.norm(b - a) / speed)))
    return [a + (b - a) * (i / n) for i in range(1, n + 1)]


def _script(task: str, rng: np.random.Generator, speed_factor: float = 1.0) -> tuple[list[Scene], list[int]]:
    """Roll out the scripted expert. Returns the frames and the ground-truth subtask starts
    (a subtask starts on the frame after the previous one's gripper event completes).
    ``speed_factor`` > 1 moves faster: the same subtasks in fewer frames."""
    jitter = lambda: rng.uniform(-0.04, 0.04, 2)  # noqa: E731
    speed = rng.uniform(0.035, 0.05) * speed_factor
    start = np.array([0.5, 0.12]) + jitter()
    if task.startswith("put the bowl"):
        objs = {"bowl": np.array([0.25, 0.35]) + jitter(), "plate": np.array([0.72, 0.38]) + jitter(), "drawer": np.array([0.5, 0.72]) + jitter() * 0.5}
        carry, target, push = "bowl", "plate", True
    else:
        objs = {"cube": np.array([0.3, 0.6]) + jitter(), "box": np.array([0.7, 0.45]) + jitter()}
        carry, target, push = "cube", "box", False
    sc = Scene(start.copy(), OPEN, {k: v.copy() for k, v in objs.items()}, 1.0, task)
    frames: list[Scene] = []
    starts = [0]

    def emit() -> None:
        frames.append(Scene(sc.gripper.copy(), sc.finger, {k: v.copy() for k, v in sc.objects.items()}, sc.drawer_open, task))

    emit()
    for p in _moves(sc.gripper, sc.objects[carry], speed):
        sc.gripper = p
        emit()
    for f in np.linspace(OPEN, CLOSED, 4)[1:]:  # close
        sc.finger = float(f)
        emit()
    starts.append(len(frames))
    for p in _moves(sc.gripper, sc.objects[target], speed):
        sc.gripper = p
        sc.objects[carry] = p.copy()
        emit()
    for f in np.linspace(CLOSED, OPEN, 4)[1:]:  # release
        sc.finger = float(f)
        emit()
    if push:
        starts.append(len(frames))
        d = sc.objects["drawer"]
        handle = d + np.array([0.0, 0.05 + 0.15 * sc.drawer_open + 0.03])
        for p in _moves(sc.gripper, handle, speed):
            sc.gripper = p
            emit()
        for k in range(1, 7):
            sc.drawer_open = 1.0 - k / 6
            sc.gripper = d + np.array([0.0, 0.05 + 0.15 * sc.drawer_open + 0.03])
            emit()
    for p in _moves(sc.gripper, sc.gripper + np.array([0.0, -0.1]), speed):  # retreat
        sc.gripper = p
        emit()
    return frames, starts


def render_episode(frames: list[Scene], size: int) -> dict[str, np.ndarray]:
    agent, agent_seg, wrist, wrist_seg = [], [], [], []
    for sc in frames:
        a, s = _render(sc, size)
        w, ws = _render(sc, size, zoom=2.0, center=sc.gripper + np.array([0.0, 0.08]))
        agent.append(a), agent_seg.append(s), wrist.append(w), wrist_seg.append(ws)
    return {"image": np.stack(agent), "image_seg": np.stack(agent_seg), "wrist_image": np.stack(wrist), "wrist_image_seg": np.stack(wrist_seg)}


def state_actions(frames: list[Scene]) -> tuple[np.ndarray, np.ndarray]:
    st = np.zeros((len(frames), 8), np.float32)
    for i, sc in enumerate(frames):
        st[i, :2] = sc.gripper
        st[i, 6], st[i, 7] = sc.finger, -sc.finger  # finger joints have opposite signs, as in LIBERO
    act = np.zeros((len(frames), 7), np.float32)
    act[:-1, :2] = np.diff(st[:, :2], axis=0) * FPS
    act[:, 6] = np.where(st[:, 6] < OPEN / 2, 1.0, -1.0)
    return st, act


def generate(episodes_per_task: int, seed: int, speed_factor: float = 1.0) -> list[tuple[str, list[Scene], list[int]]]:
    out = []
    rng = np.random.default_rng(seed)
    for _ in range(episodes_per_task):
        for task in TASKS:
            frames, starts = _script(task, rng, speed_factor)
            out.append((task, frames, starts))
    return out


def dataset_features(size: int) -> dict[str, dict]:
    """The synthetic tabletop's LeRobot features: two camera videos, state and actions."""
    return {
        "image": {"dtype": "video", "shape": (size, size, 3), "names": ["height", "width", "channel"]},
        "wrist_image": {"dtype": "video", "shape": (size, size, 3), "names": ["height", "width", "channel"]},
        "state": {"dtype": "float32", "shape": (8,), "names": None},
        "actions": {"dtype": "float32", "shape": (7,), "names": None},
    }


def make_synthetic_demo(out: Path, episodes_per_task: int = 2, size: int = 128, seed: int = 0, write_config: bool = True, speed_factor: float = 1.0) -> Path:
    """Write dataset/, sidecar/, ground_truth.json (and, with ``write_config``, tasks.yaml and
    run.yaml) under ``out``. The shipped instance (demo/synthetic) is written without the
    configs: its run config and task manifest live in manifests/demo/. ``speed_factor`` 3
    gives episodes of about a third of the frames (tests that run models on every frame)."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    features = dataset_features(size)
    ds = LeRobotDataset.create("focal-prep/synthetic-demo", fps=FPS, features=features, root=out / "dataset", use_videos=True)
    gt: dict[str, list] = {}
    meta_eps = {}
    for ep, (task, frames, starts) in enumerate(generate(episodes_per_task, seed, speed_factor)):
        r = render_episode(frames, size)
        st, act = state_actions(frames)
        for t in range(len(frames)):
            ds.add_frame({"image": r["image"][t], "wrist_image": r["wrist_image"][t], "state": st[t], "actions": act[t], "task": task})
        ds.save_episode()
        # the "renderer" is bottom-up, like OpenGL: store segmentation as rendered, declare flipud
        write_npz_atomic(out / "sidecar" / f"episode_{ep:06d}.npz", {"seg|image": r["image_seg"][:, ::-1], "seg|wrist_image": r["wrist_image_seg"][:, ::-1]})
        meta_eps[str(ep)] = {"length": len(frames)}
        gt[str(ep)] = [{"start": s, "description": d, "entities": e} for s, (d, e) in zip(starts, TASKS[task])]
    ds.finalize()
    write_json_atomic(out / "sidecar" / "meta.json", {
        "format": "focal-prep/sim-sidecar@1",
        "entities": ENTITIES,
        "views": {v: {"height": size, "width": size, "orientation": "flipud"} for v in ("image", "wrist_image")},
        "episodes": meta_eps,
        "generator": {"name": "focal_prep.demo.synthetic", "seed": seed, "episodes_per_task": episodes_per_task, "size": size,
                      **({"speed_factor": speed_factor} if speed_factor != 1.0 else {})},
    })
    write_json_atomic(out / "ground_truth.json", {"format": "focal-prep/manual-annotations@1", "episodes": gt})
    if write_config:
        (out / "tasks.yaml").write_text(yaml.safe_dump(task_manifest(), sort_keys=False))
        (out / "run.yaml").write_text(yaml.safe_dump(run_config(), sort_keys=False))
    return out


def task_manifest() -> dict:
    return {"tasks": [
        {"task": t, "entities": sorted({e for _, ents in subs for e in ents}), "subtasks": [{"description": d, "entities": e} for d, e in subs]}
        for t, subs in TASKS.items()
    ]}


def run_config(output_root: str = "out", release: str = "synthetic-demo") -> dict:
    return {
        "dataset": {"root": "dataset", "repo_id": "focal-prep/synthetic-demo"},
        "tasks": "tasks.yaml",
        "views": {"geometry": ["image", "wrist_image"], "motion": "image"},
        "horizon": 10,
        "clip_frames": 10,
        "output_root": output_root,
        "stages": {
            "annotate": {"annotator": "manual", "path": "ground_truth.json"},
            "masks": {"source": "sim", "sidecar": "sidecar"},
            "motion": {"teacher": {"flow_size": 210}},
            "release": {"name": release, "version": "1"},
        },
    }
