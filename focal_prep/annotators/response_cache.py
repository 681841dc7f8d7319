"""Content-addressed cache of VLM responses: ``<output_root>/cache/vlm_responses/<ab>/<key>.json``.

The key hashes everything a response depends on (episode content fingerprint, sampled frame
indices, prompt version and template hash, the rendered request text, model identity,
sampling parameters, and for a re-prompt the earlier answer and its validation error), so a
rerun makes no request and gets the same bytes. Only successful HTTP/model responses are
stored: a timeout or a 5xx is never written, so it cannot become a cached "exclusion".

Entries are written atomically but not fsync'd: ``get`` checks the format and the key of what
it reads, so an entry lost or damaged by a power cut costs one request, never a wrong answer.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..atomic import write_json_atomic
from ..hashing import sha256_json

CACHE_FORMAT = "focal-prep/vlm-response@1"


def cache_key(parts: dict[str, Any]) -> str:
    return sha256_json(parts)


class ResponseCache:
    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def path(self, key: str) -> Path:
        return self.root / key[:2] / f"{key}.json"

    def get(self, key: str) -> dict[str, Any] | None:
        p = self.path(key)
        try:
            entry = json.loads(p.read_text())
        except FileNotFoundError:
            return None
        except (ValueError, OSError):  # JSON or UTF-8 errors
            return None  # a damaged entry costs one request, never a wrong answer
        if not isinstance(entry, dict) or entry.get("format") != CACHE_FORMAT or entry.get("key") != key:
            return None
        if not isinstance(entry.get("response"), dict) or not isinstance(entry["response"].get("text"), str):
            return None
        return entry

    def put(self, key: str, parts: dict[str, Any], response: dict[str, Any]) -> None:
        """``response`` = {"text": ..., "model": ..., "usage": ...} of a request that succeeded."""
        write_json_atomic(self.path(key), {"format": CACHE_FORMAT, "key": key, "parts": parts, "response": response}, durable=False)
