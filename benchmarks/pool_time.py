"""pool time per frame-view (issue 28): the stage that a boundary edit or a review re-runs, on
the robosuite demo (128x128) and on a synthetic 480x640 episode, timed by calling the real
``PoolStage.run`` on cached upstream units.

    python benchmarks/pool_time.py                                   # synthetic 480x640 and 128x128 episodes
    python benchmarks/pool_time.py --output-root OUT                 # also every episode of a finished demo run in OUT
    PYTHONPATH=/other/checkout python benchmarks/pool_time.py ...    # the same with another checkout's code

A frame-view is one (frame, geometry view) plus the motion view's frame: per frame the pool
assembles 2 geometry views and 1 motion view, so frame-views = frames x 3. The synthetic
episode's teacher caches are written through the real teacher pass (``run_teacher``: atoms from
the masks, coverage-weighted sums of fixed random features), so what pool reads is what a
teacher stage writes; 6 entities (discs and boxes moving across the frame), 2 subtasks.
Times are CPU seconds of the process (best of ``--repeat``), which a loaded machine inflates
much less than wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]
if not os.environ.get("PYTHONPATH"):  # else another checkout's focal_prep, through PYTHONPATH
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

def _atom_units():
    """This checkout's tests/atom_units.py (the episode builder), whichever focal_prep is measured."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("atom_units", ROOT / "tests" / "atom_units.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


synthetic_units, time_pool = _atom_units().synthetic_units, _atom_units().time_pool


def demo_units(out_root: Path) -> list[tuple[int, int, dict[str, Path], dict]]:
    """(episode, length, unit folders, pool params) of each episode of a finished run (latest result per unit)."""
    cache = out_root / "cache"
    found = []
    for epdir in sorted((cache / "pool").iterdir()):
        dirs = {}
        for s in ("masks", "annotate", "geometry", "motion"):
            cands = [d for d in (cache / s / epdir.name).iterdir() if (d / "record.json").exists()]
            dirs[s] = max(cands, key=lambda d: (d / "record.json").stat().st_mtime)
        T = json.loads((dirs["annotate"] / "annotation.json").read_text())["length"]
        pool = max((d for d in epdir.iterdir() if (d / "record.json").exists()), key=lambda d: (d / "record.json").stat().st_mtime)
        found.append((int(epdir.name.split("_")[1]), T, dirs, json.loads((pool / "record.json").read_text())["inputs"]["params"]))
    return found


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--output-root", type=Path, help="a finished robosuite demo run (its cache is read, never written)")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    import focal_prep

    print(f"code: {Path(focal_prep.__file__).parent}")
    tmp = Path(tempfile.mkdtemp())
    print(f"{'episode':>26} {'frames':>6} {'frame-views':>11} {'pool CPU s':>10} {'ms per frame-view':>18}  (best of {a.repeat})")
    if a.output_root:
        total_t = total_fv = 0.0
        for ep, T, dirs, p in demo_units(a.output_root):
            (tmp / f"demo{ep}").mkdir(parents=True)
            s = time_pool(dirs, T, p["geometry_views"], p["motion_view"], tmp / f"demo{ep}", a.repeat)
            total_t, total_fv = total_t + s, total_fv + 3 * T
            print(f"{'robosuite demo ep ' + str(ep) + ' (128x128)':>26} {T:>6} {3 * T:>11} {s:>10.3f} {s / (3 * T) * 1e3:>18.3f}")
        print(f"{'robosuite demo, all':>26} {'':>6} {int(total_fv):>11} {total_t:>10.3f} {total_t / total_fv * 1e3:>18.3f}")
    for h, w in ((128, 128), (480, 640)):
        dirs = synthetic_units(tmp / f"syn{h}", a.frames, h, w)
        s = time_pool(dirs, a.frames, ["image", "wrist_image"], "image", tmp / f"syn{h}", a.repeat)
        print(f"{f'synthetic {h}x{w}':>26} {a.frames:>6} {3 * a.frames:>11} {s:>10.3f} {s / (3 * a.frames) * 1e3:>18.3f}")
    import shutil

    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
