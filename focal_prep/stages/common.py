"""Helpers shared by stages: the task manifest, reading masks and teacher caches.

What a stage imports here enters its code fingerprint, so this module imports nothing about
annotations (``annotation_files.py``): the teacher stages, which never read one, must not
re-run when the annotators' code changes.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from ..atomic import load_npz, write_npz_atomic
from ..config import RunConfig, TaskManifest, TaskSpec, load_task_manifest
from ..engine.stage import Resources, Stage, component_resources
from ..errors import DataError
from ..hashing import sha256_file
from ..masks.storage import EpisodeMasks

if TYPE_CHECKING:
    from ..sources import EpisodeInfo

SCOPES = ("subtask", "task", "full")
MASKS_FILE = "masks.npz"
ATOMS_FILE = "atoms.npz"


@lru_cache(maxsize=8)
def _manifest(path: Path, size: int, mtime_ns: int) -> TaskManifest:
    return load_task_manifest(path)


def task_manifest(cfg: RunConfig) -> TaskManifest | None:
    """The run's task manifest, parsed once per process and file version."""
    if cfg.tasks is None:
        return None
    path = cfg.path(cfg.tasks)
    try:
        st = path.stat()
    except OSError:
        return load_task_manifest(path)  # the named "file not found" error
    return _manifest(path, st.st_size, st.st_mtime_ns)


def task_manifest_hash(cfg: RunConfig) -> str | None:
    return sha256_file(cfg.path(cfg.tasks)) if cfg.tasks is not None else None


def task_spec_for(cfg: RunConfig, ep: EpisodeInfo) -> TaskSpec:
    man = task_manifest(cfg)
    if man is None:
        raise DataError("the config names no task manifest (`tasks:`), but the annotate stage needs one", file=str(cfg.source_path))
    spec = man.for_task(ep.task)
    if spec is None:
        raise DataError(f"task {ep.task!r} is not in the task manifest (it has {[t.task for t in man.tasks]})", file=str(cfg.path(cfg.tasks)), episode=ep.episode_index)
    return spec


class TaskLookup:
    """Task manifest entries by episode for planning: the manifest is resolved and parsed once
    (planning asks for every episode)."""

    def __init__(self, cfg: RunConfig) -> None:
        self.cfg = cfg
        self.manifest = task_manifest(cfg)

    def spec(self, ep: EpisodeInfo) -> TaskSpec:
        if self.manifest is None:
            return task_spec_for(self.cfg, ep)  # the named error
        spec = self.manifest.for_task(ep.task)
        return spec if spec is not None else task_spec_for(self.cfg, ep)

    def entities(self, ep: EpisodeInfo) -> list[str]:
        return [] if self.cfg.tasks is None else sorted(self.spec(ep).entities)


def episode_entities(cfg: RunConfig, ep: EpisodeInfo) -> list[str]:
    """The entity table of an episode: every entity of its task in the task manifest, sorted.
    Masks (and so the teachers' atom sums) cover all of them, whatever an annotation names."""
    if cfg.tasks is None:
        return []
    return sorted(task_spec_for(cfg, ep).entities)


@dataclass
class AtomSums:
    """A teacher stage's cache for one episode (``atoms.npz``): per (frame, view, atom) the
    coverage-weighted feature sum and its mass; see ``focal_prep.math.atoms``.

    Rows are sorted by (frame, view, code). ``entities`` is the table the codes' bits refer to.
    For motion, ``view`` is 0 and ``frame`` the clip's anchor; ``clip_complete`` says which
    anchors have a clip (the others' sums are zeros; their masses are real).

    ``seal`` records what the atoms were computed from: ``masks_sha256``, the SHA-256 of the
    ``masks.npz`` the teacher pass partitioned, and ``partition``, per (frame, view) the
    checksum of the atom codes it computed from those masks (``partition_checksums``). Pool
    checks both instead of re-deriving every frame's partition from the masks' pixels, so its
    cost does not grow with the image size."""

    entities: list[str]
    frame: np.ndarray  # int32 [N]
    view: np.ndarray  # int16 [N]
    code: np.ndarray  # int64 [N]
    sums: np.ndarray  # float32 [N, D]
    mass: np.ndarray  # float64 [N]
    clip_complete: np.ndarray | None = None  # bool [T] (motion)
    masks_sha256: str = ""  # the masks.npz these atoms partition ("" in a cache written before it was recorded)
    partition: np.ndarray | None = None  # uint64 [T, V]: checksum of each (frame, view)'s atom codes

    def seal(self, masks_file: Path, length: int, views: int) -> "AtomSums":
        """Record the masks file and the partition's checksums (the teacher pass, before saving)."""
        from ..math.atoms import partition_checksums

        self.masks_sha256 = sha256_file(masks_file)
        self.partition = partition_checksums(self.frame, self.view, self.code, length, views)
        return self

    def save(self, path: Path) -> None:
        arrays = {"entities": np.array(self.entities, dtype=np.str_), "frame": self.frame, "view": self.view, "code": self.code,
                  "sums": self.sums, "mass": self.mass}
        if self.clip_complete is not None:
            arrays["clip_complete"] = self.clip_complete
        if self.partition is not None:
            arrays |= {"masks_sha256": np.array(self.masks_sha256, dtype=np.str_), "partition": self.partition}
        write_npz_atomic(path, arrays, compress=False)

    @classmethod
    def load(cls, path: Path) -> "AtomSums":
        z = load_npz(path)
        return cls([str(e) for e in z["entities"]], z["frame"], z["view"], z["code"], z["sums"], z["mass"], z.get("clip_complete"),
                    str(np.asarray(z["masks_sha256"]).reshape(-1)[0]) if "masks_sha256" in z else "", z.get("partition"))


