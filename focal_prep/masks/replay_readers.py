"""Readers of recorded simulator episodes for the ``replay`` mask source (layouts: docs/replay.md).

Both give, per raw episode, the flattened MuJoCo states (robosuite's ``[time, qpos, qvel]`` per
frame), the model XML and the episode metadata, plus the actions when the file has them
(episode matching uses those):

- ``robomimic-hdf5``: robomimic/LIBERO ``demo.hdf5``: ``data/demo_<i>/states``, ``actions``,
  attributes ``model_file`` (XML text; gzip-compressed bytes are read too) and ``ep_meta``
  (JSON); one file, or a folder of them (LIBERO: one per task; keys ``<file>/demo_<i>``).
  Needs h5py (the ``replay`` extra).
- ``robocasa-extras``: RoboCasa's LeRobot release: ``extras/episode_<index:06d>/`` with
  ``states.npz`` (key ``states``), ``model.xml.gz`` and ``ep_meta.json``; actions come from the
  LeRobot dataset itself, so this layout has none.
"""

from __future__ import annotations

import gzip
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from ..errors import ConfigError, DataError


@dataclass
class RawEpisode:
    key: str  # the reader's name for it: "demo_3", "episode_000003"
    file: str  # where it was read from, for error messages
    states: np.ndarray  # float64 [T, 1 + nq + nv]
    model_xml: str
    ep_meta: dict[str, Any] = field(default_factory=dict)


class RawEpisodeReader(Protocol):
    path: Path

    def keys(self) -> list[str]:
        """Raw episodes in their natural order (demo_0, demo_1, ..., demo_10)."""
        ...

    def read(self, key: str) -> RawEpisode: ...

    def model_xml(self, key: str) -> str:
        """The episode's model XML alone (plan-time checks read no states)."""
        ...

    def file_of(self, key: str) -> str:
        """Where the raw episode lives, for error messages."""
        ...

    def ep_meta(self, key: str) -> dict[str, Any]:
        """The episode's metadata alone ({} when absent)."""
        ...

    def actions(self, key: str) -> np.ndarray | None:
        """float32 [T, A], or None where the layout keeps no actions."""
        ...

    def length(self, key: str) -> int:
        """Number of recorded states (without reading them where the layout allows)."""
        ...

    def content_digest(self, key: str) -> bytes:
        """Bytes that change whenever the episode's states or model change (for fingerprints)."""
        ...


def _natural(key: str) -> tuple:
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"(\d+)", key))


def hdf5_files(folder: Path) -> list[Path]:
    """Every .hdf5/.h5 file below a folder, following symbolic links to folders."""
    out = []
    for d, _, names in os.walk(folder, followlinks=True):
        out += [Path(d) / n for n in names if n.endswith((".hdf5", ".h5")) and (Path(d) / n).is_file()]
    return out


def decode_model_xml(value: Any, *, file: str, key: str) -> str:
    """``model_file`` as robomimic writes it (str) or gzip-compressed (bytes / numpy void)."""
    if isinstance(value, np.void):
        value = value.tobytes()
    if isinstance(value, np.ndarray):
        value = value.tobytes()
    if isinstance(value, bytes):
        try:
            value = gzip.decompress(value) if value[:2] == b"\x1f\x8b" else value
            return value.decode("utf-8")
        except (OSError, UnicodeDecodeError, EOFError) as e:
            raise DataError(f"model XML cannot be decoded: {e}", file=file, field=f"{key}.model_file") from None
    if isinstance(value, str):
        return value
    raise DataError(f"model_file has unexpected type {type(value).__name__}", file=file, field=f"{key}.model_file")


