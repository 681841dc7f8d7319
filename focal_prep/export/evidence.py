"""What ``focal-prep export lerobot`` adds of a release's evidence (issue 29): the subset a
load-time filter selects (``--where``), and the quality and calibration metadata.

- ``--where EXPR`` (``focal_prep.release.predicate``): LeRobot episodes are whole videos, so the
  export keeps every episode with at least one selected frame (LeRobot's own
  ``dataset_tools.delete_episodes`` writes the others out and renumbers the episodes); when the
  filter selects frames (``not idle``), the feature ``focal_prep.selected`` says which frames
  of the kept episodes it selected, and ``focal_prep.source_episode_index`` the episode each
  frame came from. The release is unchanged.
- per frame (extras): ``focal_prep.idle`` and, per calibrated view, ``focal_prep.world_from_camera.<view>``
  (16 float32, row-major 4x4 in the convention of ``focal_prep.qc.cameras``);
- per episode, in ``meta/episodes/``: ``focal_prep/camera_calibration`` (intrinsics of every
  view, distortion, static extrinsics: canonical JSON) and ``focal_prep/qc_flags``.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError

PREFIX = "focal_prep."
SELECTED, SOURCE_EPISODE, IDLE = f"{PREFIX}selected", f"{PREFIX}source_episode_index", f"{PREFIX}idle"
EXTRINSICS = f"{PREFIX}world_from_camera."
EPISODE_CALIBRATION, EPISODE_FLAGS = "focal_prep/camera_calibration", "focal_prep/qc_flags"


@dataclass
class Subset:
    """The episodes a filter keeps. ``old_of_new``: exported episode -> source episode."""

    where: str | None
    dataset: Path  # the folder to copy: the source, or the subset LeRobot wrote
    old_of_new: dict[int, int]
    selected_rows: set[int] = field(default_factory=set)  # release rows the filter selected
    per_frame: bool = False  # some kept episode has frames the filter left out
    staging: Path | None = None

    def remap(self, positions: dict[int, dict[int, int]]) -> dict[int, dict[int, int]]:
        return {new: positions[old] for new, old in self.old_of_new.items()}

    def cleanup(self) -> None:
        if self.staging is not None:
            shutil.rmtree(self.staging, ignore_errors=True)


def select_subset(release: Path, dataset: Path, out: Path, where: str | None, all_episodes: list[int], repo_id: str = "local/dataset") -> Subset:
    """The subset of ``dataset`` the filter keeps (written next to ``out`` when it drops episodes)."""
    identity = {e: e for e in all_episodes}
    if where is None:
        return Subset(None, dataset, identity)
    from ..release import ReleaseReader

    r = ReleaseReader(release, scopes=(), where=where)
    sel = r.selection
    eps = r.table["episode_index"].to_numpy()
    kept = sorted(int(e) for e in np.unique(eps[sel]))
    if not kept:
        raise ConfigError(f"--where {where!r} selects no row of {release}: nothing to export")
    per_frame = bool(len(sel) != int(np.isin(eps, kept).sum()))
    if len(kept) == len(all_episodes):
        return Subset(where, dataset, identity, set(sel.tolist()), per_frame)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.dataset_tools import delete_episodes
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from ..atomic import make_tmp_dir

    staging = make_tmp_dir(out.parent, f"{out.name}-subset")
    drop = [e for e in all_episodes if e not in set(kept)]
    try:
        from ..third_party_output import third_party_output

        with third_party_output(staging / "delete_episodes.log"):  # lerobot's progress bars and the encoder's logs
            src = LeRobotDataset(repo_id, root=dataset)
            delete_episodes(src, drop, output_dir=staging / "dataset", repo_id=src.repo_id)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return Subset(where, staging / "dataset", {new: old for new, old in enumerate(kept)}, set(sel.tolist()), per_frame, staging)


def add_frame_features(data_files: list[Path], release: Path, positions: dict[int, dict[int, int]], subset: Subset, extras: bool) -> dict[str, dict]:
    """Append this module's per-frame columns to each data file of the copy; returns the
    features to add to meta/info.json."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets.io_utils import write_table_one_row_group_per_episode

    from ..release import ReleaseReader

    reader = ReleaseReader(release, scopes=())
    names = reader.table.column_names
    views = (reader.manifest.get("cameras") or {}).get("views") or []
    has_ext = extras and "camera_extrinsics" in names and (reader.manifest.get("cameras") or {}).get("calibrated_episodes", 0) > 0
    idle = np.asarray(reader.table["idle"].to_numpy(zero_copy_only=False), bool) if extras and "idle" in names else None
    ext = reader.table["camera_extrinsics"] if has_ext else None
    features: dict[str, dict] = {}
    for path in data_files:
        t = pq.read_table(path)
        eps, frames = t["episode_index"].to_pylist(), t["frame_index"].to_pylist()
        pos = [positions[int(e)][int(f)] for e, f in zip(eps, frames)]
        if subset.where is not None:
            t = t.append_column(SOURCE_EPISODE, pa.array([subset.old_of_new[int(e)] for e in eps], pa.int64()))
            features[SOURCE_EPISODE] = {"dtype": "int64", "shape": (1,), "names": None}
            if subset.per_frame:
                t = t.append_column(SELECTED, pa.array([p in subset.selected_rows for p in pos], pa.bool_()))
                features[SELECTED] = {"dtype": "bool", "shape": (1,), "names": None}
        if idle is not None:
            t = t.append_column(IDLE, pa.array(idle[pos], pa.bool_()))
            features[IDLE] = {"dtype": "bool", "shape": (1,), "names": None}
        if ext is not None:
            rows = ext.take(pa.array(pos, pa.int64())).to_pylist()
            for vi, v in enumerate(views):
                vals = [(r[16 * vi : 16 * vi + 16] if r is not None else [float("nan")] * 16) for r in rows]
                t = t.append_column(EXTRINSICS + v, pa.array(vals, pa.list_(pa.float32(), 16)))
                features[EXTRINSICS + v] = {"dtype": "float32", "shape": (16,), "names": [f"m{i}{j}" for i in range(4) for j in range(4)]}
        tmp = path.with_suffix(".parquet.tmp")
        write_table_one_row_group_per_episode(t, tmp)
        os.replace(tmp, path)
    return features


