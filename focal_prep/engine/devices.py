"""Which device class a run's model-backed units will get, known at plan time.

A teacher's numbers depend on the precision it runs at, and ``dtype: auto`` means fp32 on a
CPU, fp16 on a V100, bf16 on an H100. So the planner resolves it before anything runs, from
the devices the executor will hand out, and the teacher's identity (its fingerprint) holds the
result; a worker that would compute at another precision refuses the unit with a named error.

- Local runs: the GPUs this process may use (``CUDA_VISIBLE_DEVICES``), probed without
  importing torch (``nvidia-smi``), or with torch when it is already imported.
- Ray: the cluster's GPUs, asked only when a unit needs the answer (a fully cached run of the
  CPU reference teachers needs no cluster).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from functools import lru_cache
from typing import Callable, Iterator

from ..errors import ConfigError


@dataclass(frozen=True)
class GpuClass:
    """The GPUs units will run on: their compute capability and a name for messages."""

    capability: tuple[int, int]
    name: str


def _visible_indices() -> list[str] | None:
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    if env is None:
        return None
    return [g.strip() for g in env.split(",") if g.strip() and g.strip() != "-1"]


@lru_cache(maxsize=None)
def _nvidia_smi() -> tuple[tuple[str, str, str], ...]:
    """(index, compute capability, name) of every GPU nvidia-smi sees; () without one."""
    exe = shutil.which("nvidia-smi")
    if exe is None:
        return ()
    try:
        out = subprocess.run([exe, "--query-gpu=index,compute_cap,name", "--format=csv,noheader"], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.SubprocessError):
        return ()
    rows = []
    for line in out.stdout.splitlines():
        parts = [p.strip() for p in line.split(",")]
        if len(parts) >= 3:
            rows.append((parts[0], parts[1], parts[2]))
    return tuple(rows)


def local_gpus() -> list[GpuClass]:
    """The GPUs this process's workers may use."""
    visible = _visible_indices()
    if visible == []:
        return []
    torch = sys.modules.get("torch")
    if torch is not None:
        try:
            if not torch.cuda.is_available():
                return []
            return [GpuClass(tuple(torch.cuda.get_device_capability(i)), torch.cuda.get_device_name(i)) for i in range(torch.cuda.device_count())]
        except Exception:
            return []
    rows = _nvidia_smi()
    out = []
    for idx, cap, name in rows:
        if visible is not None and idx not in visible:
            continue
        try:
            major, minor = (int(x) for x in cap.split("."))
        except ValueError:
            continue
        out.append(GpuClass((major, minor), name))
    return out


class Devices:
    """What the executor will hand out; ``gpu()`` is None when units get no GPU."""

    def __init__(self, gpus: Callable[[], list[GpuClass]], where: str) -> None:
        self._gpus, self.where = gpus, where
        self._known: list[GpuClass] | None = None

    def gpus(self) -> list[GpuClass]:
        if self._known is None:
            self._known = self._gpus()
        return self._known

    def gpu(self, field: str, requested: str = "auto") -> GpuClass | None:
        """The GPU class units get (the weakest); under ``dtype: auto`` a mix of capabilities
        on which it would pick different precisions is an error naming ``field``."""
        gs = self.gpus()
        if not gs:
            return None
        caps = sorted({g.capability for g in gs})
        if requested == "auto" and len(caps) > 1 and (caps[0][0] >= 8) != (caps[-1][0] >= 8):
            raise ConfigError(f"{field}: dtype 'auto' would be bf16 on some of {self.where}'s GPUs and fp16 on others "
                              f"({', '.join(sorted({g.name for g in gs}))}); set the dtype explicitly")
        return min(gs, key=lambda g: g.capability)


LOCAL = Devices(local_gpus, "this machine")
_CURRENT: list[Devices] = [LOCAL]


def current() -> Devices:
    return _CURRENT[-1]


@contextlib.contextmanager
def using(devices: Devices | None) -> Iterator[None]:
    """Plan with ``devices`` (the executor's) instead of this machine's."""
    if devices is None:
        yield
        return
    _CURRENT.append(devices)
    try:
        yield
    finally:
        _CURRENT.pop()


def planned_precision(requested: str, device: str, gpus: float, field: str) -> dict[str, str]:
    """{"device": "cuda" | "cpu", "dtype": "fp32" | "bf16" | "fp16"}: where a model-backed
    unit will run and at which precision, from its configured ``device``/``dtype`` and its
    GPU request, before anything runs."""
    from ..teachers.gpu import resolve_dtype

    gpu = None if device == "cpu" or gpus <= 0 else current().gpu(field, requested)
    if device == "cuda" and gpu is None:
        raise ConfigError(f"{field}: device 'cuda', but {current().where} has no GPU for it")
    on = "cuda" if gpu is not None else "cpu"
    try:
        dtype = resolve_dtype(requested, on, gpu.capability if gpu is not None else None)
    except ConfigError as e:
        raise ConfigError(f"{field}: {e}") from None
    return {"device": on, "dtype": dtype}
