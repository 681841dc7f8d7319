"""Replay with ``episode_map: actions`` at 100 and 400 episodes (issue 28): planning time and
the per-unit cost of finding an episode's raw demo, against main's per-unit path.

Data (made here, in a temporary folder): a LeRobot v2.0 dataset of N episodes (8 frames, 8 px
images, unique float32 actions) and a robomimic HDF5 of the same N demos in another order
(the blocks scene of ``focal_prep.demo.replay_scenes`` as model_file). Each size runs in a
fresh process, so no cache of one size helps the other.

- plan: ``build_plan(config, stage="masks")``: the dataset index, the masks stage's plan-time
  check (one pairing of the whole dataset, one scene parsed and compiled) and every unit's
  fingerprint (the matched raw demo and its content digest).
- unit lookup: what each masks unit does to find its raw demo, with a new source per unit as
  the stage makes one: ``ReplaySource.pairing`` (cached per process and file versions), and
  main's path at acf3c41 (every unit read and hashed every raw demo's actions:
  ``{k: reader.actions(k)}`` + ``match_one``), measured in the same process.

Linear planning keeps plan time per episode flat from 100 to 400; main's unit lookup grows
with N per unit (N^2 per run), the new one stays flat.

    python benchmarks/replay_planning.py            # sizes 100 400
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def make(root: Path, n: int) -> Path:
    import h5py
    import mujoco
    import numpy as np
    import yaml

    from focal_prep.demo.replay_scenes import scene_xml
    from tests.lerobot_layouts import write_layout

    rng = np.random.default_rng(n)
    T = 8
    task = "put the red block on the plate"
    eps = [{"task": task, "image": rng.integers(0, 255, (T, 8, 8, 3), dtype=np.uint8), "wrist_image": rng.integers(0, 255, (T, 8, 8, 3), dtype=np.uint8),
            "state": rng.normal(size=(T, 8)).astype(np.float32), "actions": rng.normal(size=(T, 7)).astype(np.float32)} for _ in range(n)]
    write_layout(root / "dataset", "v2.0", eps)
    xml = scene_xml("blocks", 8)
    model = mujoco.MjModel.from_xml_string(xml)
    width = 1 + model.nq + model.nv
    order = rng.permutation(n)
    with h5py.File(root / "raw.hdf5", "w") as f:
        for i, j in enumerate(order):
            g = f.create_group(f"data/demo_{i}")
            s = np.zeros((T, width))
            s[:, 1 + 3 : 1 + 3 + 21 : 7] = 0.8  # objects' z; states are otherwise arbitrary
            g.create_dataset("states", data=s)
            g.create_dataset("actions", data=eps[j]["actions"])
            g.attrs["model_file"] = xml
    (root / "tasks.yaml").write_text(yaml.safe_dump({"tasks": [{"task": task, "entities": ["plate_1", "red_block_1"], "subtasks": [{"description": task, "entities": ["red_block_1"]}]}]}))
    cfg = {"dataset": {"root": "dataset", "format": "v2.0"}, "tasks": "tasks.yaml", "views": {"geometry": ["image"], "motion": "image"},
           "horizon": 2, "clip_frames": 2, "output_root": "out",
           "stages": {"annotate": {"annotator": "gripper-events", "state_key": "state", "gripper_dims": [-1]},
                      "masks": {"source": "replay", "format": "robomimic-hdf5", "path": "raw.hdf5", "cameras": {"image": "agentview"},
                                "episode_map": "actions"},
                      "geometry": {"teacher": {"kind": "patch-stats-reference"}}, "motion": {"teacher": {"kind": "dis-flow-reference"}}}}
    (root / "run.yaml").write_text(yaml.safe_dump(cfg))
    return root / "run.yaml"


def child(n: int) -> None:
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from focal_prep.config import load_run_config
    from focal_prep.engine import build_plan
    from focal_prep.masks.replay import ReplaySource
    from focal_prep.masks.replay_match import match_one
    from focal_prep.sources import source_for

    root = Path(tempfile.mkdtemp())
    cfg = load_run_config(make(root, n))
    src = source_for(cfg)
    src.episodes()  # warm the filesystem (both sizes alike)
    t0, c0 = time.perf_counter(), time.process_time()
    plan = build_plan(cfg, stage="masks")
    plan_s, plan_cpu = time.perf_counter() - t0, time.process_time() - c0
    units = plan.units["masks"]
    assert len(units) == n and all(u.inputs["extra"]["pairing"]["how"] == "exact" for u in units)
    eps = src.episodes()
    sample = eps[:: max(1, n // 50)]  # 50 units of each size
    t0 = time.process_time()
    for ep in sample:
        rs = ReplaySource(cfg.stages.masks, cfg)  # a new source per unit, as MasksStage.run makes one
        assert rs.pairing(ep, src).raw is not None
    new_s = (time.process_time() - t0) / len(sample)
    t0 = time.process_time()
    for ep in sample:  # main at acf3c41: per unit, every raw demo's actions read and hashed again
        rs = ReplaySource(cfg.stages.masks, cfg)
        reader = rs.reader()
        raw = {k: reader.actions(k) for k in reader.keys()}
        assert match_one(ep.episode_index, src.column(ep, "actions"), raw, 1e-4).raw is not None
    old_s = (time.process_time() - t0) / len(sample)
    print(json.dumps({"n": n, "plan_s": plan_s, "plan_cpu_s": plan_cpu, "unit_lookup_s": new_s, "unit_lookup_main_s": old_s}))


def main() -> None:
    sizes = [int(a) for a in sys.argv[1:]] or [100, 400]
    rows = []
    for n in sizes:
        out = subprocess.run([sys.executable, __file__, "--child", str(n)], capture_output=True, text=True, check=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print("CPU seconds (process time; wall time in brackets: it moves with the machine's load)")
    print(f"{'episodes':>8} {'plan s':>14} {'plan ms/ep':>10} {'unit lookup ms':>15} {'main: unit lookup ms':>21} {'main: per run s':>16}")
    for r in rows:
        n = r["n"]
        print(f"{n:8d} {r['plan_cpu_s']:6.2f} [{r['plan_s']:5.1f}] {1000 * r['plan_cpu_s'] / n:10.2f} {1000 * r['unit_lookup_s']:15.2f} "
              f"{1000 * r['unit_lookup_main_s']:21.2f} {r['unit_lookup_main_s'] * n:16.1f}")
    if len(rows) >= 2:
        a, b = rows[0], rows[-1]
        print(f"{b['n']}/{a['n']} episodes = {b['n'] / a['n']:.1f}x: plan CPU {b['plan_cpu_s'] / a['plan_cpu_s']:.2f}x, unit lookup {b['unit_lookup_s'] / a['unit_lookup_s']:.2f}x "
              f"(main's unit lookup {b['unit_lookup_main_s'] / a['unit_lookup_main_s']:.2f}x)")


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--child":
        child(int(sys.argv[2]))
    else:
        main()
