"""What the review page shows and what its decisions do, without HTTP.

Everything is read from the run's folders: the annotate and masks stages' unit outputs under
the current fingerprints (else the newest earlier ones, shown as stale), the review file, the
task manifest and, when given, a ground-truth annotation file. Nothing is recomputed here but
the frame strips (``media.py``); a decision changes only the review file, exactly as
``focal-prep review --accept/--reject/--edit-starts`` does, and the page then shows the plan a
run would follow (``focal-prep run --dry-run``) and can start that run (annotate + pool of the
episode, in this process).
"""

from __future__ import annotations

import json
import threading
import time
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from ..annotators import AnnotationRecord
from ..annotators.review import (DECISIONS, StaleDecision, boundary_errors, check_edit, entry_version, qa_report, read_review,
                                 write_review_entry)
from ..annotators.review_cli import unit_output
from ..config import GripperEventsParams, RunConfig, VLMAnnotatorParams
from ..errors import ConfigError, DataError, FocalPrepError
from ..stages.annotation_files import ANNOTATION_FILE, read_annotation
from ..stages.common import MASKS_FILE, TaskLookup, read_masks
from .media import StripCache, mask_planes, strip_size

STATUS_OF_DECISION = {"accept": "accepted", "reject": "rejected", "edit": "edited"}
MAX_NOTE = 4000
DEFAULT_SNAP_FRAMES = 3


class RequestError(FocalPrepError):
    """A request the page (or a hand-made client) got wrong: answered 400 with the message."""


class NotFound(FocalPrepError):
    """An episode or view that does not exist: answered 404."""


class Busy(FocalPrepError):
    """A run is already in progress: answered 409."""


@lru_cache(maxsize=4096)
def _record(unit_dir: str) -> AnnotationRecord:
    return read_annotation(Path(unit_dir))  # unit folders are immutable: read once


@lru_cache(maxsize=4096)
def _mask_qa(unit_dir: str) -> dict[str, Any]:
    try:
        return json.loads((Path(unit_dir) / "qa.json").read_text())
    except (OSError, ValueError):
        return {}


def mask_flags(qa: dict[str, Any]) -> list[str]:
    """The mask QA findings worth a reviewer's look, one short phrase each."""
    out = []
    for view, per in qa.items():
        for ent, q in per.items():
            if q.get("never_visible"):
                out.append(f"{view}/{ent}: never visible")
            if q.get("near_full_frames"):
                out.append(f"{view}/{ent}: near-full in {len(q['near_full_frames'])} frames")
            for f in (q.get("source") or {}).get("flags", []):
                out.append(f"{view}/{ent}: {f}")
    return out


def load_ground_truth(path: Path | None) -> dict[int, list[dict[str, Any]]]:
    """episode -> its ground-truth subtasks ({start, description, entities}) from a manual
    annotation file (the demos' ground_truth.json); a bad file is a ConfigError naming it."""
    if path is None:
        return {}
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
        eps = data.get("episodes") if isinstance(data, dict) else None
        if not isinstance(eps, dict):
            raise ValueError("expected {'episodes': {index: [{'start': frame, ...}, ...]}}")
        return {int(k): [{"start": int(r["start"]), "description": r.get("description"), "entities": list(r.get("entities") or [])} for r in v]
                for k, v in eps.items()}
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise ConfigError(f"{path}: cannot read the ground-truth annotation file: {type(e).__name__}: {e}") from None


