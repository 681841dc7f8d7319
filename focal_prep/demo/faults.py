"""The synthetic tabletop with injected faults: what ``focal-prep qc`` must find (issue 29).

Episodes of the drawn demo (``demo/synthetic.py``), each written like a real recording: a
``next.success`` column (true on the last frame of a successful episode) and an
``acquisition_time`` clock (seconds since a recording start, 2 ms of jitter), as ``convert
mcap`` writes it. Every episode but the clean ones carries exactly one fault (``FAULTS``):

- ``idle``: the robot stops for 3 s mid-episode (zero motion commands, the gripper held);
- ``frozen:wrist_image``: the wrist camera repeats one frame for 1.5 s while the arm moves;
- ``black:image``: one black frame in the agent view;
- ``timestamp_gap``: the clock jumps 0.5 s between two frames;
- ``failed``: ``next.success`` is false throughout;
- ``state_jump``: one frame's state is off by 0.3 (a sensor glitch).

``faults.json`` lists, per episode, the flags injected; ``benchmarks/qc_faults.py`` and the
tests compare it with what the qc stage finds. Deterministic for a seed.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import yaml

from ..atomic import write_json_atomic, write_npz_atomic
from . import synthetic

FPS = synthetic.FPS
# episode -> the flags its fault must raise (empty: clean)
FAULTS: dict[int, list[str]] = {0: [], 1: [], 2: ["idle"], 3: ["frozen:wrist_image"], 4: ["black:image"], 5: ["timestamp_gap"], 6: ["failed"], 7: ["state_jump"]}
IDLE_FRAMES, FROZEN_FRAMES, GAP_S, JUMP = 30, 15, 0.5, 0.3


def _episode(task: str, frames: list, size: int) -> dict:
    r = synthetic.render_episode(frames, size)
    st, act = synthetic.state_actions(frames)
    return {"task": task, "image": r["image"], "wrist_image": r["wrist_image"], "seg|image": r["image_seg"], "seg|wrist_image": r["wrist_image_seg"],
            "state": st, "actions": act}


def inject(ep: dict, faults: list[str], rng: np.random.Generator, starts: list[int]) -> tuple[dict, list[int]]:
    """The episode with its faults applied (arrays copied), and its subtask starts."""
    e = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in ep.items()}
    T = len(e["state"])
    e["success"] = np.zeros(T, bool)
    e["success"][-1] = True
    if "idle" in faults:  # hold the scene still for IDLE_FRAMES frames after frame k
        k = T // 2
        for key in ("image", "wrist_image", "seg|image", "seg|wrist_image", "state"):
            e[key] = np.concatenate([e[key][: k + 1], np.repeat(e[key][k : k + 1], IDLE_FRAMES, axis=0), e[key][k + 1 :]])
        hold = np.zeros((IDLE_FRAMES, e["actions"].shape[1]), np.float32)
        hold[:, 6] = e["actions"][k, 6]
        e["actions"] = np.concatenate([e["actions"][: k + 1], hold, e["actions"][k + 1 :]])
        e["actions"][k, :6] = 0  # frame k's command brings the arm to rest (its successor is frame k again)
        starts = [s if s <= k else s + IDLE_FRAMES for s in starts]
        T = len(e["state"])
        e["success"] = np.zeros(T, bool)
        e["success"][-1] = True
    if "frozen:wrist_image" in faults:  # the wrist camera repeats one frame while the arm moves
        moving = np.nonzero(np.linalg.norm(e["actions"][:, :2], axis=1) > 0)[0]
        k = int(moving[len(moving) // 4])
        e["wrist_image"][k + 1 : k + 1 + FROZEN_FRAMES] = e["wrist_image"][k]
    if "black:image" in faults:
        e["image"][T // 3] = 0
    if "failed" in faults:
        e["success"][:] = False
    if "state_jump" in faults:
        e["state"][T // 2, 0] += JUMP
    t = 0.01 + np.arange(T) / FPS + rng.normal(0.0, 0.002, T)
    if "timestamp_gap" in faults:
        t[T // 2 :] += GAP_S
    e["acquisition_time"] = t
    return e, starts


def make_faults_demo(out: Path, size: int = 64, seed: int = 0) -> Path:
    """Write dataset/ (LeRobot v3.0), sidecar/, ground_truth.json, faults.json, tasks.yaml and
    run.yaml under ``out``: one episode per entry of ``FAULTS``."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    features = {
        **synthetic.dataset_features(size),
        "acquisition_time": {"dtype": "float64", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
    }
    ds = LeRobotDataset.create("focal-prep/faults-demo", fps=FPS, features=features, root=out / "dataset", use_videos=True)
    rng = np.random.default_rng(seed)
    tasks = list(synthetic.TASKS)
    gt, meta_eps = {}, {}
    for ep, faults in FAULTS.items():
        task = tasks[ep % len(tasks)]
        frames, starts = synthetic._script(task, rng)
        e, starts = inject(_episode(task, frames, size), faults, rng, starts)
        for t in range(len(e["state"])):
            ds.add_frame({"image": e["image"][t], "wrist_image": e["wrist_image"][t], "state": e["state"][t], "actions": e["actions"][t],
                          "acquisition_time": e["acquisition_time"][t : t + 1], "next.success": e["success"][t : t + 1], "task": task})
        ds.save_episode()
        write_npz_atomic(out / "sidecar" / f"episode_{ep:06d}.npz", {"seg|image": e["seg|image"][:, ::-1], "seg|wrist_image": e["seg|wrist_image"][:, ::-1]})
        meta_eps[str(ep)] = {"length": len(e["state"])}
        gt[str(ep)] = [{"start": s, "description": d, "entities": en} for s, (d, en) in zip(starts, synthetic.TASKS[task])]
    ds.finalize()
    write_json_atomic(out / "sidecar" / "meta.json", {
        "format": "focal-prep/sim-sidecar@1", "entities": synthetic.ENTITIES,
        "views": {v: {"height": size, "width": size, "orientation": "flipud"} for v in ("image", "wrist_image")},
        "episodes": meta_eps, "generator": {"name": "focal_prep.demo.faults", "seed": seed, "size": size},
    })
    write_json_atomic(out / "ground_truth.json", {"format": "focal-prep/manual-annotations@1", "episodes": gt})
    write_json_atomic(out / "faults.json", {"format": "focal-prep/injected-faults@1", "episodes": {str(k): v for k, v in FAULTS.items()}})
    (out / "tasks.yaml").write_text(yaml.safe_dump(synthetic.task_manifest(), sort_keys=False))
    (out / "run.yaml").write_text(yaml.safe_dump(synthetic.run_config(release="faults-demo") | {"dataset": {"root": "dataset", "repo_id": "focal-prep/faults-demo"}}, sort_keys=False))
    return out
