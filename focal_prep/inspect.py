"""``focal-prep inspect``: a Rerun recording of what the pipeline produced for some episodes.

Per frame and view: the image (JPEG), each entity mask as a labelled segmentation overlay,
the relevance mask of the chosen scope, and the coverage heatmap of each teacher grid drawn
over the image (plus the exact grid as a tensor). Per frame: the subtask (text log at
boundaries, index as a series), validity per branch and scope, mask masses, and the pooled
target vectors (bar charts). Annotation provenance and mask QA flags go to a text log.

Images, masks and annotations come from the dataset and the cache of the run config;
targets come from the release when one is given, else from the cache (work in progress).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .config import RunConfig, load_run_config
from .errors import ConfigError, FocalPrepError
from .math.coverage import GridMap, patch_coverage
from .stages.annotation_files import read_annotation, relevance_masks
from .stages.common import SCOPES, read_masks
from .teachers import geometry_grid_map, motion_grid_map

RELEVANCE_CLASS = 255
PALETTE = [(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180), (70, 240, 240), (240, 50, 230)]


def _unit_dirs(cfg: RunConfig, episode: int) -> dict[str, Path]:
    """The completed cache units of this episode under the config's current fingerprints."""
    from .engine import build_plan

    plan = build_plan(cfg, until="pool", episodes=[episode])
    out = {}
    for stage in plan.selected:
        u = plan.units[stage][0]
        if u.status != "cached":  # (a unit pending on its upstream has no fingerprint, so no folder, yet)
            if stage in ("ingest", "annotate", "masks"):
                raise FocalPrepError(f"episode {episode}: stage {stage} has not run for the current config ({u.reason}); run `focal-prep run {cfg.source_path} --until masks` first")
            continue
        out[stage] = plan.store.unit_dir(stage, u.unit, u.fingerprint)  # type: ignore[union-attr]
    return out


