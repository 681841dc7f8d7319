"""The published JSON Schema of ``manifest.json``, checked on write and on verify."""

from __future__ import annotations

from typing import Any

import jsonschema

from ..errors import ReleaseError
from .layout import load_schema


def schema_errors(manifest: Any) -> list[str]:
    v = jsonschema.Draft202012Validator(load_schema())
    return [f"{'/'.join(str(p) for p in e.absolute_path) or '(root)'}: {e.message}" for e in sorted(v.iter_errors(manifest), key=lambda e: list(map(str, e.absolute_path)))]


def validate_manifest(manifest: Any, where: str = "manifest.json") -> None:
    errs = schema_errors(manifest)
    if errs:
        raise ReleaseError(f"{where} does not match the manifest schema:\n  " + "\n  ".join(errs[:10]))
