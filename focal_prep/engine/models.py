"""One model per worker process.

Model-backed components (teachers, VLM annotators, detectors, segmenters) are expensive to
build (a 5 GB checkpoint takes tens of seconds to load), so a worker process builds each one
once, on first use, and reuses it for every unit it runs. A component's *identity* (what goes
into fingerprints) never comes from loading it: it comes from its parameters and its
checkpoint's SHA-256 (``focal_prep.hashing.checkpoint_sha256``), so planning loads nothing.

``worker_device()`` is the device a worker should put its model on: the engine gives each
GPU worker one GPU through ``CUDA_VISIBLE_DEVICES`` before the worker starts, so inside a
worker it is always ``cuda:0`` (or ``cpu`` without CUDA).
"""

from __future__ import annotations

import os
import threading
from collections import Counter
from typing import Any, Callable, TypeVar

from ..hashing import sha256_json

T = TypeVar("T")

_CACHE: dict[str, Any] = {}
_LOCK = threading.Lock()  # guards the dicts below; never held while a component builds
_BUILDING: dict[str, tuple[threading.Lock, list[int]]] = {}  # key -> (its build lock, [thread id building it])
BUILDS: Counter[str] = Counter()  # "<kind>:<key hash>" -> builds in this process (tests count these)
_USERS: dict[str, set[str]] = {}  # key -> stages whose units used it
_STAGE = threading.local()  # the stage whose unit this thread runs (set by the executor)


def shared_model(key: Any, build: Callable[[], T]) -> T:
    """The component for ``key`` (any JSON-able identity; a dict's first key names its kind,
    e.g. ``{"geometry_teacher": identity}``) in this process, built once.

    ``build`` runs outside the process-wide lock, under a lock of its own key: a build may
    itself ask for other components (a teacher adapter asks for its model), and threads
    asking for the same key wait for the one build instead of building twice. A build that
    asks for its own key would wait on itself forever: that is a RuntimeError instead. A
    build that raises caches nothing (the next caller builds again)."""
    k = key if isinstance(key, str) else sha256_json(key)
    kind = next(iter(key)) if isinstance(key, dict) and key else "component"
    me = threading.get_ident()
    with _LOCK:
        _USERS.setdefault(k, set()).add(getattr(_STAGE, "name", ""))
        if k in _CACHE:
            return _CACHE[k]
        key_lock, builder = _BUILDING.setdefault(k, (threading.Lock(), [0]))
        if builder[0] == me:
            raise RuntimeError(f"shared_model: building {kind}:{k[:12]} asked for the same component again (a build must not need itself)")
    with key_lock:
        with _LOCK:
            if k in _CACHE:  # another thread built it while this one waited
                return _CACHE[k]
            builder[0] = me
        try:
            value = build()
        finally:
            builder[0] = 0
        with _LOCK:
            _CACHE[k] = value
            BUILDS[f"{kind}:{k[:12]}"] += 1
            if _BUILDING.get(k, (None,))[0] is key_lock:
                del _BUILDING[k]
        return value


def set_current_stage(name: str) -> None:
    """Which stage's unit this thread runs now (models built are charged to it)."""
    _STAGE.name = name


def drop_stage_models(finished: set[str] | list[str] | tuple[str, ...]) -> int:
    """Drop the components only finished stages used. A worker runs units of several stages
    side by side (geometry and motion), so it holds their models together; once a stage has
    no units left, its models go, as they did when each stage had its own workers. Returns
    how many were dropped."""
    finished = set(finished)
    with _LOCK:
        gone = [k for k, users in _USERS.items() if k in _CACHE and users and users <= finished]
        for k in gone:
            del _CACHE[k]
            del _USERS[k]
    if gone:
        import gc
        import sys

        gc.collect()
        torch = sys.modules.get("torch")
        if torch is not None and torch.cuda.is_available():
            torch.cuda.empty_cache()
    return len(gone)


def clear_models() -> None:
    """Drop every cached component (tests; freeing GPU memory between stages)."""
    with _LOCK:
        _CACHE.clear()
        _USERS.clear()


def set_unit_gpus(gpus: float | None) -> None:
    """The GPUs the unit this thread runs asked for (its backend's ``resources.gpus``; set by
    the executor). A unit of a CPU-declared backend never gets CUDA from ``worker_device``,
    even in a worker pinned to a GPU for another stage's units."""
    _STAGE.gpus = gpus


def worker_device(prefer: str = "auto") -> str:
    """'cuda:0' when CUDA is usable in this process (the engine pins one GPU per worker) and
    the unit running asked for a GPU, else 'cpu'. ``prefer`` = 'cpu' or 'cuda' forces one (an
    explicit 'cuda' without CUDA raises)."""
    if prefer == "cpu":
        return "cpu"
    if prefer == "auto" and getattr(_STAGE, "gpus", None) == 0:
        return "cpu"  # a CPU-declared unit: CUDA only by accident
    try:
        import torch

        has_cuda = torch.cuda.is_available()
    except ImportError:
        has_cuda = False
    if prefer == "cuda" and not has_cuda:
        from ..errors import ConfigError

        raise ConfigError(f"device 'cuda' requested but CUDA is not available (CUDA_VISIBLE_DEVICES={os.environ.get('CUDA_VISIBLE_DEVICES')!r})")
    return "cuda:0" if has_cuda else "cpu"
