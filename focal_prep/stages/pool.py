"""pool: the subtask / task / full targets of one episode, from the teachers' cached atom sums
and the annotation (SPEC 3, 5, 6). Cheap: a boundary edit or a review costs only this stage.

For each frame and scope the relevance entities give a bit set; the union's numerator and
mass are the sums over the atoms whose code meets it (every atom for ``full``). Checks that
the atom table is the one the teacher pass computed from these masks (the masks file's
SHA-256 and per-(frame, view) checksums of the atom codes, recorded by the teacher pass: no
mask pixel is read, so the cost does not grow with the image size) and that the annotation
names only entities that have masks.
Writes ``geometry.npz`` and ``motion.npz`` (raw float32 targets, validity, masses, per-episode
moments for ``stats``), the format the release reads.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..atomic import write_npz_atomic
from ..config import RunConfig
from ..engine import Stage, UnitContext
from ..errors import DataError
from ..hashing import sha256_file
from ..math.atoms import entity_bits, partition_checksums, select_atoms, sum_atoms
from ..math.pooling import geometry_target_from_sums, motion_target_from_sums
from ..math.schedule import clip_frames, subtask_of_frames
from ..math.stats import Moments
from .annotation_files import read_annotation
from .common import MASKS_FILE, SCOPES, AtomSums, read_atoms, read_mask_entities

OUTPUTS = {"geometry": "geometry.npz", "motion": "motion.npz"}


class PoolStage(Stage):
    name = "pool"
    version = "1"
    reads = {"annotate": ("annotation.json",), "masks": ("masks.npz",), "geometry": ("atoms.npz",), "motion": ("atoms.npz",)}

    def params(self, config: RunConfig) -> dict[str, Any]:
        return {"geometry_views": list(config.views.geometry), "motion_view": config.views.motion,
                "horizon": config.horizon, "clip_frames": config.clip_frames}

    def run(self, ctx: UnitContext) -> dict[str, Any]:
        ep = ctx.episode
        assert ep is not None
        T, epi = ep.length, ep.episode_index
        ann = read_annotation(ctx.upstream["annotate"])
        masks = MasksRef(ctx.upstream["masks"])
        geo, mot = read_atoms(ctx.upstream["geometry"]), read_atoms(ctx.upstream["motion"])
        views = ctx.params["geometry_views"]
        check_atoms(geo, masks, views, T, epi, "geometry")
        check_atoms(mot, masks, [ctx.params["motion_view"]], T, epi, "motion")
        bits = scope_bits(ann, masks.entities, T, epi)
        summary: dict[str, Any] = {}

        V = len(views)
        g_out: dict[str, dict[str, np.ndarray]] = {}
        for s in SCOPES:
            sel = select_atoms(geo.code, bits[s][geo.frame])
            num, mass = sum_atoms(geo.frame.astype(np.int64) * V + geo.view, geo.sums, geo.mass, sel, T * V)
            g_out[s] = geometry_target_from_sums(num.reshape(T, V, -1), mass.reshape(T, V))
        complete = mot.clip_complete if mot.clip_complete is not None else np.zeros(T, bool)
        m_out: dict[str, dict[str, np.ndarray]] = {}
        for s in SCOPES:
            sel = select_atoms(mot.code, bits[s][mot.frame])
            num, mass = sum_atoms(mot.frame.astype(np.int64), mot.sums, mot.mass, sel, T)
            m_out[s] = motion_target_from_sums(num, mass, complete)

        sub = subtask_of_frames(ann.starts, T)
        H, K = ctx.params["horizon"], ctx.params["clip_frames"]
        crosses = np.array([bool(complete[t] and sub[clip_frames(t, H, K)[-1]] != sub[t]) for t in range(T)])
        for branch, out in (("geometry", g_out), ("motion", m_out)):
            a: dict[str, np.ndarray] = {}
            if branch == "motion":
                a |= {"clip_complete": complete, "crosses_boundary": crosses}
            for s in SCOPES:
                for k, v in out[s].items():
                    a[f"{k}|{s}"] = v
                for k, v in Moments.of(out[s]["target"][out[s]["valid"]]).to_arrays().items():
                    a[f"moments|{s}|{k}"] = v
                summary[f"{branch}_valid_{s}"] = int(out[s]["valid"].sum())
            write_npz_atomic(ctx.out_dir / OUTPUTS[branch], a, compress=False)
        return summary


def annotation_usable(ann) -> bool:
    """A rejected annotation, or one the annotator flagged and no reviewer accepted, gives no
    subtask or task target (its boundaries are placeholders): never a silent wrong target."""
    if ann.review_state == "rejected":
        return False
    return not (ann.validation.get("flagged") and ann.review_state != "accepted")


def scope_bits(ann, table: list[str], T: int, episode: int) -> dict[str, np.ndarray]:
    """Per frame, the code bits of each scope's relevance entities (-1: every atom; 0: none,
    for an annotation that is not usable)."""
    sub = subtask_of_frames(ann.starts, T)
    per_subtask = []
    for st in ann.subtasks:
        try:
            per_subtask.append(entity_bits(st.entities, table))
        except KeyError as e:
            raise DataError(f"subtask {st.index} names entity {e.args[0]!r}, which has no mask (masks exist for the task's entities {table}); "
                            f"add it to the task manifest's entities", episode=episode, frame=st.start) from None
    sub_bits = np.array(per_subtask, np.int64)[sub]
    task_bits = np.int64(0)
    for b in per_subtask:
        task_bits |= b
    if not annotation_usable(ann):
        sub_bits, task_bits = np.zeros(T, np.int64), np.int64(0)
    return {"subtask": sub_bits, "task": np.full(T, task_bits, np.int64), "full": np.full(T, -1, np.int64)}


class MasksRef:
    """What pool needs of the masks unit: its entity table and its file's SHA-256 (never the planes)."""

    def __init__(self, unit_dir) -> None:
        self.path = unit_dir / MASKS_FILE
        self.entities = read_mask_entities(unit_dir)
        self._sha256: str | None = None

    @property
    def sha256(self) -> str:
        if self._sha256 is None:
            self._sha256 = sha256_file(self.path)
        return self._sha256


