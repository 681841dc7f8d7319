"""Is a simulator calibration right? Project the end effector with it and look at the gripper's
simulator mask (``benchmarks/calibration_check.py``, ``tests/test_calibration.py``).

The gripper's mask is rendered with MuJoCo's own renderer (element segmentation of the bodies
whose names start with the gripper's prefixes, as the ``replay`` source renders entities), at
the dataset's image size and orientation: an independent path from the calibration's math
(``cameras.py``: fovy -> K, cam_xpos/cam_xmat -> extrinsics). robosuite's end effector (its
``grip_site``) sits between the fingertips, where the gripper has no pixel when it is open, so
the check counts a projected end effector inside the mask's silhouette (its filled convex
hull) and reports, besides, how far it is from the nearest gripper pixel.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .cameras import project

GRIPPER_PREFIXES = ("gripper0_",)  # robosuite: gripper0_right_* (1.5), gripper0_* (LIBERO's 1.4)


def render_gripper_masks(model: Any, states: np.ndarray, cameras: dict[str, str], sizes: dict[str, tuple[int, int]], orientations: dict[str, str],
                         prefixes: tuple[str, ...] = GRIPPER_PREFIXES, kinematics: str = "state", alone: bool = False) -> dict[str, np.ndarray]:
    """view -> bool [T, H, W]: the pixels of the bodies named ``prefixes*`` (and their subtrees)
    in the dataset's orientation. ``alone``: every other geom hidden (nothing occludes them;
    ``model`` is changed: pass a copy of your own)."""
    from ..masks.replay import StateRenderer, body_entity, entity_lut
    from ..masks.sim import ORIENTATIONS

    lut = entity_lut(model, {"gripper": list(prefixes)}, file="gripper", episode=None)
    if alone:
        label, _ = body_entity(model, {"gripper": list(prefixes)})
        model.geom_group[label[model.geom_bodyid] == 0] = 5  # a group the renderer does not draw
    r = StateRenderer(model, lut, dict(sizes), kinematics=kinematics)
    out = {v: np.zeros((len(states), *sizes[v]), bool) for v in cameras}
    try:
        for t, s in enumerate(states):
            r.set_state(s)
            for v, cam in cameras.items():
                out[v][t] = r.labels(cam, sizes[v]) > 0
    finally:
        r.close()
    return {v: ORIENTATIONS[orientations.get(v, "flipud")](m) for v, m in out.items()}


def silhouette(mask: np.ndarray) -> np.ndarray:
    """The filled convex hull of a mask's pixels (bool, same shape)."""
    import cv2

    out = np.zeros(mask.shape, np.uint8)
    vv, uu = np.nonzero(mask)
    if len(vv):
        hull = cv2.convexHull(np.stack([uu, vv], axis=1).astype(np.int32))
        cv2.fillConvexPoly(out, hull, 1)
    return out.astype(bool)


def end_effector_check(K: np.ndarray, world_from_camera: np.ndarray, end_effector: np.ndarray, masks: np.ndarray) -> dict[str, Any]:
    """One view: K [3,3], world_from_camera [T,4,4], end effector [T,3], gripper masks [T,H,W]."""
    uv, front = project(K, world_from_camera, end_effector)
    T, H, W = masks.shape
    in_mask = in_sil = 0
    dist = []
    for t in range(T):
        if not front[t] or not masks[t].any():
            dist.append(np.inf)
            continue
        u, v = uv[t]
        ui, vi = int(round(u)), int(round(v))
        inside = 0 <= ui < W and 0 <= vi < H
        in_mask += bool(inside and masks[t, vi, ui])
        in_sil += bool(inside and silhouette(masks[t])[vi, ui])
        yy, xx = np.nonzero(masks[t])
        dist.append(float(np.sqrt(((xx - u) ** 2 + (yy - v) ** 2).min())))
    d = np.array(dist)
    return {"frames": T, "in_silhouette": in_sil, "in_mask": in_mask, "in_silhouette_fraction": in_sil / T if T else None,
            "in_mask_fraction": in_mask / T if T else None, "mean_px_to_mask": float(d[np.isfinite(d)].mean()) if np.isfinite(d).any() else None,
            "max_px_to_mask": float(d.max()) if T else None, "pixels": uv}


def unit_evidence(config: Any, unit_dir: Any, episode: int) -> dict[str, Any]:
    """What checking one qc unit of a simulator run needs: its stored ``views``, ``K`` [V,3,3],
    ``world_from_camera`` [T,V,4,4] and ``end_effector`` [T,3], and ``masks`` (view -> the
    gripper's mask [T,H,W] rendered from the raw states the calibration came from). Needs the
    replay extra (MuJoCo)."""
    import json
    from pathlib import Path

    from ..masks.replay import compile_model, remap_assets, resolve_search_folder
    from ..masks.replay_readers import open_reader
    from ..stages.qc import resolve_calibration

    d = Path(unit_dir)
    q = json.loads((d / "qc.json").read_text())["measurements"]["calibration"]
    if not q or q.get("source") != "mujoco":
        raise ValueError(f"{d}: episode {episode} has no MuJoCo calibration")
    with np.load(d / "frames.npz") as z:
        K, poses, ee = z["K"], z["world_from_camera"], z["end_effector"]
    cal = resolve_calibration(config, list(q["views"]))
    raw = open_reader(cal["format"], cal["path"]).read(q["raw"])
    base = config.source_path.parent if config.source_path is not None else None
    folders = [resolve_search_folder(e, base) for e in cal["asset_paths"]]
    model = compile_model(remap_assets(raw.model_xml, folders, file=raw.file, episode=episode), file=raw.file, episode=episode)
    off = cal["offset"]
    states = raw.states[off : off + len(ee)]
    sizes = {v: (q["views"][v]["height"], q["views"][v]["width"]) for v in cal["views"]}
    masks = render_gripper_masks(model, states, cal["cameras"], sizes, cal["orientations"], kinematics=cal["kinematics"])
    return {"views": list(cal["views"]), "K": K, "world_from_camera": poses, "end_effector": ee, "masks": masks}


def check_unit(config: Any, unit_dir: Any, episode: int) -> dict[str, dict[str, Any]]:
    """view -> ``end_effector_check`` of one qc unit of a simulator run."""
    e = unit_evidence(config, unit_dir, episode)
    return {v: end_effector_check(e["K"][i], e["world_from_camera"][:, i], e["end_effector"], e["masks"][v]) for i, v in enumerate(e["views"])}
