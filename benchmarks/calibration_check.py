"""Is the robosuite demo's camera calibration right? The qc stage calibrates both views from the
shipped raw/demo.hdf5 + MJCF (manifests/demo/robosuite_sim_events.yaml); this projects the end
effector (robosuite's grip site) with the stored K and per-frame extrinsics and looks at the
gripper's mask rendered by MuJoCo (``focal_prep.qc.calibration_check``). A second, independent
check: each cube's box projected with the calibration against the shipped sidecar masks (which
robosuite rendered when the demo was made), on frames where the cube is unoccluded by the
others and inside the image.

    MUJOCO_GL=osmesa PYTHONPATH=. python benchmarks/calibration_check.py
"""

from __future__ import annotations

import itertools
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from focal_prep.config import load_run_config  # noqa: E402
from focal_prep.engine import build_plan, run_plan  # noqa: E402

CONFIG = ROOT / "manifests/demo/robosuite_sim_events.yaml"
CUBES = {"red_cube": "cubeA_main", "green_cube": "cubeB_main", "blue_cube": "cubeC_main"}


def box_silhouette(model, data, K, pose, body: str, shape: tuple[int, int]) -> np.ndarray:
    """The box geom of ``body`` projected with the calibration: the filled convex hull of its 8
    projected corners (the exact silhouette of a box seen in front of the camera), 8x supersampled."""
    import cv2
    import mujoco

    from focal_prep.qc.cameras import project

    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
    g = next(j for j in range(model.ngeom) if model.geom_bodyid[j] == bid and model.geom_type[j] == mujoco.mjtGeom.mjGEOM_BOX)
    corners = [data.geom_xpos[g] + data.geom_xmat[g].reshape(3, 3) @ (np.array(s) * model.geom_size[g]) for s in itertools.product([-1, 1], repeat=3)]
    uv, _ = project(K, pose, np.array(corners))
    H, W = shape
    big = np.zeros((H * 8, W * 8), np.uint8)
    cv2.fillConvexPoly(big, np.round((cv2.convexHull(uv.astype(np.float32)) + 0.5) * 8).astype(np.int32), 1)
    return cv2.resize(big, (W, H), interpolation=cv2.INTER_AREA) > 0


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


def main() -> None:
    import mujoco

    from focal_prep.masks.replay import compile_model, remap_assets, resolve_search_folder
    from focal_prep.masks.replay_readers import open_reader
    from focal_prep.qc.calibration_check import check_unit, render_gripper_masks
    from focal_prep.stages.qc import resolve_calibration

    with tempfile.TemporaryDirectory() as out:
        cfg = load_run_config(CONFIG).model_copy(update={"output_root": Path(out)})
        plan = build_plan(cfg, stage="qc")
        assert run_plan(plan, progress=False).ok
        cal = resolve_calibration(cfg, list(dict.fromkeys([*cfg.views.geometry, cfg.views.motion])))
        reader = open_reader(cal["format"], cal["path"])
        folders = [resolve_search_folder(e, cfg.source_path.parent) for e in cal["asset_paths"]]
        sidecar = cfg.path(cfg.stages.masks.sidecar)
        entities = json.loads((sidecar / "meta.json").read_text())["entities"]
        totals: dict[str, list[int]] = {}
        ious: dict[str, list[float]] = {}
        print(f"end effector (robosuite grip site) projected with the qc stage's calibration into the gripper's MuJoCo mask ({CONFIG.name})")
        print(f"  {'episode':>7} {'view':12s} {'frames':>6} {'in silhouette':>13} {'in mask':>7} {'mean px to mask':>15} {'max px':>6}")
        for u in plan.units["qc"]:
            d = plan.store.unit_dir("qc", u.unit, u.fingerprint)
            q = json.loads((d / "qc.json").read_text())["measurements"]["calibration"]
            with np.load(d / "frames.npz") as z:
                K, poses, ee = z["K"], z["world_from_camera"], z["end_effector"]
            raw = reader.read(q["raw"])
            model = compile_model(remap_assets(raw.model_xml, folders, file=raw.file, episode=u.episode), file=raw.file, episode=u.episode)
            states = raw.states[: len(ee)]
            sizes = {v: (q["views"][v]["height"], q["views"][v]["width"]) for v in cal["views"]}
            for v, r in check_unit(cfg, d, u.episode).items():
                t = totals.setdefault(v, [0, 0, 0])
                t[0] += r["frames"]
                t[1] += r["in_silhouette"]
                t[2] += r["in_mask"]
                print(f"  {u.episode:>7} {v:12s} {r['frames']:>6} {r['in_silhouette_fraction']:>13.1%} {r['in_mask_fraction']:>7.1%} {r['mean_px_to_mask']:>15.2f} {r['max_px_to_mask']:>6.2f}")
            # the cubes: projected boxes against MuJoCo's render of each cube alone, and against the
            # shipped sidecar (robosuite's renders at record time) where nothing occludes the cube
            seg = np.load(sidecar / f"episode_{u.episode:06d}.npz")
            data = mujoco.MjData(model)
            xml = remap_assets(raw.model_xml, folders, file=raw.file, episode=u.episode)
            alone = {e: render_gripper_masks(mujoco.MjModel.from_xml_string(xml), states, cal["cameras"], sizes, cal["orientations"], prefixes=(b.replace("_main", "_"),), alone=True)
                     for e, b in CUBES.items()}
            for t_ in range(len(states)):
                s = states[t_]
                data.qpos[:], data.qvel[:] = s[1 : 1 + model.nq], s[1 + model.nq :]
                mujoco.mj_forward(model, data)
                for i, v in enumerate(cal["views"]):
                    lab = seg[f"seg|{v}"][t_][::-1]  # the sidecar stores renders bottom-up (flipud)
                    for e, body in CUBES.items():
                        a = alone[e][v][t_]
                        if a.sum() < 30 or a[0].any() or a[-1].any() or a[:, 0].any() or a[:, -1].any():
                            continue  # small, or cut by the image border
                        proj = box_silhouette(model, data, K[i], poses[t_, i], body, a.shape)
                        ious.setdefault((v, "render"), []).append(iou(proj, a))
                        side = lab == entities.index(e) + 1
                        if iou(side, a) >= 0.95:  # unoccluded in the shipped render too
                            ious.setdefault((v, "sidecar"), []).append(iou(proj, side))
        print("  total:")
        for v, (n, sil, msk) in totals.items():
            print(f"  {'all':>7} {v:12s} {n:>6} {sil / n:>13.1%} {msk / n:>7.1%}")
        print("cube boxes projected with the calibration (fully inside the image) vs MuJoCo's render of the cube alone, and vs the shipped sidecar where it is unoccluded there:")
        for (v, ref), xs in sorted(ious.items()):
            x = np.array(xs)
            print(f"  {v:12s} vs {ref:8s} {len(x):>5} cube-frames: IoU mean {x.mean():.3f}, median {np.median(x):.3f}, min {x.min():.3f}, >= 0.9 in {np.mean(x >= 0.9):.1%}")


if __name__ == "__main__":
    main()
