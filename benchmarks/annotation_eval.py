"""Annotators on the robosuite demo against its scripted ground truth, in one run: `manual`
(the truth itself: a sanity check), `gripper-events` (the model-free baseline) and `sim-events`
(simulator contacts and joints), scored by `focal-prep eval annotations`' functions.

    MUJOCO_GL=osmesa PYTHONPATH=. python benchmarks/annotation_eval.py
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from focal_prep.config import load_run_config  # noqa: E402
from focal_prep.engine import build_plan, run_plan  # noqa: E402
from focal_prep.eval.commands import evaluate_annotations  # noqa: E402

CONFIGS = {"manual": "robosuite.yaml", "gripper-events": "robosuite_gripper_events.yaml", "sim-events": "robosuite_sim_events.yaml"}


def main() -> None:
    print("annotators on the robosuite demo (4 episodes, 8 boundaries) against demo/robosuite/ground_truth.json")
    print(f"  {'annotator':15s} {'mean |err|':>10} {'median':>6} {'max':>4} {'F1@1':>5} {'F1@3':>5} {'F1@5':>5} {'text acc':>8} {'annotate s (4 episodes, incl. planning)':>40}")
    rows = {}
    with tempfile.TemporaryDirectory() as out:
        for name, file in CONFIGS.items():
            cfg = load_run_config(ROOT / "manifests/demo" / file)
            cfg = cfg.model_copy(update={"output_root": Path(out)})
            assert run_plan(build_plan(cfg, stage="ingest"), progress=False).ok  # ingest (shared) outside the timing
            t0 = time.perf_counter()
            report = run_plan(build_plan(cfg, stage="annotate"), progress=False)  # plan-time checks included
            dt = time.perf_counter() - t0
            assert report.ok, report.describe()
            t = evaluate_annotations(cfg, ground_truth=ROOT / "demo/robosuite/ground_truth.json")["total"]
            rows[name] = t
            print(f"  {name:15s} {t['mean_abs_error']:10.2f} {t['median_abs_error']:6.1f} {t['max_abs_error']:4d} {t['f1@1']:5.2f} {t['f1@3']:5.2f} "
                  f"{t['f1@5']:5.2f} {t['text_accuracy']:8.3f} {dt:40.1f}")
    g, s = rows["gripper-events"], rows["sim-events"]
    print(f"  sim-events / gripper-events: mean |err| {s['mean_abs_error'] / max(g['mean_abs_error'], 1e-9):.2f}x, F1@1 {s['f1@1']:.2f} vs {g['f1@1']:.2f}")


if __name__ == "__main__":
    main()
