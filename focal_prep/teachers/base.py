"""Teacher interfaces and the factory that builds one from the run config."""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from ..math.coverage import GridMap


class GeometryTeacher(Protocol):
    """Runs once per frame on all geometry views jointly, in the configured order."""

    dim: int

    def grid_map(self, height: int, width: int) -> GridMap: ...

    def features(self, frames: np.ndarray) -> np.ndarray:
        """uint8 [B, V, H, W, 3] -> float32 [B, V, rows*cols, dim] (patch tokens, row-major)."""
        ...

    def identity(self) -> dict[str, Any]:
        """model, checkpoint_sha256, preprocessing, layer, dim: recorded in the manifest."""
        ...


class MotionTeacher(Protocol):
    """Runs once per clip (anchor first, then K future frames)."""

    dim: int

    def grid_map(self, height: int, width: int) -> GridMap: ...

    def features(self, clip: np.ndarray) -> np.ndarray:
        """uint8 [K+1, H, W, 3] -> float32 [rows*cols, dim] at time index 0 (the anchor)."""
        ...

    def identity(self) -> dict[str, Any]: ...


def make_geometry_teacher(params: Any) -> GeometryTeacher:
    if params.kind == "patch-stats-reference":
        from .reference import PatchStatsGeometryTeacher

        return PatchStatsGeometryTeacher(mode=params.mode, seed=params.seed)
    if params.kind == "vggt":
        raise NotImplementedError("the VGGT backend is not built yet; use kind 'patch-stats-reference'")
    raise ValueError(f"unknown geometry teacher {params.kind!r}")


def make_motion_teacher(params: Any) -> MotionTeacher:
    if params.kind == "dis-flow-reference":
        from .reference import DISFlowMotionTeacher

        return DISFlowMotionTeacher(flow_size=params.flow_size, seed=params.seed)
    if params.kind == "track4world":
        raise NotImplementedError("the Track4World backend is not built yet; use kind 'dis-flow-reference'")
    raise ValueError(f"unknown motion teacher {params.kind!r}")