class RobomimicHDF5Reader:
    """One robomimic-style HDF5 file (keys ``demo_<i>``), or a folder of them searched
    recursively (LIBERO ships one file per task; keys ``<file path below the folder, without
    .hdf5>/demo_<i>``). Files are opened when first read."""

    def __init__(self, path: Path) -> None:
        try:
            import h5py
        except ImportError:
            raise ConfigError("the replay mask source needs h5py: pip install 'focal-prep[replay]'") from None
        self._h5py = h5py
        self.path = Path(path)
        if self.path.is_dir():
            files = sorted(hdf5_files(self.path), key=lambda p: _natural(p.relative_to(self.path).as_posix()))
            if not files:
                raise DataError("the replay folder holds no .hdf5 files", file=str(self.path))
            self._prefix = {f: f.relative_to(self.path).with_suffix("").as_posix() + "/" for f in files}
        elif self.path.is_file():
            files = [self.path]
            self._prefix = {self.path: ""}
        else:
            raise DataError("replay HDF5 file not found", file=str(self.path))
        self._files: dict[Path, Any] = {}
        self.keep_open = True  # False: every call closes the files it opened (a reader shared by a process)
        self._where: dict[str, tuple[Path, str]] = {}  # key -> (file, demo group name)
        self._keys: list[str] = []
        for f in files:
            demos = sorted((k for k in self._data(f).keys() if k.startswith("demo")), key=_natural)
            if not demos and len(files) == 1:
                raise DataError("the 'data' group holds no demo_<i> episodes", file=str(f), field="data")
            for d in demos:
                key = self._prefix[f] + d
                self._where[key] = (f, d)
                self._keys.append(key)
            if len(files) > 1:
                self.close()

    def close(self) -> None:
        for h in self._files.values():
            h.close()
        self._files.clear()

    def _done(self, value):
        if not self.keep_open:
            self.close()
        return value

    def _data(self, f: Path):
        if f not in self._files:
            try:
                self._files[f] = self._h5py.File(f, "r")
            except OSError as e:
                raise DataError(f"cannot read the HDF5 file: {e}", file=str(f)) from None
            data = self._files[f].get("data")
            if data is None or not isinstance(data, self._h5py.Group):
                raise DataError("no 'data' group (not a robomimic-style file)", file=str(f), field="data")
        return self._files[f]["data"]

    def keys(self) -> list[str]:
        return list(self._keys)

    def file_of(self, key: str) -> str:
        """The file that holds a raw episode (for error messages)."""
        return str(self._where[key][0]) if key in self._where else str(self.path)

    def files(self) -> list[Path]:
        return list(self._prefix)

    def _group(self, key: str):
        if key not in self._where:
            raise DataError(f"no raw episode {key!r}", file=str(self.path), field=f"data/{key}")
        f, demo = self._where[key]
        return self._data(f)[demo]

    def _field(self, key: str, name: str) -> str:
        return f"data/{self._where[key][1]}/{name}" if key in self._where else name

    def _states(self, key: str) -> np.ndarray:
        g = self._group(key)
        if "states" not in g:
            raise DataError("episode has no states", file=self.file_of(key), field=self._field(key, "states"))
        s = np.asarray(g["states"][()], np.float64)
        if s.ndim != 2 or len(s) == 0:
            raise DataError(f"states have shape {s.shape}, expected [T, 1 + nq + nv]", file=self.file_of(key), field=self._field(key, "states"))
        return s

    def model_xml(self, key: str) -> str:
        """The episode's model XML only (no states read)."""
        g = self._group(key)
        if "model_file" not in g.attrs:
            raise DataError("episode has no model_file attribute", file=self.file_of(key), field=f"data/{self._where[key][1]}.model_file")
        return self._done(decode_model_xml(g.attrs["model_file"], file=self.file_of(key), key=f"data/{self._where[key][1]}"))

    def ep_meta(self, key: str) -> dict[str, Any]:
        """The episode's metadata alone (robosuite/RoboCasa ``ep_meta``; {} when absent)."""
        meta_raw = self._done(self._group(key).attrs.get("ep_meta", "{}"))
        try:
            return json.loads(meta_raw if isinstance(meta_raw, str) else bytes(meta_raw).decode())
        except (ValueError, TypeError) as e:
            raise DataError(f"ep_meta is not JSON: {e}", file=self.file_of(key), field=f"data/{self._where[key][1]}.ep_meta") from None

    def read(self, key: str) -> RawEpisode:
        return self._done(RawEpisode(key, self.file_of(key), self._states(key), self.model_xml(key), self.ep_meta(key)))

    def length(self, key: str) -> int:
        g = self._group(key)
        if "states" not in g:
            raise DataError("episode has no states", file=self.file_of(key), field=self._field(key, "states"))
        return self._done(int(g["states"].shape[0]))

    def actions(self, key: str) -> np.ndarray | None:
        g = self._group(key)
        return self._done(np.asarray(g["actions"][()], np.float32) if "actions" in g else None)

    def content_digest(self, key: str) -> bytes:
        g = self._group(key)
        xml = g.attrs.get("model_file", "")
        xml_b = xml.encode() if isinstance(xml, str) else np.asarray(xml).tobytes()
        return self._done(self._states(key).tobytes() + b"\0" + xml_b)

    def stats(self) -> tuple:
        """(path, size, mtime) of every file: what a per-process cache of derived data keys on."""
        return tuple((str(f), f.stat().st_size, f.stat().st_mtime_ns) for f in self._prefix)


