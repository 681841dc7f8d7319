"""Planning at scale (issue 11): plan time and peak RSS for 1k, 10k and 100k episodes.

Metadata only: the episode index is synthetic (``EpisodeInfo`` objects, as a source would list
them) and nothing is decoded; the run config has a manual annotation file with an entry per
episode, the sim-free mask source, the reference teachers and a release, so every stage is
planned (8 stages, N units each plus the dataset units). Each size runs in a fresh process so
that its peak RSS is its own. A second plan of the same size (everything still uncached)
shows the per-episode cost; a linear planner keeps time/episode flat across sizes.

Then the runner dispatches the whole plan to an executor that finishes every unit at once
without computing it (``InstantExecutor``): the scheduler's own cost per unit (dependency
bookkeeping, resolving the fingerprints of units whose upstream ran, one claim file taken and
released per episode, the record lookup), which must also stay flat per unit.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def child(n: int) -> None:
    import yaml

    from focal_prep.config import load_run_config
    from focal_prep.engine import build_plan, run_plan
    from focal_prep.sources import CameraInfo, EpisodeInfo

    InstantExecutor = _instant_executor()

    tmp = Path(tempfile.mkdtemp())
    (tmp / "dataset/meta").mkdir(parents=True)
    feats = {k: {"dtype": "video", "shape": [256, 256, 3], "names": ["height", "width", "channel"]} for k in ("image", "wrist_image")}
    (tmp / "dataset/meta/info.json").write_text(json.dumps({"codebase_version": "v2.1", "fps": 10, "features": feats}))
    tasks = [{"task": f"task {i}", "entities": ["bowl", "plate"], "subtasks": [{"description": "pick up the bowl", "entities": ["bowl"]},
                                                                               {"description": "place the bowl on the plate", "entities": ["bowl", "plate"]}]} for i in range(40)]
    (tmp / "tasks.yaml").write_text(yaml.safe_dump({"tasks": tasks}))
    gt = {"format": "focal-prep/manual-annotations@1",
          "episodes": {str(e): [{"start": 0, "description": "pick up the bowl"}, {"start": 50 + e % 40, "description": "place the bowl on the plate"}] for e in range(n)}}
    (tmp / "gt.json").write_text(json.dumps(gt))
    cfg = {"dataset": {"root": "dataset"}, "tasks": "tasks.yaml", "views": {"geometry": ["image", "wrist_image"], "motion": "image"},
           "output_root": "out", "stages": {"annotate": {"annotator": "manual", "path": "gt.json"},
                                            "release": {"name": "bench", "version": "1"}}}
    (tmp / "run.yaml").write_text(yaml.safe_dump(cfg))
    cams = {k: CameraInfo(k, 256, 256, "video") for k in ("image", "wrist_image")}
    eps = [EpisodeInfo(e, 160, 10.0, f"task {e % 40}", e * 160, cams, f"{e:064x}", f"data/episode_{e:06d}.parquet",
                       {k: (f"videos/{k}/episode_{e:06d}.mp4", 0.0, 16.0) for k in cams}) for e in range(n)]
    config = load_run_config(tmp / "run.yaml")
    t0 = time.perf_counter()
    plan = build_plan(config, all_episodes=eps)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    build_plan(config, all_episodes=eps)
    second = time.perf_counter() - t0
    units = sum(len(v) for v in plan.units.values())
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t0 = time.perf_counter()
    report = run_plan(plan, InstantExecutor(), progress=False)
    dispatch = time.perf_counter() - t0
    assert report.ok and len(report.results) == units, report.describe()[:2000]
    rss_run = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"episodes": n, "units": units, "first_s": first, "second_s": second, "peak_rss_mb": rss,
                      "dispatch_s": dispatch, "peak_rss_run_mb": rss_run}))


def _instant_executor():
    from focal_prep.engine.executors import Executor, UnitResult

    class InstantExecutor(Executor):
        """Every unit finishes at once, computing nothing (the runner's own cost)."""

        def __init__(self) -> None:
            self.queue = []

        def free_slots(self, spec) -> int:
            return 64 - len(self.queue)

        def submit(self, task) -> None:
            self.queue.append(task)

        def busy(self) -> bool:
            return bool(self.queue)

        def poll(self, timeout: float):
            done, self.queue = self.queue, []
            return [UnitResult(t.spec.name, t.unit, t.context.episode.episode_index if t.context.episode else None, "ok",
                               digests={"files": {}, "excluded": None, "params": "", "summary": "", "fingerprint": t.fingerprint}) for t in done]

    return InstantExecutor


def main() -> None:
    sizes = [int(x) for x in sys.argv[1:]] or [1000, 10000, 100000]
    print(f"{'episodes':>9} {'units':>8} {'plan s':>8} {'again s':>8} {'us/episode':>11} {'peak RSS MB':>12} {'dispatch s':>11} {'us/unit':>8} {'RSS w/ run':>11}")
    for n in sizes:
        out = subprocess.run([sys.executable, __file__, "--child", str(n)], capture_output=True, text=True, env={**os.environ, "HF_HUB_OFFLINE": "1"})
        if out.returncode:
            print(out.stderr[-2000:])
            raise SystemExit(1)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        print(f"{r['episodes']:>9} {r['units']:>8} {r['first_s']:>8.2f} {r['second_s']:>8.2f} {r['second_s'] / n * 1e6:>11.1f} {r['peak_rss_mb']:>12.0f} {r['dispatch_s']:>11.2f} {r['dispatch_s'] / r['units'] * 1e6:>8.1f} {r['peak_rss_run_mb']:>11.0f}")


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--child":
        child(int(sys.argv[2]))
    else:
        main()
