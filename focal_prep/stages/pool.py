"""pool: the subtask / task / full targets of one episode, from the teachers' cached atom sums
and the annotation (SPEC 3, 5, 6). Cheap: a boundary edit or a review costs only this stage.

For each frame and scope the relevance entities give a bit set; the union's numerator and
mass are the sums over the atoms whose code meets it (every atom for ``full``). Checks that
the atom table matches the masks and that the annotation names only entities that have masks.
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
from ..math.atoms import entity_bits, select_atoms, sum_atoms
from ..math.pooling import geometry_target_from_sums, motion_target_from_sums
from ..math.schedule import clip_frames, subtask_of_frames
from ..math.stats import Moments
from .annotation_files import read_annotation
from .common import SCOPES, AtomSums, read_atoms, read_masks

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
        masks = read_masks(ctx.upstream["masks"])
        geo, mot = read_atoms(ctx.upstream["geometry"]), read_atoms(ctx.upstream["motion"])
        views = ctx.params["geometry_views"]
        check_atoms(geo, masks, views, epi, "geometry")
        check_atoms(mot, masks, [ctx.params["motion_view"]], epi, "motion")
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


def check_atoms(atoms: AtomSums, masks, views: list[str], episode: int, branch: str) -> None:
    """The cached atom table must be the masks' partition (same entity table, same atoms per
    frame and view) and finite: a stale or damaged cache is a named error, never a target."""
    if atoms.entities != masks.entities:
        raise DataError(f"the {branch} cache was made for entities {atoms.entities}, the masks have {masks.entities}", episode=episode, field=branch)
    bad = ~np.isfinite(atoms.sums).all(axis=1) | ~np.isfinite(atoms.mass)
    if bad.any():
        raise DataError(f"the {branch} cache holds NaN or Inf sums", episode=episode, frame=int(atoms.frame[np.nonzero(bad)[0][0]]), field=branch)
    for vi, v in enumerate(views):
        sel = atoms.view == vi
        f, c = atoms.frame[sel], atoms.code[sel]
        if f.size and np.any(np.diff(f) < 0):
            raise DataError(f"the {branch} cache's rows are not ordered by frame (damaged cache)", episode=episode, field=v)
        lo = np.searchsorted(f, np.arange(masks.length), "left")
        hi = np.searchsorted(f, np.arange(masks.length), "right")
        for t in range(masks.length):
            cached = c[lo[t]:hi[t]]
            now = np.unique(masks.frame_codes(v, t))
            if not np.array_equal(np.sort(cached), now):
                raise DataError(f"the {branch} cache's atoms {cached.tolist()} do not match the masks' atoms {now.tolist()} (stale or damaged cache)",
                                episode=episode, frame=t, field=v)