def check_atoms(atoms: AtomSums, masks: MasksRef, views: list[str], length: int, episode: int, branch: str) -> None:
    """The cached atom table must be the masks' partition (made from this masks file, with the
    same entity table, every (frame, view)'s codes matching the checksum the teacher pass
    recorded) and finite: a stale or damaged cache is a named error, never a target."""
    if atoms.entities != masks.entities:
        raise DataError(f"the {branch} cache was made for entities {atoms.entities}, the masks have {masks.entities}", episode=episode, field=branch)
    if atoms.partition is None or not atoms.masks_sha256:
        raise DataError(f"the {branch} cache does not record which masks it was computed from (written by an older focal-prep); "
                        f"re-run the {branch} stage", episode=episode, field=branch)
    if atoms.masks_sha256 != masks.sha256:
        raise DataError(f"the {branch} cache was computed from other masks (masks.npz SHA-256 {atoms.masks_sha256[:12]}, now {masks.sha256[:12]}): "
                        f"stale cache", episode=episode, field=branch)
    bad = ~np.isfinite(atoms.sums).all(axis=1) | ~np.isfinite(atoms.mass)
    if bad.any():
        raise DataError(f"the {branch} cache holds NaN or Inf sums", episode=episode, frame=int(atoms.frame[np.nonzero(bad)[0][0]]), field=branch)
    V = len(views)
    if atoms.partition.shape != (length, V):
        raise DataError(f"the {branch} cache's checksums cover {atoms.partition.shape} (frames, views), the episode has ({length}, {V}) (damaged cache)",
                        episode=episode, field=branch)
    in_range = (atoms.frame >= 0) & (atoms.frame < length) & (atoms.view >= 0) & (atoms.view < V)
    if not in_range.all():
        j = int(np.argmin(in_range))
        raise DataError(f"the {branch} cache has a row for frame {int(atoms.frame[j])}, view {int(atoms.view[j])} outside the episode (damaged cache)",
                        episode=episode, field=branch)
    for vi, v in enumerate(views):
        f = atoms.frame[atoms.view == vi]
        if f.size and np.any(np.diff(f) < 0):
            raise DataError(f"the {branch} cache's rows are not ordered by frame (damaged cache)", episode=episode, field=v)
    now = partition_checksums(atoms.frame, atoms.view, atoms.code, length, V)
    wrong = np.argwhere(now != atoms.partition)
    if wrong.size:
        t, vi = (int(x) for x in wrong[0])
        cached = atoms.code[(atoms.frame == t) & (atoms.view == vi)]
        raise DataError(f"the {branch} cache's atoms {cached.tolist()} do not match the masks' atoms (the checksum its teacher pass recorded "
                        f"from the masks differs: damaged cache)", episode=episode, frame=t, field=views[vi])
