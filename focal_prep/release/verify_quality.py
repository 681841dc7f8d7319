"""``verify``'s checks of a release's quality columns and camera calibration (layout @3).

Re-derived, a row group at a time: every episode's headline quality columns from its ``qc``
JSON (an edited number shows), its flags and measurement versions against the manifest, the
``idle`` column of rows.parquet against the idle ranges the JSON records, ``camera_extrinsics``
(rigid 4x4 transforms, the static cameras' pose on every row, null exactly where the episode
has no calibration), and the manifest's counts (flags, idle rows, success, calibrated episodes).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from .layout import EPISODES, ROWS

ROW_QUALITY = ["idle", "camera_extrinsics"]


def check_quality(rep: Any, root: Path, man: dict[str, Any]) -> None:
    from .writer import QUALITY_COLUMNS, quality_record

    quality, cameras = man.get("quality"), man.get("cameras")
    if not rep.add("quality: manifest sections", quality is not None and cameras is not None, "" if quality is not None and cameras is not None else "the manifest has no `quality` / `cameras` section"):
        return
    pf_e, pf_r = pq.ParquetFile(root / EPISODES), pq.ParquetFile(root / ROWS)
    missing = [c for c in QUALITY_COLUMNS if c not in pf_e.schema_arrow.names] + [c for c in ROW_QUALITY if c not in pf_r.schema_arrow.names]
    if not rep.add("quality: columns", not missing, f"missing {missing}" if missing else ""):
        return
    V = len(cameras["views"])
    problems: list[str] = []
    expect: dict[int, dict[str, Any]] = {}  # episode -> what its rows must show
    counts = {"episodes": 0, "flagged_episodes": 0, "flags": {}, "idle_rows": 0, "success": {"true": 0, "false": 0, "unknown": 0}}
    calibrated = 0
    versions = quality["measurements"]
    for g in range(pf_e.num_row_groups):
        t = pf_e.read_row_group(g, columns=["episode_index", "length", "excluded", *QUALITY_COLUMNS])
        for row in t.to_pylist():
            ep = int(row["episode_index"])
            if row["qc"] is None:
                if row["excluded"] is None:
                    problems.append(f"episode {ep}: no qc measurements, and it is not excluded")
                expect[ep] = {"length": row["length"], "idle": [], "views": None}
                continue
            try:
                q = json.loads(row["qc"])
            except ValueError as e:
                problems.append(f"episode {ep}: qc is not JSON ({e})")
                continue
            rec = quality_record(q)
            diff = [k for k in QUALITY_COLUMNS if not _same(rec[k], row[k])]
            if diff:
                problems.append(f"episode {ep}: columns {diff} disagree with its qc JSON")
            got = {k: v.get("version") for k, v in q["measurements"].items() if isinstance(v, dict)}
            wrong = sorted(k for k in versions if got.get(k, versions[k]) != versions[k])
            if wrong:
                problems.append(f"episode {ep}: measurement versions {[(k, got[k]) for k in wrong]} differ from the manifest's {[(k, versions[k]) for k in wrong]}")
            counts["episodes"] += 1
            counts["flagged_episodes"] += bool(q["flags"])
            for f in q["flags"]:
                counts["flags"][f] = counts["flags"].get(f, 0) + 1
            v = (q["measurements"].get("success") or {}).get("value")
            counts["success"]["unknown" if v is None else str(bool(v)).lower()] += 1
            idle = q["measurements"]["idle"]
            counts["idle_rows"] += int(idle.get("frames") or 0)
            cal = q["measurements"].get("calibration")
            calibrated += bool(cal)
            expect[ep] = {"length": row["length"], "idle": idle.get("ranges") or [], "views": cal["views"] if cal else None}
    counts["flags"] = dict(sorted(counts["flags"].items()))
    rep.add(f"{EPISODES}: quality columns re-derived from qc", not problems, "; ".join(problems[:5]))
    want = {k: quality.get(k) for k in counts}
    rep.add("quality: manifest counts", want == counts and cameras["calibrated_episodes"] == calibrated,
            "" if want == counts and cameras["calibrated_episodes"] == calibrated else f"{EPISODES} gives {counts}, {calibrated} calibrated; manifest {want}, {cameras['calibrated_episodes']}")

    idle_bad: list[str] = []
    cam_bad: list[str] = []
    for g in range(pf_r.num_row_groups):
        t = pf_r.read_row_group(g, columns=["episode_index", "frame_index", *ROW_QUALITY])
        eps, frames = t["episode_index"].to_numpy(), t["frame_index"].to_numpy()
        idle = t["idle"].to_numpy(zero_copy_only=False).astype(bool)
        ext = t["camera_extrinsics"].combine_chunks()
        valid = ext.is_valid().to_numpy(zero_copy_only=False)
        lens = ext.value_lengths().fill_null(0).to_numpy(zero_copy_only=False)
        for ep in np.unique(eps):
            sel = np.nonzero(eps == ep)[0]
            e = expect.get(int(ep))
            if e is None:
                idle_bad.append(f"episode {int(ep)}: rows without an episode")
                continue
            mask = np.zeros(max(int(e["length"]), int(frames[sel].max()) + 1), bool)
            for a, b in e["idle"]:
                mask[a:b] = True
            if not np.array_equal(idle[sel], mask[frames[sel]]):
                k = sel[np.argmax(idle[sel] != mask[frames[sel]])]
                idle_bad.append(f"episode {int(ep)} frame {int(frames[k])}: idle is {bool(idle[k])}, its qc idle ranges say {not idle[k]}")
            if e["views"] is None:
                if valid[sel].any():
                    cam_bad.append(f"episode {int(ep)}: camera_extrinsics on rows of an episode without a calibration")
                continue
            if not valid[sel].all() or not (lens[sel] == 16 * V).all():
                cam_bad.append(f"episode {int(ep)}: camera_extrinsics must hold {16 * V} values ({V} views) on every row")
                continue
            flat = ext.values.to_numpy(zero_copy_only=False)
            offs = ext.offsets.to_numpy()
            W = np.stack([flat[offs[i]:offs[i + 1]] for i in sel]).astype(np.float64).reshape(len(sel), V, 4, 4)
            for vi, view in enumerate(cameras["views"]):
                block = W[:, vi]
                info = e["views"].get(view)
                if info is None:
                    if not np.isnan(block).all():
                        cam_bad.append(f"episode {int(ep)}: view {view} has no calibration but its extrinsics are set")
                    continue
                finite = np.isfinite(block).all(axis=(1, 2))
                if not finite.any():
                    if info.get("world_from_camera") is not None or info.get("moving"):
                        cam_bad.append(f"episode {int(ep)}: view {view}: extrinsics missing")
                    continue
                R = block[finite, :3, :3]
                ortho = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2)) < 1e-4
                last = np.abs(block[finite, 3] - [0, 0, 0, 1]).max(axis=1) < 1e-6
                if not (ortho & last & (np.linalg.det(R) > 0)).all() or not finite.all():
                    bad = np.nonzero(~finite)[0] if not finite.all() else np.nonzero(~(ortho & last))[0]
                    cam_bad.append(f"episode {int(ep)} frame {int(frames[sel][bad[0]])}: view {view}: not a rigid transform")
                static = info.get("world_from_camera")
                if static is not None and not np.allclose(block, np.asarray(static, np.float64), atol=1e-5):
                    cam_bad.append(f"episode {int(ep)}: view {view} is static but its extrinsics change over the rows")
                if not np.allclose(np.asarray(info["K"], np.float64)[2], [0, 0, 1]):
                    cam_bad.append(f"episode {int(ep)}: view {view}: K is not a pinhole matrix")
    rep.add(f"{ROWS}: idle = the qc idle ranges", not idle_bad, "; ".join(idle_bad[:5]))
    rep.add(f"{ROWS}: camera extrinsics", not cam_bad, "; ".join(cam_bad[:5]))


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        return a is not None and b is not None and (a == b or abs(a - b) <= 1e-9 * max(1.0, abs(a)))
    return a == b