class ReviewSession:
    """One run config under review. Thread-safe: the server calls it from its worker threads."""

    def __init__(self, cfg: RunConfig, ground_truth: Path | None = None, tolerance: int = 3) -> None:
        from ..sources import source_for

        p = cfg.stages.annotate
        if p is None:
            raise ConfigError(f"{cfg.source_path}: no `stages.annotate` to review")
        if p.review is None:
            raise ConfigError(f"{cfg.source_path}: stages.annotate.review names no review file; add e.g. `review: review.json` "
                              "under stages.annotate (the page writes its decisions there, as `focal-prep review --accept` does)")
        if tolerance < 0:
            raise ConfigError(f"--tolerance must be 0 or more frames (got {tolerance})")
        self.cfg = cfg
        self.params = p
        self.review_path = cfg.path(p.review)
        read_review(self.review_path)  # a broken review file is named now, not on the first page
        self.ground_truth_path = Path(ground_truth) if ground_truth else None
        self.ground_truth = load_ground_truth(self.ground_truth_path)
        self.tolerance = tolerance
        self.source = source_for(cfg)
        self.episode_list = self.source.episodes()
        self.episodes = {e.episode_index: e for e in self.episode_list}
        stray = sorted(set(self.ground_truth) - set(self.episodes))
        if stray:
            raise ConfigError(f"{self.ground_truth_path}: ground truth for episodes {stray[:10]}, which the dataset does not have")
        self.tasks = TaskLookup(cfg)
        self.views = list(dict.fromkeys([*cfg.views.geometry, cfg.views.motion]))
        self.strips = StripCache(cfg.path(cfg.output_root) / "review" / "strips")
        self._lock = threading.Lock()
        self._plan: Any = None
        self._plan_key: Any = None
        self._generation = 0
        self._masks: dict[str, Any] = {}
        self.runs = RunJobs(self)

    # ------------------------------------------------------------------ reading
    def invalidate(self) -> None:
        """After a decision or a run: the next read plans again."""
        with self._lock:
            self._generation += 1

    def _review_stamp(self) -> Any:
        try:
            st = self.review_path.stat()
            return (st.st_size, st.st_mtime_ns, st.st_ino)
        except FileNotFoundError:
            return None

    def plan(self) -> Any:
        """The plan up to masks (which annotation and masks outputs are current), built again
        only after a decision, a run, or a change of the review file by someone else."""
        from ..engine import build_plan

        key = (self._generation, self._review_stamp())
        with self._lock:
            if self._plan is not None and self._plan_key == key:
                return self._plan
        plan = build_plan(self.cfg, until="masks", all_episodes=self.episode_list)
        with self._lock:
            self._plan, self._plan_key = plan, key
        return plan

    def episode(self, index: int) -> Any:
        if index not in self.episodes:
            raise NotFound(f"episode {index} is not in the dataset (it has {len(self.episodes)} episodes)")
        return self.episodes[index]

    def view(self, name: str) -> str:
        if name not in self.views:
            raise NotFound(f"view {name!r} is not one of the run's views {self.views}")
        return name

    def _annotation(self, plan: Any, ep: int) -> tuple[AnnotationRecord | None, bool]:
        found = unit_output(plan, "annotate", ep, ANNOTATION_FILE)
        return (None, False) if found is None else (_record(str(found[0])), found[1])

    def _entries(self) -> dict[str, Any]:
        return read_review(self.review_path)["episodes"]

    @staticmethod
    def status(rec: AnnotationRecord | None, entry: dict[str, Any] | None) -> str:
        """accepted / rejected / edited (the review file's decision), else flagged (the
        annotator gave up), else the record's own state (unreviewed, or the config's default)."""
        if entry is not None:
            return STATUS_OF_DECISION[entry["decision"]]
        if rec is None:
            return "not annotated"
        if rec.validation.get("flagged"):
            return "flagged"
        return rec.review_state

    @staticmethod
    def shown(rec: AnnotationRecord | None, entry: dict[str, Any] | None, task: Any) -> tuple[list[int], list[list[str]]] | None:
        """The boundaries and entities the next run gives: a pending edit's, else the record's
        (None when there is neither, or when the record no longer fits the task manifest)."""
        n = len(task.subtasks)
        if entry is not None and entry["decision"] == "edit":
            ents = entry.get("entities") or ([s.entities for s in rec.subtasks] if rec and len(rec.subtasks) == n else [s.entities for s in task.subtasks])
            return list(entry["starts"]), [list(e) for e in ents]
        if rec is None or len(rec.subtasks) != n:
            return None
        return rec.starts, [list(s.entities) for s in rec.subtasks]

    def _boundary(self, ep: int, starts: list[int] | None) -> dict[str, Any] | None:
        gt = self.ground_truth.get(ep)
        if gt is None or starts is None:
            return None
        ref = [r["start"] for r in gt]
        if len(ref) != len(starts):
            return {"errors": None, "max_abs": None, "flagged": True, "note": f"{len(starts)} subtasks against {len(ref)} in the ground truth"}
        err = boundary_errors(starts, ref)
        mx = max(map(abs, err), default=0)
        return {"errors": err, "max_abs": mx, "flagged": mx > self.tolerance}

    def summary(self) -> dict[str, Any]:
        """The episode list: one row per episode, counts, and the QA totals."""
        plan = self.plan()
        entries = self._entries()
        rows, starts_all = [], {}
        for ep in self.episode_list:
            i = ep.episode_index
            rec, stale = self._annotation(plan, i)
            entry = entries.get(str(i))
            try:
                shown = self.shown(rec, entry, self.tasks.spec(ep))
            except DataError:  # a task the manifest lacks: the run names it
                shown = None
            masks = unit_output(plan, "masks", i, "qa.json")
            v = rec.validation if rec else {}
            if shown is not None:
                starts_all[i] = shown[0]
            rows.append({
                "episode": i, "task": ep.task, "length": ep.length,
                "status": self.status(rec, entry), "decision": entry["decision"] if entry else None,
                "annotator": (rec.annotator.get("kind") if rec else None), "model": (rec.annotator.get("model") if rec else None),
                "stale": stale, "pending": bool(entry is not None and stale),
                "flagged": bool(v.get("flagged")), "valid": bool(v.get("ok", True)) if rec else None, "reason": v.get("reason"),
                "repairs": len(rec.repairs) if rec else 0,
                "mask_flags": mask_flags(_mask_qa(str(masks[0]))) if masks else [], "masks": masks is not None,
                "boundary": self._boundary(i, shown[0] if shown else None),
            })
        counts: dict[str, int] = {"episodes": len(rows)}
        for r in rows:
            counts[r["status"]] = counts.get(r["status"], 0) + 1
        counts["pending run"] = sum(r["pending"] for r in rows)
        gt = {e: [r["start"] for r in rows_] for e, rows_ in self.ground_truth.items()}
        same = {e: s for e, s in starts_all.items() if e in gt and len(gt[e]) == len(s)}
        qa = qa_report(same, {e: gt[e] for e in same}, f"ground truth {self.ground_truth_path}", self.tolerance)["total"] if same else None
        return {"config": str(self.cfg.source_path), "review_file": str(self.review_path), "ground_truth": str(self.ground_truth_path) if self.ground_truth_path else None,
                "tolerance": self.tolerance, "counts": counts, "qa": qa, "episodes": rows}

    def gripper(self, ep: Any) -> dict[str, Any]:
        """Gripper events of the episode (the annotators' own signal), the frames a dragged
        boundary snaps to (each event's settled frame, as the VLM annotator snaps), and the
        signal itself (0..1) for the timeline."""
        from ..annotators.gripper_events import gripper_events

        p = self.params
        gp = getattr(p, "gripper", None) or (p if isinstance(p, GripperEventsParams) else GripperEventsParams())
        tol = p.snap_tolerance_frames if isinstance(p, VLMAnnotatorParams) and p.snap_tolerance_frames > 0 else DEFAULT_SNAP_FRAMES
        try:
            x = self.source.column(ep, gp.state_key)[:, gp.gripper_dims]
        except (DataError, KeyError, IndexError, ValueError) as e:
            return {"events": [], "snap": [], "tolerance": tol, "signal": [], "note": f"no gripper signal ({gp.state_key} dims {gp.gripper_dims}): {e}"}
        signal = x.max(axis=1) - x.min(axis=1) if gp.reduce == "spread" and x.shape[1] > 1 else x.mean(axis=1)
        if not np.isfinite(signal).all():
            return {"events": [], "snap": [], "tolerance": tol, "signal": [], "note": "the gripper signal has NaN or Inf"}
        events = gripper_events(signal, gp.closing, gp.smooth_frames, gp.min_gap_frames)
        span = float(np.ptp(signal)) or 1.0
        return {"events": [{"start": int(a), "end": int(b), "kind": k} for a, b, k in events],
                "snap": sorted({int(b) for _, b, _ in events if 0 < b < ep.length}), "tolerance": tol,
                "signal": [round(float(v), 3) for v in (signal - signal.min()) / span], "note": None}

    def detail(self, index: int) -> dict[str, Any]:
        """Everything the episode page needs but the pixels."""
        ep = self.episode(index)
        plan = self.plan()
        rec, stale = self._annotation(plan, index)
        entry = self._entries().get(str(index))
        task = self.tasks.spec(ep)
        shown = self.shown(rec, entry, task)
        masks = unit_output(plan, "masks", index, MASKS_FILE)
        views = []
        for v in self.views:
            cam = ep.cameras.get(v) or self.source.camera(v)
            h, w = strip_size(cam.height, cam.width)
            views.append({"name": v, "height": h, "width": w, "source_size": [cam.height, cam.width]})
        order = [e.episode_index for e in self.episode_list]
        k = order.index(index)
        gt = self.ground_truth.get(index)
        return {
            "episode": index, "task": ep.task, "length": ep.length, "fps": ep.fps,
            "previous": order[k - 1] if k > 0 else None, "next": order[k + 1] if k + 1 < len(order) else None,
            "views": views,
            "vocabulary": list(task.entities),
            "manifest": [{"description": s.description, "entities": list(s.entities)} for s in task.subtasks],
            "annotation": None if rec is None else {
                "starts": rec.starts, "subtasks": [{"index": s.index, "description": s.description, "start": s.start, "end": s.end, "entities": s.entities} for s in rec.subtasks],
                "annotator": rec.annotator, "raw_response": rec.raw_response, "validation": rec.validation, "repairs": rec.repairs,
                "review_state": rec.review_state, "stale": stale},
            "shown": None if shown is None else {"starts": shown[0], "entities": shown[1]},
            "status": self.status(rec, entry),
            "review": {"file": str(self.review_path), "entry": entry, "version": entry_version(entry)},
            "ground_truth": None if gt is None else {"file": str(self.ground_truth_path), "subtasks": gt, "boundary": self._boundary(index, shown[0] if shown else None)},
            "tolerance": self.tolerance,
            "gripper": self.gripper(ep),
            "masks": {"available": masks is not None, "stale": bool(masks and masks[1]), "entities": list(task.entities),
                      "qa": _mask_qa(str(masks[0])) if masks else {}, "flags": mask_flags(_mask_qa(str(masks[0]))) if masks else [],
                      "note": None if masks else f"the masks stage has not run for this episode: `focal-prep run {self.cfg.source_path} --until masks`"},
        }

    # ------------------------------------------------------------------ pixels
    def strip(self, index: int, view: str):
        return self.strips.get(self.source, self.episode(index), self.view(view))

    def masks(self, index: int, view: str) -> bytes:
        """The task's entities' mask planes of one view at the strip's size (media.mask_planes)."""
        ep, view = self.episode(index), self.view(view)
        plan = self.plan()
        found = unit_output(plan, "masks", index, MASKS_FILE)
        if found is None:
            raise NotFound(f"episode {index}: no masks yet (run `focal-prep run {self.cfg.source_path} --until masks`)")
        key = f"{found[0]}|{view}"
        with self._lock:
            if key in self._masks:
                return self._masks[key]
        m = read_masks(found[0])
        if view not in m.shapes:
            raise NotFound(f"episode {index}: the masks have no view {view!r} (they have {sorted(m.shapes)})")
        h, w = strip_size(*m.shapes[view])
        data = mask_planes(m, view, list(self.tasks.spec(ep).entities), h, w)
        with self._lock:
            self._masks[key] = data
            while len(self._masks) > 16:
                self._masks.pop(next(iter(self._masks)))
        return data

    # ------------------------------------------------------------------ decisions
    def _entry_from(self, index: int, body: dict[str, Any]) -> dict[str, Any] | None:
        """A review entry from the page's request, checked like the command line checks one."""
        d = body.get("decision")
        if d not in (*DECISIONS, "clear"):
            raise RequestError(f"decision must be one of {[*DECISIONS, 'clear']} (got {d!r})")
        if d == "clear":
            return None
        entry: dict[str, Any] = {"decision": d}
        if d == "edit":
            starts, ents = body.get("starts"), body.get("entities")
            if not isinstance(starts, list) or not all(isinstance(s, int) and not isinstance(s, bool) for s in starts):
                raise RequestError("an edit needs 'starts': a list of frame indices")
            if ents is not None and (not isinstance(ents, list) or not all(isinstance(g, list) and all(isinstance(e, str) for e in g) for g in ents)):
                raise RequestError("'entities' must be a list (one per subtask) of lists of entity names")
            entry["starts"] = starts
            if ents is not None:
                entry["entities"] = ents
            ep = self.episode(index)
            try:
                check_edit(entry, self.tasks.spec(ep), index, ep.length)
            except DataError as e:
                raise RequestError(f"episode {index}: {e.bare_message}") from None
        note = body.get("note")
        if note is not None:
            if not isinstance(note, str) or len(note) > MAX_NOTE:
                raise RequestError(f"'note' must be text of at most {MAX_NOTE} characters")
            if note.strip():
                entry["note"] = note.strip()
        return entry

    def decide(self, index: int, body: dict[str, Any]) -> dict[str, Any]:
        """Write one decision if the entry is still the version the page saw (else
        StaleDecision, nothing written); return the new entry and its version (the page asks
        for the plan next: the answer does not wait for it)."""
        self.episode(index)
        base = body.get("base_version")
        if not isinstance(base, str) or not base:
            raise RequestError("a decision must carry 'base_version': the version of the entry it was made on")
        entry = self._entry_from(index, body)
        write_review_entry(self.review_path, index, entry, expected_version=base)
        self.invalidate()
        return {"entry": entry, "version": entry_version(entry), "status": STATUS_OF_DECISION[entry["decision"]] if entry else None}

    def episode_plan(self, index: int) -> dict[str, Any]:
        """What `focal-prep run` would now do: this episode's units (what `--episodes N` and
        the page's run button run), any other episode's units, and the dataset-level stages,
        all from one plan of the whole dataset (an episode's fingerprints are the same in both)."""
        from ..engine import build_plan

        self.episode(index)
        full = build_plan(self.cfg, all_episodes=self.episode_list)
        units = [{"stage": u.stage, "unit": u.unit, "status": u.status, "reason": u.reason}
                 for s in full.selected for u in full.units[s] if u.episode == index and u.status not in ("cached", "skipped")]
        others = [{"stage": u.stage, "unit": u.unit, "episode": u.episode, "reason": u.reason}
                  for s in full.selected for u in full.units[s] if u.status == "run" and u.episode is not None and u.episode != index]
        dataset = {s: full.counts(s) for s in full.selected if full.spec(s).unit != "episode"}
        return {"episode": index, "command": f"focal-prep run {self.cfg.source_path} --episodes {index}", "units": units,
                "stages": list(dict.fromkeys(u["stage"] for u in units)), "other_episodes": others[:50], "other_episodes_total": len(others),
                "dataset_stages": dataset, "full_command": f"focal-prep run {self.cfg.source_path}"}


