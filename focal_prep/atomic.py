"""Atomic, deterministic file writing.

A reader never sees a partial file: everything is written to a temporary name in the same
directory and renamed into place. Array archives are written with fixed zip metadata so
that the same arrays always give the same bytes (numpy's own savez stamps the current time).
"""

from __future__ import annotations

import io
import json
import os
import shutil
import tempfile
import zipfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np

_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)


def _current_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# tempfile makes private (0600 / 0700) files and folders; results keep the user's umask
# instead, so a cache or release in a shared group folder on a cluster stays readable
UMASK = _current_umask()
FILE_MODE = 0o666 & ~UMASK
DIR_MODE = 0o777 & ~UMASK


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def tmp_owner_alive(name: str) -> bool:
    """Whether the process that made a ``.tmp-<name>-<pid>-...`` folder (this host) still runs."""
    import re

    m = re.search(r"-p(\d+)-", name)
    return bool(m) and pid_alive(int(m.group(1)))


def fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, FILE_MODE)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def dumps_json(obj: Any) -> bytes:
    """Pretty, key-sorted JSON with a trailing newline (stable bytes for equal content)."""
    return (json.dumps(obj, indent=2, sort_keys=True, ensure_ascii=False) + "\n").encode()


def write_json_atomic(path: str | Path, obj: Any) -> None:
    write_bytes_atomic(path, dumps_json(obj))


def npz_bytes(arrays: Mapping[str, np.ndarray], compress: bool = True) -> bytes:
    """A .npz archive (readable by ``np.load``) with deterministic bytes."""
    buf = io.BytesIO()
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(buf, "w", compression=method) as zf:
        for name in sorted(arrays):
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_EPOCH)
            info.compress_type = method
            info.external_attr = 0o644 << 16
            arr_buf = io.BytesIO()
            np.lib.format.write_array(arr_buf, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            zf.writestr(info, arr_buf.getvalue())
    return buf.getvalue()


def write_npz_atomic(path: str | Path, arrays: Mapping[str, np.ndarray], compress: bool = True) -> None:
    write_bytes_atomic(path, npz_bytes(arrays, compress))


def npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue()


def load_npz(path: str | Path) -> dict[str, np.ndarray]:
    """All arrays of an .npz; a damaged or truncated archive is a DataError naming the file."""
    import zipfile
    import zlib

    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise
    except (zipfile.BadZipFile, zlib.error, EOFError, ValueError, OSError) as e:  # zlib: garbage inside a valid zip
        from .errors import DataError

        raise DataError(f"damaged array archive: {type(e).__name__}: {e}", file=str(path)) from None


def commit_dir(tmp_dir: Path, final_dir: Path, replace: bool = False, owner: str | None = None) -> bool:
    """Move a fully written temporary directory into place in one rename; True if it landed.

    If ``final_dir`` exists, another writer committed it first: a unit's folder is named by
    its fingerprint, so its content is the same, and the new copy is dropped (never moved
    over a folder someone may be reading). ``replace`` (a forced recompute) moves the old
    one aside first and removes it after the new one is in place; a crash in between leaves
    no final directory, so the unit simply runs again.
    """
    final_dir.parent.mkdir(parents=True, exist_ok=True)
    trash = None
    if final_dir.exists():
        if not replace:
            shutil.rmtree(tmp_dir, ignore_errors=True)
            return False
        tag = f"-r{owner}" if owner else ""
        trash = final_dir.with_name(f".trash-{final_dir.name}{tag}-p{os.getpid()}-")
        os.replace(final_dir, trash)
    try:
        os.rename(tmp_dir, final_dir)
    except OSError:
        if trash is not None or not final_dir.exists():
            raise
        shutil.rmtree(tmp_dir, ignore_errors=True)  # committed by another writer meanwhile
        return False
    fsync_dir(final_dir.parent)
    if trash is not None:
        shutil.rmtree(trash, ignore_errors=True)
    return True


def make_tmp_dir(parent: Path, name: str, owner: str | None = None) -> Path:
    """A private temporary folder beside its final place, named after its owner (the run's
    lease id, ``-r<run_id>-``) and this process (``-p<pid>-``), so that a later run removes
    it only once its run is gone (``engine.store.UnitStore.temporary_dead``)."""
    parent.mkdir(parents=True, exist_ok=True)
    tag = f"-r{owner}" if owner else ""
    d = Path(tempfile.mkdtemp(prefix=f".tmp-{name}{tag}-p{os.getpid()}-", dir=parent))
    os.chmod(d, DIR_MODE)
    return d


class LazyNpz:
    """Reads one member of an .npz per access, holding no open file in between (a release
    reads thousands of episode archives; keeping them open would exhaust file handles)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def __getitem__(self, key: str) -> np.ndarray:
        with np.load(self.path, allow_pickle=False) as z:
            return z[key]

    def keys(self) -> list[str]:
        with np.load(self.path, allow_pickle=False) as z:
            return list(z.files)
