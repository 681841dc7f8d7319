"""geometry: the VGGT-role teacher pass of one episode, cached as per-atom sums.

The teacher sees all geometry views of a frame jointly, in the configured order (view 0 is
its reference frame). For every (frame, view, atom) the coverage-weighted sum of its patch
features and the atom's mass on the teacher's grid are stored (``atoms.npz``); ``pool`` turns
them into Eq. 1 targets for any annotation. Nothing here reads an annotation, so boundary
edits and reviews never re-run this stage.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..components import require_installed
from ..config import GEOMETRY_TEACHERS, RunConfig
from ..engine import UnitContext
from ..errors import DataError
from ..teachers import geometry_teacher_identity, make_geometry_teacher
from ..teachers.base import check_precision, with_resolved_paths
from .common import ATOMS_FILE, MASKS_FILE, BackendStage, read_masks
from .teacher_pass import decode_views, episode_atoms, run_teacher


class GeometryStage(BackendStage):
    name = "geometry"
    version = "3"  # 3: atoms.npz records the masks file and the partition checksums it was computed from (pool checks them)
    registry = GEOMETRY_TEACHERS
    field_path = "stages.geometry.teacher"
    decodes = True
    reads = {"ingest": (), "masks": (MASKS_FILE,)}

    def component(self, config: RunConfig):
        return config.stages.geometry.teacher

    def params(self, config: RunConfig) -> dict[str, Any]:
        p = config.stages.geometry
        return {"teacher": geometry_teacher_identity(with_resolved_paths(p.teacher, config), self.unit_gpus(config)), "views": list(config.views.geometry)}

    def check(self, config: RunConfig, episodes) -> None:
        require_installed("stages.geometry.teacher.kind", GEOMETRY_TEACHERS, config.stages.geometry.teacher)

    def run(self, ctx: UnitContext) -> dict[str, Any]:
        ep = ctx.episode
        assert ep is not None
        p = ctx.config.stages.geometry
        teacher = make_geometry_teacher(with_resolved_paths(p.teacher, ctx.config))  # built once per worker process
        check_precision(teacher, ctx.params["teacher"], self.field_path)
        views = ctx.params["views"]
        masks = read_masks(ctx.upstream["masks"])
        frames = decode_views(ctx.source, ep, views, p.teacher.prepare_workers)  # V x [T,H,W,3], cameras in parallel
        T = ep.length
        grids = [teacher.grid_map(*masks.shapes[v]) for v in views]
        atoms = [episode_atoms(masks, v, gm, range(T)) for v, gm in zip(views, grids)]
        if len({g.grid for g in grids}) > 1:
            sizes = {v: f"{masks.shapes[v][1]}x{masks.shapes[v][0]} -> {g.grid[1]}x{g.grid[0]} patches" for v, g in zip(views, grids)}
            raise DataError(f"the geometry views have different teacher grids ({sizes}); the teacher processes them jointly and needs one grid", episode=ep.episode_index, field="views.geometry")
        P = grids[0].grid[0] * grids[0].grid[1]
        B = p.teacher.batch_frames
        batches = [np.arange(b0, min(T, b0 + B)) for b0 in range(0, T, B)]
        res = run_teacher(
            batches,
            prepare=lambda idx: teacher.prepare(np.stack([np.stack([f[t] for f in frames]) for t in idx])),
            forward=teacher.forward,
            atoms=atoms,
            n_patches=P,
            entities=masks.entities,
            episode=ep.episode_index,
            what="geometry teacher features",
            workers=p.teacher.prepare_workers,
        )
        res.seal(ctx.upstream["masks"] / MASKS_FILE, T, len(views)).save(ctx.out_dir / ATOMS_FILE)
        return {"atoms": int(len(res.code)), "atoms_per_frame_view": round(len(res.code) / max(1, T * len(views)), 3)}
