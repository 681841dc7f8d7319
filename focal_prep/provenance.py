"""What produced a result: code version (git commit when run from a checkout) and libraries."""

from __future__ import annotations

import platform
import subprocess
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import Any

from . import __version__


@lru_cache(maxsize=1)
def code_version() -> dict[str, Any]:
    here = Path(__file__).resolve().parent
    out: dict[str, Any] = {"focal_prep": __version__, "git_commit": None, "git_dirty": None}
    try:
        commit = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        if commit.returncode == 0:
            out["git_commit"] = commit.stdout.strip()
            st = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no", "--", "."], capture_output=True, text=True, timeout=10)
            out["git_dirty"] = bool(st.stdout.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def library_versions() -> dict[str, str | None]:
    libs = {}
    for name in ("numpy", "torch", "opencv-python-headless", "lerobot", "pyarrow", "av", "pillow"):
        try:
            libs[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            libs[name] = None
    try:
        import cv2

        libs["cv2"] = cv2.__version__  # opencv-python and -headless can both be installed: record the one in use
    except ImportError:
        libs["cv2"] = None
    libs["python"] = platform.python_version()
    return libs