def add_episode_metadata(root: Path, release: Path, subset: Subset) -> list[str]:
    """Per exported episode, its calibration and qc flags as columns of meta/episodes/*.parquet."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from ..release import ReleaseReader

    eps_t = ReleaseReader(release, scopes=()).episodes
    if "camera_calibration" not in eps_t.column_names:
        return []
    by_ep = {int(e): (c, f) for e, c, f in zip(eps_t["episode_index"].to_pylist(), eps_t["camera_calibration"].to_pylist(), eps_t["qc_flags"].to_pylist())}
    for path in sorted((root / "meta" / "episodes").rglob("*.parquet")):
        t = pq.read_table(path)
        old = [subset.old_of_new[int(e)] for e in t["episode_index"].to_pylist()]
        t = t.append_column(EPISODE_CALIBRATION, pa.array([by_ep[o][0] for o in old], pa.string()))
        t = t.append_column(EPISODE_FLAGS, pa.array([by_ep[o][1] for o in old], pa.list_(pa.string())))
        tmp = path.with_suffix(".parquet.tmp")
        pq.write_table(t, tmp)
        os.replace(tmp, path)
    return [EPISODE_CALIBRATION, EPISODE_FLAGS]


def calibration_of(episode_row: dict[str, Any]) -> dict[str, Any] | None:
    """An exported episode's calibration (``ds.meta.episodes[i]``), decoded."""
    v = episode_row.get(EPISODE_CALIBRATION)
    return json.loads(v) if v else None