def _targets_from_cache(dirs: dict[str, Path]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for branch in ("geometry", "motion"):
        if "pool" not in dirs:
            continue
        with np.load(dirs["pool"] / f"{branch}.npz") as z:
            for k in z.files:
                if not k.startswith("moments"):
                    out[f"{branch}|{k}"] = z[k]
    return out


def _targets_from_release(release: Path, episode: int, length: int) -> dict[str, np.ndarray]:
    from .release import ReleaseReader

    r = ReleaseReader(release, scopes=SCOPES, raw=True)
    pos = [r.position(episode, f) for f in range(length)]
    out: dict[str, np.ndarray] = {}
    for s in SCOPES:
        out[f"geometry|target|{s}"] = np.stack([r.target("geometry", s, i, raw=True) for i in pos])
        out[f"motion|target|{s}"] = np.stack([r.target("motion", s, i, raw=True) for i in pos])
        for key, col, dt in (("geometry|valid", "geometry_valid", bool), ("geometry|view_mass", "geometry_view_mass", np.float32),
                             ("motion|valid", "motion_valid", bool), ("motion|mass", "motion_mass", np.float32)):
            c = r.column(f"{col}_{s}")
            out[f"{key}|{s}"] = np.array([c[i] for i in pos], dt)
    return out


def _heatmap(w: np.ndarray, gm: GridMap) -> np.ndarray:
    """Coverage [rows, cols] drawn back onto the original image (RGBA; cropped-away pixels and
    padding are transparent)."""
    def cell_of(am) -> np.ndarray:
        centre = (np.arange(am.n_src) + 0.5) * am.scale + am.offset
        cell = np.floor(centre / am.patch).astype(int)
        return np.where((cell >= 0) & (cell < am.n_cells), cell, -1)

    ry, cx = cell_of(gm.rows), cell_of(gm.cols)
    vals = w[np.clip(ry, 0, None)][:, np.clip(cx, 0, None)] * ((ry >= 0)[:, None] & (cx >= 0)[None, :])
    rgb = cv2.applyColorMap((vals * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)[..., ::-1]
    alpha = (vals * 170).astype(np.uint8)
    return np.dstack([rgb, alpha])


def ground_truth_starts(path: Path | None, episode: int) -> list[int] | None:
    """Subtask starts of an episode in a manual annotation file (the demos' ground truth), to
    show beside the annotator's (e.g. a VLM's) boundaries."""
    if path is None:
        return None
    try:
        rows = json.loads(Path(path).read_text(encoding="utf-8")).get("episodes", {}).get(str(episode))
        return None if rows is None else [int(r["start"]) for r in rows]
    except (OSError, UnicodeDecodeError, ValueError, AttributeError, KeyError, TypeError) as e:
        raise ConfigError(f"{path}: cannot read the ground-truth annotation file: {type(e).__name__}: {e}") from None


def write_recording(cfg: RunConfig, episodes: list[int], path: Path | None, scope: str = "subtask", release: Path | None = None, spawn: bool = False, serve: bool = False,
                    ground_truth: Path | None = None) -> dict[str, Any]:
    import rerun as rr
    import rerun.blueprint as rrb

    from .sources import source_for

    d = cfg.dataset
    src = source_for(cfg)
    eps = {e.episode_index: e for e in src.episodes()}
    rec = rr.RecordingStream("focal-prep", recording_id=f"focal-prep-{'-'.join(map(str, episodes))}")
    views = list(dict.fromkeys([*cfg.views.geometry, cfg.views.motion]))
    blueprint = rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(*[rrb.Spatial2DView(origin=f"episode_{episodes[0]}/{v}", name=v) for v in views]),
            rrb.Vertical(
                rrb.TimeSeriesView(origin=f"episode_{episodes[0]}/valid", name="validity"),
                rrb.TimeSeriesView(origin=f"episode_{episodes[0]}/mass", name="mask mass"),
                rrb.BarChartView(origin=f"episode_{episodes[0]}/targets/geometry_{scope}", name=f"geometry target ({scope})"),
                rrb.BarChartView(origin=f"episode_{episodes[0]}/targets/motion_{scope}", name=f"motion target ({scope})"),
                rrb.TextLogView(origin=f"episode_{episodes[0]}/log", name="subtasks, provenance, QA"),
            ),
            column_shares=[2, 1],
        ),
        collapse_panels=True,
    )
    if path is not None:
        rec.save(path, default_blueprint=blueprint)
    elif spawn:
        rec.spawn(default_blueprint=blueprint)
    elif serve:
        url = rec.serve_grpc(default_blueprint=blueprint)
        rr.serve_web_viewer(connect_to=url, open_browser=False)
        print(f"serving the recording at {url} (web viewer on http://localhost:9090); Ctrl-C to stop")
    summary: dict[str, Any] = {"episodes": {}}
    for epi in episodes:
        if epi not in eps:
            raise FocalPrepError(f"episode {epi} is not in the dataset {cfg.path(d.root)}")
        ep = eps[epi]
        dirs = _unit_dirs(cfg, epi)
        ann = read_annotation(dirs["annotate"])
        masks = read_masks(dirs["masks"])
        qa = json.loads((dirs["masks"] / "qa.json").read_text())
        targets = _targets_from_release(release, epi, ep.length) if release else _targets_from_cache(dirs)
        entities = sorted({e for st in ann.subtasks for e in st.entities})
        base = f"episode_{epi}"
        classes = [rr.AnnotationInfo(id=i + 1, label=e, color=PALETTE[i % len(PALETTE)]) for i, e in enumerate(entities)]
        classes.append(rr.AnnotationInfo(id=RELEVANCE_CLASS, label=f"relevance ({scope})", color=(255, 255, 255)))
        rec.log(base, rr.AnnotationContext(classes), static=True)
        lines = [f"annotator: {json.dumps(ann.annotator)}", f"review state: {ann.review_state}", f"validation: {json.dumps(ann.validation)}"]
        lines += [f"repair: {r}" for r in ann.repairs]
        for v, per in qa.items():
            for e, q in per.items():
                flag = " FLAG near-full frames %s" % q["near_full_frames"] if q["near_full_frames"] else ""
                lines.append(f"mask QA {v}/{e}: empty {q['empty_rate']:.0%}, mean area {q['mean_area']:.1%}{flag}")
                lines += source_qa_lines(v, e, q.get("source"))  # issue 14: tracking flags
        rel = {v: relevance_masks(ann, masks, v) for v in views}
        grids = {v: {} for v in views}
        for v in views:
            h, w = masks.shapes[v]
            if v in cfg.views.geometry:
                grids[v]["vggt"] = geometry_grid_map(cfg.stages.geometry.teacher, h, w)
            if v == cfg.views.motion:
                grids[v]["track4world"] = motion_grid_map(cfg.stages.motion.teacher, h, w)
        cover = {v: {t: patch_coverage(rel[v][scope], gm) for t, gm in grids[v].items()} for v in views}
        frames = {v: src.frames(ep, v) for v in views}
        from .math.schedule import subtask_of_frames

        sub = subtask_of_frames(ann.starts, ep.length)
        gt_starts = ground_truth_starts(ground_truth, epi)
        gt_sub = subtask_of_frames(gt_starts, ep.length) if gt_starts else None
        if gt_starts:
            err = [a - g for a, g in zip(ann.starts[1:], gt_starts[1:])]
            lines.append(f"boundaries vs ground truth: annotator {ann.starts}, ground truth {gt_starts}, error (frames) {err}")
        for t in range(ep.length):
            rec.set_time("frame", sequence=t)
            if t == 0:
                for line in lines:
                    rec.log(f"{base}/log/provenance", rr.TextLog(line, level="INFO"))
            if t in ann.starts:
                st = ann.subtasks[int(sub[t])]
                rec.log(f"{base}/log/subtask", rr.TextLog(f"subtask {st.index}: {st.description} {st.entities}", level="INFO"))
            rec.log(f"{base}/subtask_index", rr.Scalars(float(sub[t])))
            if gt_sub is not None:  # beside the annotator's: where the ground truth starts each subtask
                rec.log(f"{base}/subtask_index_ground_truth", rr.Scalars(float(gt_sub[t])))
                if t in gt_starts:
                    rec.log(f"{base}/log/ground_truth", rr.TextLog(f"ground truth: subtask {int(gt_sub[t])} starts", level="INFO"))
            for v in views:
                ok, jpg = cv2.imencode(".jpg", frames[v][t][..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
                rec.log(f"{base}/{v}/image", rr.EncodedImage(contents=jpg.tobytes(), media_type="image/jpeg"))
                for i, e in enumerate(entities):
                    rec.log(f"{base}/{v}/masks/{e}", rr.SegmentationImage((masks.get(v, e)[t] * (i + 1)).astype(np.uint8)))
                rec.log(f"{base}/{v}/relevance", rr.SegmentationImage((rel[v][scope][t] * RELEVANCE_CLASS).astype(np.uint8)))
                for tname, gm in grids[v].items():
                    rec.log(f"{base}/{v}/coverage/{tname}", rr.Image(_heatmap(cover[v][tname][t], gm), color_model="RGBA"))
                    rec.log(f"{base}/grids/{v}/{tname}", rr.Tensor(cover[v][tname][t].astype(np.float32), dim_names=["row", "col"]))
            for b in ("geometry", "motion"):
                for s in SCOPES:
                    key = f"{b}|valid|{s}"
                    if key in targets:
                        rec.log(f"{base}/valid/{b}_{s}", rr.Scalars(float(targets[key][t])))
                if f"{b}|target|{scope}" in targets:
                    rec.log(f"{base}/targets/{b}_{scope}", rr.BarChart(targets[f"{b}|target|{scope}"][t].astype(np.float32)))
            for s in SCOPES:
                if f"geometry|view_mass|{s}" in targets:
                    for vi, v in enumerate(cfg.views.geometry):
                        rec.log(f"{base}/mass/geometry_{s}/{v}", rr.Scalars(float(targets[f"geometry|view_mass|{s}"][t][vi])))
                if f"motion|mass|{s}" in targets:
                    rec.log(f"{base}/mass/motion_{s}", rr.Scalars(float(targets[f"motion|mass|{s}"][t])))
        summary["episodes"][epi] = {"frames": ep.length, "entities": entities}
    rec.flush()
    if serve:
        import time

        try:
            while True:
                time.sleep(1)
        except KeyboardInterrupt:
            pass
    rec.disconnect()  # writes the file's footer
    return summary


def source_qa_lines(view: str, entity: str, sq: dict | None) -> list[str]:
    """One text-log line for a mask source's tracking QA (grounded-sam2, sam3), if any."""
    if not sq:
        return []
    detail = {k: sq[k] for k in ("track_switch_frames", "area_jump_frames", "low_score_keyframes") if sq.get(k)}
    flags = ", ".join(sq.get("flags", [])) or "none"
    return [f"tracking QA {view}/{entity}: flags {flags}; detected on {sq.get('detected_keyframes', 0)}/{sq.get('keyframes', 0)} keyframes, "
            f"mean score {sq.get('mean_detection_score', 0.0):.2f}" + (f"; {json.dumps(detail)}" if detail else "")]


def inspect_command(args: argparse.Namespace) -> int:
    target = Path(args.target)
    release = None
    if target.is_dir() or target.name == "manifest.json":
        release = target.parent if target.name == "manifest.json" else target
        if not args.config:
            raise ConfigError(f"{target} is a release: images and masks come from the dataset and cache, so pass --config RUN_CONFIG too")
        cfg = load_run_config(args.config)
    else:
        cfg = load_run_config(target)
    if not (args.save or args.spawn or args.serve):
        raise ConfigError("say where the recording goes: --save out.rrd, --spawn or --serve")
    out = Path(args.save) if args.save else None
    if out is not None:
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:  # a parent is a regular file, or not writable
            raise ConfigError(f"--save {out}: cannot write there: {e.strerror or e}") from None
    gt = Path(args.ground_truth) if getattr(args, "ground_truth", None) else None
    for epi in args.episode:  # read (and so check) the file before anything is decoded
        ground_truth_starts(gt, epi)
    write_recording(cfg, args.episode, out, scope=args.scope, release=release, spawn=args.spawn, serve=args.serve, ground_truth=gt)
    if out is not None:
        print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB); open it with: rerun {out}")
    return 0
