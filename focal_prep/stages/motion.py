"""motion: the Track4World-role teacher pass of one episode, one clip per call, cached as
per-atom sums of the anchor's agent-view masks.

Clip for anchor t: frames t, tau_1..tau_K with tau_k = t + round(k*H/K) (ignoring subtask
boundaries); features at time index 0 on the teacher's 45x45 grid. Anchors whose clip runs
past the episode cost no teacher call: their atoms keep their masses (for QA) and zero sums.
``pool`` builds the Eq. 3 targets; nothing here reads an annotation.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..components import require_installed
from ..config import MOTION_TEACHERS, RunConfig
from ..engine import UnitContext
from ..math.schedule import clip_complete, clip_frames
from ..teachers import make_motion_teacher, motion_teacher_identity
from ..teachers.base import check_precision, with_resolved_paths
from .common import ATOMS_FILE, MASKS_FILE, AtomSums, BackendStage, read_masks
from .teacher_pass import episode_atoms, run_teacher


class MotionStage(BackendStage):
    name = "motion"
    version = "3"  # 3: atoms.npz records the masks file and the partition checksums it was computed from (pool checks them)
    registry = MOTION_TEACHERS
    field_path = "stages.motion.teacher"
    decodes = True
    reads = {"ingest": (), "masks": (MASKS_FILE,)}

    def component(self, config: RunConfig):
        return config.stages.motion.teacher

    def params(self, config: RunConfig) -> dict[str, Any]:
        p = config.stages.motion
        return {"teacher": motion_teacher_identity(with_resolved_paths(p.teacher, config), self.unit_gpus(config)), "view": config.views.motion,
                "horizon": config.horizon, "clip_frames": config.clip_frames}

    def check(self, config: RunConfig, episodes) -> None:
        require_installed("stages.motion.teacher.kind", MOTION_TEACHERS, config.stages.motion.teacher)

    def run(self, ctx: UnitContext) -> dict[str, Any]:
        ep = ctx.episode
        assert ep is not None
        tp = ctx.config.stages.motion.teacher
        teacher = make_motion_teacher(with_resolved_paths(tp, ctx.config))  # built once per worker process
        check_precision(teacher, ctx.params["teacher"], self.field_path)
        view, H, K = ctx.params["view"], ctx.params["horizon"], ctx.params["clip_frames"]
        masks = read_masks(ctx.upstream["masks"])
        frames = ctx.source.frames(ep, view)
        T = ep.length
        gm = teacher.grid_map(*masks.shapes[view])
        atoms = episode_atoms(masks, view, gm, range(T))
        complete = clip_complete(T, H, K)
        anchors = [np.array([t]) for t in np.nonzero(complete)[0]]
        res = run_teacher(
            anchors,
            prepare=lambda idx: teacher.prepare(frames[clip_frames(int(idx[0]), H, K)]),
            forward=teacher.forward,
            atoms=[atoms],
            n_patches=gm.grid[0] * gm.grid[1],
            entities=masks.entities,
            episode=ep.episode_index,
            what="motion teacher features",
            expand=lambda f: f[None, None],  # [P, D] -> [B=1, V=1, P, D]
            workers=tp.prepare_workers,
        )
        res = _with_incomplete_anchors(res, atoms, complete, teacher.dim)
        res.seal(ctx.upstream["masks"] / MASKS_FILE, T, 1).save(ctx.out_dir / ATOMS_FILE)
        return {"clips": int(complete.sum()), "atoms": int(len(res.code))}


def _with_incomplete_anchors(res: AtomSums, atoms: dict, complete: np.ndarray, dim: int) -> AtomSums:
    """Add the atoms of anchors without a clip (zero sums, real masses), rows sorted by frame."""
    extra = [t for t in range(len(complete)) if not complete[t]]
    f = [res.frame] + [np.full(len(atoms[t][0]), t, np.int32) for t in extra]
    c = [res.code] + [atoms[t][0].astype(np.int64) for t in extra]
    m = [res.mass] + [atoms[t][1].sum(axis=1) for t in extra]
    # an episode no longer than the horizon has no clip at all: no teacher rows, every anchor here
    s = [res.sums.reshape(len(res.code), dim)] + [np.zeros((len(atoms[t][0]), dim), np.float32) for t in extra]
    frame = np.concatenate(f).astype(np.int32)
    code = np.concatenate(c)
    order = np.lexsort((code, frame))
    return AtomSums(res.entities, frame[order], np.zeros(len(order), np.int16), code[order],
                    np.concatenate(s).reshape(-1, dim)[order], np.concatenate(m)[order], complete)
