"""Human review of annotations: a small JSON file per dataset, read by the annotate stage.

Format (``stages.annotate.review`` names the file; ``focal-prep review CONFIG`` writes it)::

    {"format": "focal-prep/review@1",
     "episodes": {"3": {"decision": "edit", "starts": [0, 20, 51, 80],
                        "entities": [["red_cube"], ["red_cube", "green_cube"], ...],  # optional
                        "note": "..."},
                  "5": {"decision": "accept"}, "7": {"decision": "reject"}}}

The annotate stage fingerprints each episode with *its own* entry only (``review_entry``), so an
edit to episode 3 re-runs annotate for episode 3 alone (its VLM answer comes from the response
cache) and, downstream, re-pools only that episode.

Writers (the command line, the review page) change one entry at a time under a lock beside the
file (``review.json.lock``), so two writers never lose each other's episodes. An edit may carry
the version of the entry it was made on (``entry_version``: a hash of its content); when the
entry has changed since, ``write_review_entry`` refuses it (``StaleDecision``) instead of
overwriting someone else's decision.

QA (``qa_report``): boundary error in frames against a reference (ground truth, or the
gripper-events heuristic when a dataset has none), per episode and in total. Pure math; the
CLI (``review_command``) does the I/O.
"""

from __future__ import annotations

import copy
import fcntl
import hashlib
import json
from contextlib import contextmanager
from dataclasses import replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic import write_json_atomic
from ..config import TaskSpec
from ..errors import DataError, FocalPrepError
from .base import AnnotationRecord, Subtask, build_subtasks, validate_record

FORMAT = "focal-prep/review@1"
DECISIONS = ("accept", "reject", "edit")


def read_review(path: Path) -> dict[str, Any]:
    """The review file's content (an empty review when the file does not exist yet); parsed
    once per (path, size, mtime), since planning asks for every episode's entry."""
    path = Path(path)
    if not path.exists():
        return {"format": FORMAT, "episodes": {}}
    st = path.stat()
    # the inode too: an atomic rewrite is a new file, and two rewrites of equal size within one
    # coarse mtime tick would otherwise read as the same version
    return _read_review(str(path.resolve()), st.st_size, st.st_mtime_ns, st.st_ino)


@lru_cache(maxsize=16)
def _read_review(path_s: str, size: int, mtime_ns: int, ino: int = 0) -> dict[str, Any]:
    return _parse_review(Path(path_s))


def _parse_review(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError, IsADirectoryError) as e:
        raise DataError(f"invalid JSON: {e}", file=str(path)) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT or not isinstance(data.get("episodes"), dict):
        raise DataError(f"not a review file: expected {{'format': {FORMAT!r}, 'episodes': {{...}}}}", file=str(path), field="format")
    for k, e in data["episodes"].items():
        if not k.isdigit() or not isinstance(e, dict) or e.get("decision") not in DECISIONS:
            raise DataError(f"entry must be {{'decision': one of {list(DECISIONS)}, ...}}", file=str(path), field=f"episodes.{k}")
        if e["decision"] == "edit" and not isinstance(e.get("starts"), list):
            raise DataError("an 'edit' entry needs 'starts': [frame, ...]", file=str(path), field=f"episodes.{k}.starts")
    return data


def review_entry(path: Path | None, episode_index: int) -> dict[str, Any] | None:
    """This episode's review entry, or None (the only part of the file its fingerprint sees)."""
    if path is None:
        return None
    entry = read_review(path)["episodes"].get(str(episode_index))
    return copy.deepcopy(entry)  # the parsed file is shared: callers get their own copy


def apply_review(record: AnnotationRecord, entry: dict[str, Any] | None, task: TaskSpec, file: str | None = None) -> AnnotationRecord:
    """The record as the reviewer decided: accept keeps the boundaries, reject marks it
    rejected, edit replaces the starts (and entities, when given) and is validated like a manual
    annotation. The annotator's own validation stays in ``validation['annotator']``."""
    if entry is None:
        return record
    d = entry["decision"]
    ep = record.episode_index
    validation = {**record.validation, "review": d}
    if entry.get("note"):
        validation["review_note"] = entry["note"]
    if d == "reject":
        return replace(record, review_state="rejected", validation=validation)
    if d == "accept":
        return replace(record, review_state="accepted", validation=validation)
    starts = [int(s) for s in entry["starts"]]
    if len(starts) != len(task.subtasks):
        raise DataError(f"the review edit gives {len(starts)} starts, the task has {len(task.subtasks)} subtasks", file=file, episode=ep, field="starts")
    ents = entry.get("entities")
    if ents is not None and len(ents) != len(task.subtasks):
        raise DataError(f"the review edit gives {len(ents)} entity lists, the task has {len(task.subtasks)} subtasks", file=file, episode=ep, field="entities")
    edited = replace(
        record, subtasks=build_subtasks(starts, record.length, task, [list(e) for e in ents] if ents is not None else [s.entities for s in record.subtasks]),
        review_state="accepted", repairs=[*record.repairs, f"review edit: starts {record.starts} -> {starts}" + (", entities edited" if ents is not None else "")],
        validation={"ok": True, "errors": [], "flagged": False, "review": "edit", "annotator": record.validation, **({"review_note": entry["note"]} if entry.get("note") else {})},
    )
    validate_record(edited, task, file=file)
    return edited


