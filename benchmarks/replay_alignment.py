"""The replay alignment check against photometric changes, shifts and wrong episodes (issue 25).

On the shipped robosuite demo (AV1, 128 px; live recording, `kinematics: previous-substep`):
every episode's stored agent-view frames, unchanged and through a brightness change, a gamma
curve and a darkening, are compared with the re-rendered states of the right episode, of the
right episode shifted by one frame, and of the other episode of the same task (a wrong
pairing), through the same functions the replay source uses (``sample_frames``,
``frame_alignment`` on the sampled frames at shifts -2..2, without shadows). Printed per case:
the old colour score (mean |diff| at the offset, refused above 12) and the new structure
distance, sharpness, best shift and verdict (defaults: max_distance 0.25, min_sharpness 0.5).

    MUJOCO_GL=osmesa python benchmarks/replay_alignment.py
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from focal_prep.config import load_run_config  # noqa: E402
from focal_prep.masks.replay import StateRenderer  # noqa: E402
from focal_prep.masks.replay import ReplaySource  # noqa: E402
from focal_prep.masks.replay_match import frame_alignment, sample_frames  # noqa: E402
from focal_prep.masks.sim import ORIENTATIONS  # noqa: E402
from focal_prep.sources import open_source  # noqa: E402

CONFIG = ROOT / "manifests/demo/robosuite_replay.yaml"
PHOTOMETRIC = {
    "unchanged": lambda f: f,
    "brighter x1.3 +26": lambda f: np.clip(f * 1.3 + 0.1, 0, 1),
    "darker x0.6": lambda f: f * 0.6,
    "gamma 1.8": lambda f: f ** 1.8,
    "gamma 0.6": lambda f: f ** 0.6,
}


def renders(rs: ReplaySource, key: str, hw) -> tuple[dict[int, np.ndarray], np.ndarray]:
    """Every state's agent-view render, and per state how much the state moves (as the source samples)."""
    raw = rs.reader().read(key)
    model = rs.model_for(raw, 0)
    r = StateRenderer(model, np.zeros(model.ngeom + 1, np.uint8), {"v": hw}, rs.params.geom_groups, rs.params.kinematics)
    out = {}
    for s in range(len(raw.states)):
        r.set_state(raw.states[s])
        out[s] = ORIENTATIONS[rs.params.orientation](r.rgb(rs.params.cameras["image"], hw, shadows=False)[None])[0]
    r.close()
    q = raw.states[:, 1:]
    motion = np.array([np.abs(q[min(len(q) - 1, t + 1)] - q[max(0, t - 1)]).sum() for t in range(len(q))])
    return out, motion


def main() -> None:
    cfg = load_run_config(CONFIG)
    p = cfg.stages.masks
    ds = open_source(cfg.path(cfg.dataset.root))
    eps = ds.episodes()
    rs = ReplaySource(p, cfg)
    hw = (eps[0].cameras["image"].height, eps[0].cameras["image"].width)
    got = {ep.episode_index: renders(rs, f"demo_{ep.episode_index}", hw) for ep in eps}
    rend = {k: v[0] for k, v in got.items()}
    other = {0: 2, 2: 0, 1: 3, 3: 1}  # the other episode of the same task
    a = p.alignment
    print(f"{'episode':>7} {'frames':24s} {'states':22s} {'mean|diff|':>10} {'old':>7} {'distance':>9} {'sharp':>6} {'best':>4} {'new':>7}")
    for ep in eps:
        stored_all = ds.frames(ep, "image")
        T = ep.length
        for name, f in PHOTOMETRIC.items():
            stored_t = np.round(255 * f(stored_all.astype(np.float32) / 255)).astype(np.uint8)
            for what, r, shift in (("right", rend[ep.episode_index], 0), ("shifted by +1", rend[ep.episode_index], 1),
                                   ("wrong episode (same task)", rend[other[ep.episode_index]], 0)):
                if name != "unchanged" and what != "right" and name != "gamma 1.8":
                    continue
                states = {s - shift: img for s, img in r.items() if 0 <= s - shift}  # state t shown as if it were t - shift
                n = min(T, max(states) + 1)
                motion = got[ep.episode_index if what != "wrong episode (same task)" else other[ep.episode_index]][1]
                frames = sample_frames(n, motion[:n], a.frames)
                rep = frame_alignment(states, {t: stored_t[t] for t in frames}, 0, a.max_offset)
                d = rep.as_dict()
                refused = (rep.offset != 0 or d["distance"] > a.max_distance or (rep.sharpness is not None and rep.moving_frames >= 3 and rep.sharpness < a.min_sharpness))
                old = "refuse" if d["mean_abs_diff"] > 12 else "accept"
                print(f"{ep.episode_index:7d} {name:24s} {what:22s} {d['mean_abs_diff']:10.2f} {old:>7} {d['distance']:9.4f} {d['sharpness'] if d['sharpness'] is not None else float('nan'):6.2f} {rep.offset:4d} {'refuse' if refused else 'accept':>7}")


if __name__ == "__main__":
    main()
