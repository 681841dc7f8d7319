"""Camera calibration and the end effector of a simulator episode, from its recorded MuJoCo
states and model (the ``replay`` readers' layouts: robomimic / LIBERO HDF5, RoboCasa extras).

Per frame the recorded state (robosuite's flattened ``[time, qpos, qvel]``) is set and
forwarded (no rendering); MuJoCo's ``cam_xpos`` / ``cam_xmat`` give each camera's pose (a wrist
camera moves with the hand, so the extrinsics are per frame), ``cam_fovy`` and the dataset's
image size its intrinsics (``cameras.mujoco_intrinsics``), and the end-effector site's
``site_xpos`` the point ``focal-prep inspect`` projects into every view. Imported only by runs
that calibrate from a simulator (the qc stage names this module in its code fingerprint then).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import DataError
from .cameras import mujoco_intrinsics, mujoco_world_from_camera

GRIP_SITE_SUFFIX = "grip_site"  # robosuite's end-effector site: gripper0_right_grip_site (1.5), gripper0_grip_site (LIBERO's 1.4)


@dataclass
class SimCalibration:
    views: list[str]
    K: np.ndarray  # [V, 3, 3]
    sizes: list[tuple[int, int]]  # (height, width) per view
    world_from_camera: np.ndarray  # [T, V, 4, 4]
    moving: list[bool]  # per view: the camera is attached to a moving body
    cameras: dict[str, str]  # view -> MuJoCo camera
    end_effector: np.ndarray | None  # [T, 3] world position of the end-effector site
    end_effector_site: str | None
    raw: str  # the raw episode's key


def index_key(reader: Any, fmt: str, episode_index: int, *, file: str) -> str:
    """The raw episode paired by index (as the ``replay`` source pairs them)."""
    keys = reader.keys()
    if fmt == "robocasa-extras":
        key = f"episode_{episode_index:06d}"
        if key not in keys:
            raise DataError(f"no raw episode for dataset episode {episode_index}", file=file, episode=episode_index)
        return key
    if episode_index >= len(keys):
        raise DataError(f"no raw episode for dataset episode {episode_index}: the file has {len(keys)}", file=file, episode=episode_index)
    return keys[episode_index]


def raw_episode_digest(reader: Any, key: str) -> str:
    return hashlib.sha256(reader.content_digest(key)).hexdigest()


def end_effector_site(model: Any, wanted: str | None, *, file: str, episode: int) -> int | None:
    """The site id of the end effector: the named one, else the first site whose name ends with
    ``grip_site`` (robosuite), else None."""
    import mujoco

    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, i) or "" for i in range(model.nsite)]
    if wanted is not None:
        if wanted not in names:
            raise DataError(f"the model has no site {wanted!r} (sites ending in {GRIP_SITE_SUFFIX!r}: "
                            f"{[n for n in names if n.endswith(GRIP_SITE_SUFFIX)]})", file=file, episode=episode, field="stages.qc.calibration.end_effector_site")
        return names.index(wanted)
    return next((i for i, n in enumerate(names) if n.endswith(GRIP_SITE_SUFFIX)), None)


def calibrate(model: Any, states: np.ndarray, cameras: dict[str, str], sizes: dict[str, tuple[int, int]], orientations: dict[str, str],
              *, kinematics: str = "state", site: str | None = None, raw: str = "", file: str = "", episode: int = -1) -> SimCalibration:
    """Intrinsics and per-frame extrinsics of every view, and the end effector, over ``states``
    (one per dataset frame). ``kinematics='previous-substep'``: the pose robosuite drew its
    observation with (one physics substep behind the recorded qpos, as the replay source)."""
    import mujoco

    from ..masks.replay import camera_id, check_state_width

    check_state_width(model, states, file=file, episode=episode)
    views = list(cameras)
    cids = [camera_id(model, cameras[v], file=file, episode=episode) for v in views]
    K = []
    for v, c in zip(views, cids):
        if model.cam_sensorsize[c][1] > 0:
            raise DataError(f"camera {cameras[v]!r} is defined by sensorsize/focal intrinsics; only fovy cameras are calibrated",
                            file=file, episode=episode, field=f"cameras.{v}")
        h, w = sizes[v]
        K.append(mujoco_intrinsics(float(model.cam_fovy[c]), w, h, orientations.get(v, "flipud")))
    sid = end_effector_site(model, site, file=file, episode=episode)
    d = mujoco.MjData(model)
    nq, nv = model.nq, model.nv
    T = len(states)
    poses = np.zeros((T, len(views), 4, 4))
    ee = np.zeros((T, 3)) if sid is not None else None
    for t, s in enumerate(states):
        d.time = s[0]
        d.qpos[:] = s[1 : 1 + nq]
        d.qvel[:] = s[1 + nq : 1 + nq + nv]
        if kinematics == "previous-substep":
            mujoco.mj_integratePos(model, d.qpos, d.qvel, -model.opt.timestep)
        try:
            mujoco.mj_forward(model, d)
        except ValueError as e:
            raise DataError(f"cannot set state: {e}", file=file, episode=episode, frame=t, field="states") from None
        for i, c in enumerate(cids):
            poses[t, i] = mujoco_world_from_camera(d.cam_xpos[c], d.cam_xmat[c])
        if ee is not None:
            ee[t] = d.site_xpos[sid]
    # a camera moves when it hangs below the world body or tracks something (mode != fixed)
    moving = [bool(model.cam_bodyid[c] != 0 or model.cam_mode[c] != 0) for c in cids]
    site_name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, sid) if sid is not None else None
    return SimCalibration(views, np.stack(K), [sizes[v] for v in views], poses, moving, dict(cameras), ee, site_name, raw)