def read_atoms(unit_dir: Path) -> AtomSums:
    try:
        return AtomSums.load(unit_dir / ATOMS_FILE)
    except (OSError, ValueError, KeyError) as e:
        raise DataError(f"unreadable teacher cache: {type(e).__name__}: {e}", file=str(unit_dir / ATOMS_FILE)) from None


def read_masks(unit_dir: Path) -> EpisodeMasks:
    return EpisodeMasks.load(unit_dir / MASKS_FILE)


def read_mask_entities(unit_dir: Path) -> list[str]:
    """The entity table of a masks unit, without decompressing its planes."""
    import zipfile

    from ..atomic import LazyNpz

    try:
        return [str(e) for e in LazyNpz(unit_dir / MASKS_FILE)["entities"]]
    except KeyError:
        return []
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise DataError(f"unreadable masks: {type(e).__name__}: {e}", file=str(unit_dir / MASKS_FILE)) from None


def decode_libraries(config: RunConfig) -> list[str]:
    """The libraries that decode a dataset's frames (their versions change the pixels). Under
    ``video_backend: auto`` torchcodec only when it loads, for then it is the decoder: a
    decoder switch (a system FFmpeg installed or gone) changes the fingerprints of the stages
    that decode, which no longer chain on ingest's (whose parameters record the switch)."""
    vb = config.dataset.video_backend
    if vb == "auto":
        # by name: only the decoding stages ask, and DECODER_MODULE (which imports it) is in
        # their code already; a static import would put the decoder in every stage's code
        decode = importlib.import_module("focal_prep.sources.decode")
        vb = "torchcodec" if decode.torchcodec_available() else "pyav"
    return ["av", "pillow"] + (["torchcodec"] if vb == "torchcodec" else [])


def check_finite(arr: np.ndarray, what: str, episode: int, frames: list[int] | np.ndarray) -> None:
    if np.isfinite(arr.sum()):  # one pass: a NaN or Inf anywhere makes the sum non-finite
        return
    bad = ~np.isfinite(arr)
    if bad.any():
        first = int(np.nonzero(bad.reshape(bad.shape[0], -1).any(axis=1))[0][0])
        raise DataError(f"{what} contain NaN or Inf", episode=episode, frame=int(frames[first]))


# ----------------------------------------------------------------------------- backend stages

DECODER_MODULE = "focal_prep.sources.lerobot_dataset"  # the code that turns a dataset into frames


class BackendStage(Stage):
    """A stage that runs one configured backend of a component registry (an annotator, a
    mask source, a teacher). Its fingerprint holds the stage's code and libraries plus that
    backend's, and no other backend's; its units ask for the backend's resources (the
    registry line's defaults, overridden by ``resources:`` on the component)."""

    registry: ClassVar[Any]
    field_path: ClassVar[str]  # where the component sits in a run config (for messages)
    decodes: ClassVar[bool] = False  # the stage itself reads the dataset's frames

    def component(self, config: RunConfig) -> Any:
        """The configured backend's params (None: no backend configured)."""
        raise NotImplementedError

    def _backend(self, config: RunConfig) -> tuple[Any, Any]:
        p = self.component(config)
        return (p, None) if p is None else (p, self.registry.backend_of(p))

    def _decodes(self, config: RunConfig) -> bool:
        _, b = self._backend(config)
        return self.decodes or bool(b is not None and b.decodes)

    def code_modules(self, config: RunConfig) -> list[str]:
        _, b = self._backend(config)
        return [type(self).__module__, *(b.code_modules() if b is not None else []), *([DECODER_MODULE] if self._decodes(config) else [])]

    def libraries(self, config: RunConfig, spec: Any) -> list[str]:
        p, b = self._backend(config)
        names = [*spec.libraries, *(b.library_names(p) if b is not None else []), *(decode_libraries(config) if self._decodes(config) else [])]
        return sorted(set(names))

    def unit_gpus(self, config: RunConfig) -> float:
        """The GPUs one unit asks for (the backend's default or the user's override)."""
        p, b = self._backend(config)
        return 0.0 if b is None else component_resources(Resources(), b, p).gpus

    def resources(self, config: RunConfig, spec: Any) -> Resources:
        p, b = self._backend(config)
        if b is None:
            return spec.resources
        res = component_resources(spec.resources, b, p)
        if getattr(p, "device", None) == "cuda" and res.gpus == 0:
            from ..errors import ConfigError

            raise ConfigError(f"{config.source_path}: {self.field_path}: device 'cuda' with resources.gpus 0: a unit that asks for no GPU "
                              "gets none (set gpus, or device: auto/cpu)")
        return res