class RoboCasaExtrasReader:
    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        extras = self.path / "extras" if (self.path / "extras").is_dir() else self.path
        if not extras.is_dir():
            raise DataError("RoboCasa extras folder not found", file=str(self.path))
        self.extras = extras
        self._keys = sorted((p.name for p in extras.iterdir() if p.is_dir() and p.name.startswith("episode_")), key=_natural)
        if not self._keys:
            raise DataError("no extras/episode_<index> folders", file=str(extras))

    def keys(self) -> list[str]:
        return list(self._keys)

    def _dir(self, key: str) -> Path:
        if key not in self._keys:
            raise DataError(f"no raw episode {key!r}", file=str(self.extras / key))
        return self.extras / key

    def _states(self, key: str) -> np.ndarray:
        p = self._dir(key) / "states.npz"
        try:
            with np.load(p) as z:
                s = np.asarray(z["states"], np.float64)
        except FileNotFoundError:
            raise DataError("episode has no states.npz", file=str(p)) from None
        except (OSError, ValueError, KeyError) as e:
            raise DataError(f"cannot read states: {e}", file=str(p), field="states") from None
        if s.ndim != 2 or len(s) == 0:
            raise DataError(f"states have shape {s.shape}, expected [T, 1 + nq + nv]", file=str(p), field="states")
        return s

    def file_of(self, key: str) -> str:
        return str(self.extras / key)

    def model_xml(self, key: str) -> str:
        xml_path = self._dir(key) / "model.xml.gz"
        try:
            return decode_model_xml(xml_path.read_bytes(), file=str(xml_path), key=key)
        except FileNotFoundError:
            raise DataError("episode has no model.xml.gz", file=str(xml_path)) from None

    def ep_meta(self, key: str) -> dict[str, Any]:
        meta_path = self._dir(key) / "ep_meta.json"
        try:
            return json.loads(meta_path.read_text()) if meta_path.exists() else {}
        except ValueError as e:
            raise DataError(f"ep_meta is not JSON: {e}", file=str(meta_path)) from None

    def read(self, key: str) -> RawEpisode:
        return RawEpisode(key, str(self._dir(key)), self._states(key), self.model_xml(key), self.ep_meta(key))

    def length(self, key: str) -> int:
        return len(self._states(key))

    def actions(self, key: str) -> np.ndarray | None:
        return None

    def content_digest(self, key: str) -> bytes:
        d = self._dir(key)
        return b"\0".join((d / n).read_bytes() if (d / n).exists() else b"" for n in ("states.npz", "model.xml.gz", "ep_meta.json"))


READERS = {"robomimic-hdf5": RobomimicHDF5Reader, "robocasa-extras": RoboCasaExtrasReader}


def open_reader(fmt: str, path: Path) -> RawEpisodeReader:
    if fmt not in READERS:
        raise ConfigError(f"unknown replay format {fmt!r} (known: {sorted(READERS)})")
    return READERS[fmt](path)


_OPEN: dict[tuple, RawEpisodeReader] = {}


def shared_reader(fmt: str, path: Path) -> RawEpisodeReader:
    """``open_reader``, one per process, file version and format: a run's units share it
    instead of listing a large file's episodes again each (h5py handles are never shared across
    a fork: the process id is part of the key)."""
    p = Path(path)
    try:
        if p.is_dir():
            files = hdf5_files(p) if fmt == "robomimic-hdf5" else [p, p / "extras"]
            version = tuple((str(q), q.stat().st_size, q.stat().st_mtime_ns) for q in sorted(files) if q.exists())
        else:
            version = (p.stat().st_size, p.stat().st_mtime_ns)
    except OSError:
        return open_reader(fmt, p)  # the reader's own named error
    key = (os.getpid(), fmt, str(p.resolve()), version)
    if key not in _OPEN:
        if len(_OPEN) >= 8:
            _OPEN.pop(next(iter(_OPEN)))
        r = open_reader(fmt, p)
        if hasattr(r, "keep_open"):  # hold no HDF5 handle between calls: the file may be edited, the process fork
            r.keep_open = False
            r.close()
        _OPEN[key] = r
    return _OPEN[key]
