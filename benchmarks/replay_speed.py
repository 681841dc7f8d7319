"""Replay mask source: frames/s per camera at 128 and 256 px, and agreement with the shipped sidecar.

Part 1 (speed): states of the shipped demo's raw/demo.hdf5 (episode 0) replayed with
focal-prep's StateRenderer (mujoco.Renderer: set state, mj_forward, segmentation render,
uint8 entity LUT), per camera and size; baseline in the same run: robosuite's own offscreen
path on the same model (``MjSim.render(segmentation=True)`` with its per-geom id remap, then the
same LUT), as robosuite computes ``camera_segmentations="element"``.

Part 2 (``--agreement``): every frame of every shipped episode through the ``replay`` source
(manifests/demo/robosuite_replay.yaml) against the shipped sidecar masks, per view, and the
alignment check's numbers for the aligned states and for states shifted by one frame.

    MUJOCO_GL=osmesa python benchmarks/replay_speed.py [--frames 20] [--agreement]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from focal_prep.config import load_run_config  # noqa: E402
from focal_prep.errors import DataError  # noqa: E402
from focal_prep.masks import make_mask_source  # noqa: E402
from focal_prep.masks.replay import StateRenderer, remap_assets  # noqa: E402
from focal_prep.sources import open_source  # noqa: E402

CONFIG = ROOT / "manifests/demo/robosuite_replay.yaml"
CAMERAS = ["agentview", "robot0_eye_in_hand"]


def speed(frames: int) -> None:
    cfg = load_run_config(CONFIG)
    src = make_mask_source(cfg.stages.masks, cfg)
    raw = src.reader().read(src.reader().keys()[0])
    model, lut = src.model_for(raw, 0)
    states = raw.states[:frames]
    try:
        from robosuite.utils.binding_utils import MjRenderContextOffscreen, MjSim
    except ImportError:
        MjSim = None
    print(f"replay speed, {len(states)} states of {raw.key}, one camera at a time (frames/s; higher is better)")
    base = None
    if MjSim is not None:
        base = MjSim.from_xml_string(remap_assets(raw.model_xml, src.folders, file=raw.file, episode=0))
        base.model._model.site_size[:] = 1e-8  # as robosuite does when it renders segmentation
        MjRenderContextOffscreen(base, device_id=-1).vopt.geomgroup[0] = 0  # registers itself; collision geoms hidden

    def time_ours(r, cam: str, size: int, seg: bool) -> float:
        draw = r.labels if seg else r.rgb
        r.set_state(states[0]); draw(cam, (size, size))  # warm up (mujoco.Renderer makes its context current)
        t0 = time.perf_counter()
        for s in states:
            r.set_state(s)
            draw(cam, (size, size))
        return len(states) / (time.perf_counter() - t0)

    def time_robosuite(cam: str, size: int) -> float:
        base._render_context_offscreen.gl_ctx.make_current()  # robosuite's render does not
        base.render(camera_name=cam, width=size, height=size, segmentation=True)  # warm up
        t0 = time.perf_counter()
        for s in states:
            base.set_state_from_flattened(s)
            base.forward()
            seg = base.render(camera_name=cam, width=size, height=size, segmentation=True)
            lut[seg[..., 1].astype(np.int64) + 1]
        return len(states) / (time.perf_counter() - t0)

    # interleaved (ours, robosuite, ours) so that a change of machine load hits both
    ours: dict[tuple[str, int], tuple[float, float]] = {}
    base_fps: dict[tuple[str, int], float] = {}
    for size in (128, 256):
        r = StateRenderer(model, lut, {"v": (size, size)}, [1, 2], "previous-substep")
        for cam in CAMERAS:
            a = time_ours(r, cam, size, True)
            if base is not None:
                base_fps[(cam, size)] = time_robosuite(cam, size)
            b = time_ours(r, cam, size, True)
            ours[(cam, size)] = ((a + b) / 2, time_ours(r, cam, size, False))
        r.close()
    print(f"{'camera':20s} {'px':>4s} {'seg fps':>8s} {'rgb fps':>8s} {'robosuite seg fps':>18s} {'ratio':>6s}")
    for (cam, size), (seg_fps, rgb_fps) in ours.items():
        b = base_fps.get((cam, size), float("nan"))
        print(f"{cam:20s} {size:>4d} {seg_fps:8.1f} {rgb_fps:8.1f} {b:18.1f} {seg_fps / b:6.2f}")


def agreement() -> None:
    import h5py

    cfg = load_run_config(CONFIG)
    ds = open_source(cfg.path(cfg.dataset.root))
    eps = ds.episodes()
    sidecar = ROOT / "demo/robosuite/sidecar"
    src = make_mask_source(cfg.stages.masks, cfg)
    entities = list(cfg.stages.masks.entities)
    views = list(cfg.stages.masks.cameras)
    agree = {v: [0, 0] for v in views}
    t0 = time.perf_counter()
    for ep in eps:
        m = src.episode_masks(ds, ep, views, entities)
        side = np.load(sidecar / f"episode_{ep.episode_index:06d}.npz")
        for v in views:
            lab = np.zeros((ep.length, *m.shapes[v]), np.uint8)
            for i, e in enumerate(entities):
                lab[m.get(v, e)] = i + 1
            ref = side[f"seg|{v}"][:, ::-1]  # the sidecar stores as rendered (flipud)
            agree[v][0] += int((lab == ref).sum())
            agree[v][1] += lab.size
        a = src.reports[ep.episode_index]["alignment"]
        print(f"episode {ep.episode_index} ({ep.length} frames) aligned: best offset {a['best_offset']}, structure distance by offset "
              f"{a['distance_by_offset']}, sharpness {a['sharpness']}, mean |diff| {a['mean_abs_diff']}, PSNR mean {a['psnr_mean_db']} dB, "
              f"kinematics {a['kinematics']}")
    dt = time.perf_counter() - t0
    n = sum(e.length for e in eps)
    for v, (ok, tot) in agree.items():
        print(f"view {v}: {ok}/{tot} pixels agree with the shipped sidecar ({100 * ok / tot:.4f} %), {tot - ok} differ")
    print(f"{n} frames x {len(views)} views + alignment RGB in {dt:.1f} s")
    # shifted by one frame: state t is the recorded state t-1 (the first repeated)
    with tempfile.TemporaryDirectory() as td:
        shifted = Path(td) / "shifted.hdf5"
        shutil.copy(cfg.path(cfg.stages.masks.path), shifted)
        with h5py.File(shifted, "r+") as f:
            for k in f["data"]:
                s = f["data"][k]["states"][()]
                f["data"][k]["states"][...] = np.concatenate([s[:1], s[:-1]])
        params = cfg.stages.masks.model_copy(update={"path": shifted})
        from focal_prep.masks.replay import ReplaySource

        bad = ReplaySource(params, cfg)
        for ep in eps:
            try:
                bad.episode_masks(ds, ep, views, entities)
                print(f"episode {ep.episode_index} shifted: NOT caught")
            except DataError as e:
                print(f"episode {ep.episode_index} shifted: refused: {e.bare_message}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--agreement", action="store_true", help="also replay every shipped frame and compare with the sidecar")
    args = ap.parse_args()
    speed(args.frames)
    if args.agreement:
        agreement()


if __name__ == "__main__":
    main()
