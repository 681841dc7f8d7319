"""Teacher interfaces and the factory that builds one from the run config."""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from ..config import GEOMETRY_TEACHERS, MOTION_TEACHERS
from ..math.coverage import GridMap


class GeometryTeacher(Protocol):
    """Runs once per frame on all geometry views jointly, in the configured order.

    The work is split so that a stage can keep an accelerator busy: ``prepare`` is CPU work
    (preprocessing; thread-safe, run ahead of the model on worker threads) and ``forward``
    runs the model. ``forward`` may return a torch tensor that stays on the model's device:
    the stage reduces it there (coverage-weighted sums) and only the small sums leave it.
    """

    dim: int

    def grid_map(self, height: int, width: int) -> GridMap: ...

    def prepare(self, frames: np.ndarray) -> Any:
        """uint8 [B, V, H, W, 3] -> the model's input batch (e.g. a pinned float tensor)."""
        ...

    def forward(self, prepared: Any) -> Any:
        """-> float [B, V, rows*cols, dim] (patch tokens, row-major): np.ndarray or torch.Tensor."""
        ...

    def identity(self) -> dict[str, Any]:
        """model, checkpoint_sha256, preprocessing, layer, dim: recorded in the manifest.
        Must equal ``<TeacherClass>.describe(params)``, which computes it without a model."""
        ...


class MotionTeacher(Protocol):
    """Runs once per clip (anchor first, then K future frames); same prepare/forward split."""

    dim: int

    def grid_map(self, height: int, width: int) -> GridMap: ...

    def prepare(self, clip: np.ndarray) -> Any:
        """uint8 [K+1, H, W, 3] -> the model's input."""
        ...

    def forward(self, prepared: Any) -> Any:
        """-> float [rows*cols, dim] at time index 0 (the anchor): np.ndarray or torch.Tensor."""
        ...

    def identity(self) -> dict[str, Any]: ...


# The registries (kind -> config class + "module:Class") are ``focal_prep.config``'s
# GEOMETRY_TEACHERS and MOTION_TEACHERS: a new teacher is one module with one class, one config
# class and one registry line there.


def _teacher_class(registry: Any, params: Any) -> type:
    return registry.implementation(params)


def planned_precision(params: Any, gpus: float, field: str) -> dict[str, str]:
    """Where the teacher's units will run and at which precision, resolved at plan time from
    its ``device``/``dtype`` and its GPU request (``engine.devices``); the CPU reference
    teachers, which have neither, compute in float32 on the CPU."""
    from ..engine.devices import planned_precision as plan

    if not hasattr(params, "dtype"):
        return {"device": "cpu", "dtype": "fp32"}
    return plan(params.dtype, getattr(params, "device", "auto"), gpus, field)


def geometry_teacher_identity(params: Any, gpus: float = 0) -> dict[str, Any]:
    """The teacher's manifest identity, computed without building (loading) it, with the
    precision it will run at (``resolved_precision``: fp32 on a CPU and bf16 on an H100 are
    different results, so they have different fingerprints)."""
    return {**_teacher_class(GEOMETRY_TEACHERS, params).describe(params), "resolved_precision": planned_precision(params, gpus, "stages.geometry.teacher")}


def motion_teacher_identity(params: Any, gpus: float = 0) -> dict[str, Any]:
    return {**_teacher_class(MOTION_TEACHERS, params).describe(params), "resolved_precision": planned_precision(params, gpus, "stages.motion.teacher")}


def check_precision(teacher: Any, identity: dict[str, Any], field: str) -> None:
    """In the worker: the teacher must run at the precision its fingerprint says (a unit
    planned for a GPU that lands on a CPU-only worker is refused, not silently fp32)."""
    from ..errors import ConfigError

    planned = (identity.get("resolved_precision") or {}).get("dtype")
    actual = getattr(teacher, "precision", "fp32")
    if planned is not None and actual != planned:
        raise ConfigError(f"{field}: planned to run at {planned} on {identity['resolved_precision'].get('device')}, but this worker "
                          f"runs it at {actual} (device {getattr(teacher, 'device', 'cpu')}); plan and run with the same devices, or set the dtype/device explicitly")


def geometry_grid_map(params: Any, height: int, width: int) -> GridMap:
    """The teacher's patch grid for an image size, without building it."""
    return _teacher_class(GEOMETRY_TEACHERS, params).grid_map_for(params, height, width)


def motion_grid_map(params: Any, height: int, width: int) -> GridMap:
    return _teacher_class(MOTION_TEACHERS, params).grid_map_for(params, height, width)


def make_geometry_teacher(params: Any) -> GeometryTeacher:
    """This process's teacher for ``params``: built once, reused by every unit (one model load
    per worker)."""
    from ..engine.models import shared_model

    cls = _teacher_class(GEOMETRY_TEACHERS, params)
    return shared_model({"geometry_teacher": cls.describe(params)}, lambda: cls(params))


def make_motion_teacher(params: Any) -> MotionTeacher:
    from ..engine.models import shared_model

    cls = _teacher_class(MOTION_TEACHERS, params)
    return shared_model({"motion_teacher": cls.describe(params)}, lambda: cls(params))


def teacher_features(teacher: Any, batch: np.ndarray) -> Any:
    """``forward(prepare(batch))``: one call, for the audit and tests."""
    return teacher.forward(teacher.prepare(batch))


def with_resolved_paths(params: Any, config: Any) -> Any:
    """A copy of teacher ``params`` whose local paths (every ``Path`` field) are resolved
    against the run config's folder (``RunConfig.path``): the adapters open paths as given."""
    from pathlib import Path

    update = {k: config.path(v) for k, v in params if isinstance(v, Path)}
    return params.model_copy(update=update) if update else params