class RunJobs:
    """The run a page starts: ``focal-prep run CONFIG --episodes N`` in this process (the
    engine's serial executor, its unit claims guarding against a concurrent command-line run),
    one at a time. Its report goes to ``<output_root>/reports/last_run.json`` as the CLI's does."""

    def __init__(self, session: ReviewSession) -> None:
        self.session = session
        self._lock = threading.Lock()
        self.jobs: dict[int, dict[str, Any]] = {}

    def start(self, index: int) -> dict[str, Any]:
        self.session.episode(index)
        with self._lock:
            running = [j for j in self.jobs.values() if j["state"] == "running"]
            if running:
                raise Busy(f"a run is in progress (episode {running[0]['episode']}, job {running[0]['id']}); wait for it to finish")
            job = {"id": len(self.jobs) + 1, "episode": index, "state": "running", "started": time.time(), "finished": None,
                   "command": f"focal-prep run {self.session.cfg.source_path} --episodes {index}", "summary": "", "ok": None}
            self.jobs[job["id"]] = job
        threading.Thread(target=self._run, args=(job,), name=f"review-run-{job['id']}", daemon=True).start()
        return dict(job)

    def get(self, job_id: int) -> dict[str, Any]:
        with self._lock:
            if job_id not in self.jobs:
                raise NotFound(f"no run job {job_id}")
            return dict(self.jobs[job_id])

    def _run(self, job: dict[str, Any]) -> None:
        from ..atomic import write_json_atomic
        from ..engine import build_plan, run_plan
        from ..engine.executors import make_executor

        s = self.session
        try:
            plan = build_plan(s.cfg, episodes=[job["episode"]], all_episodes=s.episode_list)
            report = run_plan(plan, make_executor(1), progress=False)
            write_json_atomic(s.cfg.path(s.cfg.output_root) / "reports" / "last_run.json", report.to_json())
            result = {"state": "done" if report.ok else "failed", "ok": report.ok, "summary": report.describe()}
        except FocalPrepError as e:
            result = {"state": "failed", "ok": False, "summary": f"error: {e}"}
        except Exception as e:  # noqa: BLE001 - a bug: said in one line, the server goes on
            result = {"state": "failed", "ok": False, "summary": f"error: {type(e).__name__}: {e} (unexpected: `focal-prep --debug {job['command'].removeprefix('focal-prep ')}` shows the traceback)"}
        s.invalidate()
        with self._lock:
            job.update(result, finished=time.time())


__all__ = ["Busy", "NotFound", "RequestError", "ReviewSession", "StaleDecision", "load_ground_truth"]
