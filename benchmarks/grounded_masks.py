"""Grounded-SAM-2 mask source: tracking quality on synthetic detections, and tiny-model cost.

(1) Synthetic-detection benchmark (no models): ground-truth masks of the robosuite demo's
    sidecar (4 episodes x 2 views, 3 cubes, 128 px), with a 12-frame full occlusion of the
    green cube at T/3, under four detector failure modes: the red/green labels swapped over
    25 frames at T/2; 35 % missed detections; 1.5 false positives per keyframe; red and blue
    cube given one label ("cube": look-alikes). Detector and SAM 2 are *simulated*
    (focal_prep/masks/synthetic.py documents how: noisy boxes, misses; propagation drifts by
    0, 0.2 or 0.5 px/frame and a track invisible for more than 5 frames latches onto the
    nearest other object). Compared: first-frame-only prompting (the public Grounded-SAM-2
    demos) vs keyframe re-detection every 10 frames + association, scored with the functions
    of ``focal-prep eval masks``.
(2) Tiny random-weight GroundingDINO + SAM 2 video on CPU, 640x480 random frames, 3 entities:
    frames/s and peak RSS (sampled every 20 ms while tracking, each run in its own process) of
    the windowed path (one SAM 2 session per keyframe window) for a 300-frame episode, and for a
    shorter episode (``--baseline-frames``) windowed vs one session over the whole episode
    prompted on frame 0 (the baseline; it is too slow on a shared CPU for 300 frames).

    PYTHONPATH=. python benchmarks/grounded_masks.py [--frames 300] [--skip-models]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from focal_prep.atomic import load_npz  # noqa: E402
from focal_prep.masks.synthetic import SimulatedDetector, SimulatedPropagator, detector_scenarios, occlude  # noqa: E402
from focal_prep.eval.masks import episode_mask_metrics, identity_metrics, iou_per_frame, summarize_masks  # noqa: E402
from focal_prep.masks.tracking import AssociationParams, QAParams, episode_track_qa, keyframes_for, track_episode  # noqa: E402

PHRASES = ["red cube", "green cube", "blue cube"]
ENTITIES = ["red_cube", "green_cube", "blue_cube"]
DRIFTS = (0.0, 0.2, 0.5)
MODES = {"first-frame": None, "keyframes+association": 10}


def scenarios(t: int) -> dict[str, dict]:
    """Detector failure modes, each on top of the 12-frame occlusion of the green cube at T/3."""
    return detector_scenarios(t)


def run_case(truth: list[np.ndarray], ep: int, mode: str, drift: float, det_kwargs: dict):
    t = truth[0].shape[0]
    ks = [0] if MODES[mode] is None else keyframes_for(t, MODES[mode])
    det = SimulatedDetector(truth, PHRASES, seed=ep, **det_kwargs)
    params = AssociationParams() if MODES[mode] is not None else AssociationParams(clear_jumps=False)  # the baseline: propagation alone
    return track_episode(t, truth[0].shape[1:], PHRASES, ks, det, SimulatedPropagator(truth, seed=ep, drift_px_per_frame=drift), params)


def synthetic_benchmark(drift_px_per_frame: float = 0.2, only: str | None = None) -> dict:
    """Per mode: ``eval masks`` figures (focal_prep.eval.masks, the functions the command uses)
    over every scenario, episode and view, plus per scenario."""
    meta = json.loads((ROOT / "demo/robosuite/sidecar/meta.json").read_text())
    out: dict = {}
    for mode in MODES:
        per, series, by_scen, visible, correct = {}, {}, {}, 0, 0.0
        for ep in map(int, meta["episodes"]):
            z = load_npz(ROOT / f"demo/robosuite/sidecar/episode_{ep:06d}.npz")
            for view in meta["views"]:
                seg = z[f"seg|{view}"]
                t = seg.shape[0]
                for scen, kw in scenarios(t).items():
                    if only and scen != only:
                        continue
                    truth = [seg == i + 1 for i in range(3)]
                    occlude(truth, 1, t // 3, 12)
                    res = run_case(truth, ep, mode, drift_px_per_frame, kw)
                    qa = episode_track_qa(res, ENTITIES, QAParams())
                    pred = {(view, e): res.masks[i] for i, e in enumerate(ENTITIES)}
                    ref = {(view, e): truth[i] for i, e in enumerate(ENTITIES)}
                    flags = {(view, e): qa[e]["flags"] for e in ENTITIES}
                    key = (scen, ep, view)
                    per[key] = episode_mask_metrics(pred, ref, [view], ENTITIES, flags)
                    for k, v in pred.items():
                        iou = iou_per_frame(v, ref[k])
                        series.setdefault(f"{k[0]}/{k[1]}", []).append(iou[~np.isnan(iou)])
                    by_scen.setdefault(scen, {})[key] = per[key]
                    n_vis = sum(int(m.reshape(t, -1).any(axis=1).sum()) for m in truth)
                    visible += n_vis
                    correct += identity_metrics(res.masks, truth)["correct_identity_rate"] * n_vis
        out[mode] = {"all": summarize_masks(per, series), **{s: summarize_masks(d) for s, d in by_scen.items()}}
        out[mode]["all"]["total"]["correct_identity_rate"] = correct / visible if visible else 1.0
    return out


def _model_run(mode: str, frames: int, models_dir: Path, interval: int) -> None:
    """Child process: segment one synthetic 640x480 episode, print JSON (fps, peak RSS)."""
    import torch

    from focal_prep.config import GroundedSam2Params
    from focal_prep.masks.grounded_sam2 import GroundedSam2Source
    from focal_prep.masks.tracking import Prompt

    torch.manual_seed(0)
    src = GroundedSam2Source(GroundedSam2Params(detector=models_dir / "gdino", segmenter=models_dir / "sam2", keyframe_interval=interval,
                                                box_threshold=0.0, text_threshold=0.0, device="cpu",
                                                min_label_similarity=0.1))  # random-weight labels: match them anyway
    models = src._models()
    propagated = [0]
    real_propagate = src.propagate

    def counting_propagate(models, window, prompts, reverse):  # SAM 2 work actually done
        propagated[0] += len(window) * len(prompts)
        return real_propagate(models, window, prompts, reverse)

    src.propagate = counting_propagate
    video = np.random.default_rng(0).integers(0, 256, (frames, 480, 640, 3), dtype=np.uint8)
    rss0 = _rss_mb()
    peak = [rss0]
    done = threading.Event()

    def sample():  # the current RSS every 20 ms: the peak *during* tracking
        while not done.wait(0.02):
            peak[0] = max(peak[0], _rss_mb())

    threading.Thread(target=sample, daemon=True).start()
    t0 = time.perf_counter()
    if mode == "windowed":
        src.track_view(models, video, PHRASES)
    else:  # baseline: one session for the whole episode, prompted on frame 0 only
        dets = src.detect(models, video[0], PHRASES)[:3]
        src.propagate(models, video, {i: Prompt(box=d.box) for i, d in enumerate(dets)}, False)
    dt = time.perf_counter() - t0
    done.set()
    peak[0] = max(peak[0], _rss_mb())
    print(json.dumps({"mode": mode, "frames": frames, "seconds": dt, "fps": frames / dt, "peak_rss_mb": peak[0], "rss_before_mb": rss0,
                      "ru_maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                      "object_frames_propagated": propagated[0]}))


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def model_benchmark(frames: int, interval: int, baseline_frames: int) -> list[dict]:
    sys.path.insert(0, str(ROOT / "tests"))
    from tiny_segment_models import save_tiny_grounding_dino, save_tiny_sam2_video

    out = []
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        save_tiny_grounding_dino(d / "gdino")
        save_tiny_sam2_video(d / "sam2")
        for mode, n in (("windowed", frames), ("windowed", baseline_frames), ("one-session", baseline_frames)):
            r = subprocess.run([sys.executable, __file__, "--child", mode, "--frames", str(n), "--models", str(d), "--interval", str(interval)],
                               capture_output=True, text=True, check=True)
            out.append(json.loads(r.stdout.strip().splitlines()[-1]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--interval", type=int, default=15)
    ap.add_argument("--baseline-frames", type=int, default=60, help="episode length for the windowed vs one-session comparison")
    ap.add_argument("--skip-models", action="store_true")
    ap.add_argument("--child")
    ap.add_argument("--models", type=Path)
    a = ap.parse_args()
    if a.child:
        return _model_run(a.child, a.frames, a.models, a.interval)
    print("(1) simulated detections on the robosuite demo's true masks (4 episodes x 2 views x 4 scenarios, green cube hidden 12 frames at T/3);")
    print("    scored as `focal-prep eval masks` scores (focal_prep/eval/masks.py)")
    for drift in DRIFTS:
        syn = synthetic_benchmark(drift)
        print(f"  propagation drift {drift} px/frame")
        for scen in ["all", *scenarios(100)]:
            for name, r in syn.items():
                t, q = r[scen]["total"], r[scen]["qa_flags"]
                print(f"    {scen:18s} {name:22s} id_switches={t['id_switches']:3d} wrong_identity_frames={t['wrong_identity_frames']:4d} "
                      f"mean_iou={t['mean_iou']:.3f}" + (f" correct_identity_rate={t['correct_identity_rate']:.3f} QA precision={q['precision'] or 0:.2f} "
                                                        f"recall={q['recall'] or 0:.2f}" if scen == "all" else ""))
        b, k = syn["first-frame"]["all"]["total"], syn["keyframes+association"]["all"]["total"]
        print(f"    identity switches keyframes/first-frame: {k['id_switches']}/{b['id_switches']}; mean IoU ratio {k['mean_iou'] / max(b['mean_iou'], 1e-9):.2f}x")
    if a.skip_models:
        return
    print(f"(2) tiny GroundingDINO + SAM 2 video, CPU, 640x480, 3 entities, keyframe_interval={a.interval}")
    runs = model_benchmark(a.frames, a.interval, a.baseline_frames)
    for r in runs:
        print(f"  {r['mode']:12s} {r['frames']:4d} frames: {r['fps']:.2f} frames/s ({r['seconds']:.1f} s), peak RSS while tracking {r['peak_rss_mb']:.0f} MB "
              f"(+{r['peak_rss_mb'] - r['rss_before_mb']:.0f} MB over models + decoded video {r['rss_before_mb']:.0f} MB), "
              f"{r['object_frames_propagated']} object-frames through SAM 2")
    _, w, o = runs
    grow = lambda r: r["peak_rss_mb"] - r["rss_before_mb"]  # noqa: E731
    print(f"  at {a.baseline_frames} frames: RSS growth one-session/windowed {grow(o) / max(grow(w), 1e-9):.2f}x, fps windowed/one-session {w['fps'] / o['fps']:.2f}x")


if __name__ == "__main__":
    main()