class StaleDecision(FocalPrepError):
    """An edit made on a version of the episode's entry that has changed since (another tab,
    another reviewer, the command line). Nothing was written."""

    def __init__(self, path: Path, episode_index: int, expected: str, current: dict[str, Any] | None) -> None:
        self.episode_index, self.expected, self.current = episode_index, expected, current
        self.current_version = entry_version(current)
        now = f"it is now {describe_entry(current)}"
        super().__init__(f"{path}: episode {episode_index} was changed by someone else since this edit was made ({now}); "
                         f"nothing was written: reload the episode and make the edit again")


def entry_version(entry: dict[str, Any] | None) -> str:
    """The version of one episode's entry: a short hash of its content ("none" without one).
    Content, not a counter, so that it never enters the entry (and so the fingerprint)."""
    if entry is None:
        return "none"
    return hashlib.sha256(json.dumps(entry, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:16]


def describe_entry(entry: dict[str, Any] | None) -> str:
    if entry is None:
        return "undecided"
    if entry["decision"] == "edit":
        return f"edit with starts {entry.get('starts')}"
    return entry["decision"]


@contextmanager
def review_lock(path: Path):
    """An exclusive lock on the review file's sibling ``<name>.lock`` (flock: released when the
    process dies, so a crash never leaves it held)."""
    path = Path(path)
    lock = path.with_name(path.name + ".lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "a+b") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def write_review_entry(path: Path, episode_index: int, entry: dict[str, Any] | None, expected_version: str | None = None) -> dict[str, Any]:
    """Set (or with None remove) one episode's entry; the file is rewritten atomically, under
    the lock. With ``expected_version``, refuse (``StaleDecision``) unless the entry is still
    the one the edit was made on."""
    path = Path(path)
    if entry is not None and entry.get("decision") not in DECISIONS:
        raise DataError(f"decision must be one of {list(DECISIONS)}", file=str(path), episode=episode_index)
    with review_lock(path):
        data = _parse_review(path) if path.exists() else {"format": FORMAT, "episodes": {}}  # fresh: never a cached parse
        eps = copy.deepcopy(data["episodes"])
        current = eps.get(str(episode_index))
        if expected_version is not None and entry_version(current) != expected_version:
            raise StaleDecision(path, episode_index, expected_version, current)
        if entry is None:
            eps.pop(str(episode_index), None)
        else:
            eps[str(episode_index)] = entry
        data = {"format": FORMAT, "episodes": dict(sorted(eps.items(), key=lambda kv: int(kv[0])))}
        write_json_atomic(path, data)
    return data


def check_edit(entry: dict[str, Any], task: TaskSpec, episode_index: int, length: int) -> None:
    """An edit is validated when it is made, like the annotation it replaces (it would otherwise
    fail on the next run): as many starts as the task has subtasks, increasing from 0, inside
    the episode, entities among the task's. Raises a DataError naming the episode."""
    placeholder = AnnotationRecord(episode_index, task.task, length, [Subtask(i, s.description, 0, 0, list(s.entities)) for i, s in enumerate(task.subtasks)], {})
    apply_review(placeholder, entry, task, file=None)


# ----------------------------------------------------------------------------- QA (pure)


def boundary_errors(starts: list[int], reference: list[int]) -> list[int]:
    """Signed error (annotation - reference) of each boundary after the first (frame 0)."""
    if len(starts) != len(reference):
        raise ValueError(f"{len(starts)} starts against {len(reference)} reference starts")
    return [int(a) - int(b) for a, b in zip(starts[1:], reference[1:])]


def qa_report(starts: dict[int, list[int]], reference: dict[int, list[int]], against: str, tolerance: int = 3,
              flags: dict[int, bool] | None = None) -> dict[str, Any]:
    """Per episode and total: signed and absolute boundary errors in frames, the share within
    ``tolerance``. Episodes missing from either side are listed, not guessed."""
    per: dict[str, Any] = {}
    allerr: list[int] = []
    for ep in sorted(set(starts) & set(reference)):
        e = boundary_errors(starts[ep], reference[ep])
        allerr += e
        per[str(ep)] = {"starts": list(starts[ep]), "reference": list(reference[ep]), "errors": e,
                        "mean_abs": float(np.mean(np.abs(e))) if e else 0.0, "max_abs": int(max(map(abs, e), default=0)),
                        **({"flagged": bool(flags.get(ep))} if flags is not None else {})}
    a = np.abs(np.asarray(allerr, dtype=float))
    total = {"episodes": len(per), "boundaries": len(allerr), "mean_abs": float(a.mean()) if len(a) else 0.0,
             "max_abs": int(a.max()) if len(a) else 0, "within_tolerance": float((a <= tolerance).mean()) if len(a) else 1.0, "tolerance": tolerance}
    return {"against": against, "episodes": per, "total": total,
            "unmatched": sorted(set(starts) ^ set(reference))}


def describe_qa(rep: dict[str, Any]) -> str:
    lines = [f"boundary error against {rep['against']} (frames, annotation - reference):"]
    for ep, r in rep["episodes"].items():
        flag = "  FLAGGED" if r.get("flagged") else ""
        lines.append(f"  episode {ep}: errors {r['errors']}  mean |e| {r['mean_abs']:.2f}  max {r['max_abs']}{flag}")
    t = rep["total"]
    lines.append(f"  total: {t['boundaries']} boundaries in {t['episodes']} episodes, mean |e| {t['mean_abs']:.2f}, max {t['max_abs']}, "
                 f"{100 * t['within_tolerance']:.0f}% within {t['tolerance']} frames")
    if rep["unmatched"]:
        lines.append(f"  episodes on one side only: {rep['unmatched']}")
    return "\n".join(lines)
