"""``focal-prep export lerobot``: a copy of a LeRobot v3.0 dataset with each frame's subtask in
LeRobot 0.6's ``language_persistent`` column.

LeRobot defines the column in ``lerobot.datasets.language``: a list of persistent rows
``{role, content, style, timestamp, camera, tool_calls}`` that is the same on every frame of an
episode; a row of style ``subtask`` becomes active at its ``timestamp`` and stays active until
the next one (``lerobot.datasets.language_render.active_at(t, style="subtask")``, the default
``${subtask}`` binding of its training recipes). So an episode gets one ``subtask`` row per
subtask boundary of the release, stamped with the exact source timestamp of the boundary frame.

The rows go through LeRobot's own pipeline pieces rather than a re-implementation: they are
staged per episode (``EpisodeStaging``), checked by ``StagingValidator``, and written by
``LanguageColumnsWriter`` (which also adds an empty ``language_events`` column, as LeRobot
does); ``meta/info.json`` gets ``language_feature_info()``. The legacy ``subtask_index``
column of a source, if any, is kept (``drop_existing_subtask_index=False``): this is a copy.

Optional extra per-frame features (``extras=True``): the subtask-scope validity of both
targets and the release fingerprint, so a trainer can mask its auxiliary losses and check it
pairs the dataset with the right release.

The source dataset is never modified: everything is written into a temporary folder beside
``out`` and renamed into place at the end.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic import commit_dir, make_tmp_dir
from ..errors import ConfigError, DataError

EXTRA_PREFIX = "focal_prep."
# extra feature name -> rows.parquet column it copies
EXTRA_VALIDITY = {
    f"{EXTRA_PREFIX}geometry_valid": "geometry_valid_subtask",
    f"{EXTRA_PREFIX}motion_valid": "motion_valid_subtask",
}
EXTRA_FINGERPRINT = f"{EXTRA_PREFIX}release_fingerprint"


def subtask_rows(frame_timestamps, subtask_index, subtask_text) -> list[dict[str, Any]]:
    """Persistent ``subtask`` rows of one episode: one per frame where ``subtask_index``
    changes (frame 0 included), stamped with that frame's source timestamp. An episode with
    no subtask (index -1, an excluded episode) gets no row. ``subtask_text`` is a sequence
    or a pyarrow array; only the boundary frames' texts become Python objects."""
    idx = np.asarray(subtask_index, dtype=np.int64).reshape(-1)
    if not idx.size:
        return []
    change = np.concatenate([[True], idx[1:] != idx[:-1]]) & (idx >= 0)
    at = np.nonzero(change)[0]
    if hasattr(subtask_text, "take"):  # Arrow: take the boundary rows only
        import pyarrow as pa

        texts = subtask_text.take(pa.array(at, pa.int64())).to_pylist()
    else:
        texts = [subtask_text[int(j)] for j in at]
    return [{"role": "assistant", "content": text, "style": "subtask", "timestamp": float(frame_timestamps[int(j)]), "camera": None, "tool_calls": None}
            for j, text in zip(at, texts)]


class ReleaseRows:
    """Where each episode's rows are in a release that verifies (rows in (episode, frame)
    order, one per frame: row = episode start + frame), from episodes.parquet; and the
    release's subtask columns, episode by episode, read row group by row group."""

    def __init__(self, release: Path) -> None:
        import pyarrow.parquet as pq

        from ..release.layout import EPISODES, ROWS

        self.rows_path = release / ROWS
        eps = pq.read_table(release / EPISODES, columns=["episode_index", "length"])
        self.episode = eps["episode_index"].to_numpy().astype(np.int64)
        self.length = eps["length"].to_numpy().astype(np.int64)
        self.start = np.cumsum(self.length) - self.length

    def positions(self, episodes: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """Release row of each (episode, frame); -1 where the release has none."""
        e, f = np.asarray(episodes, np.int64), np.asarray(frames, np.int64)
        k = np.clip(np.searchsorted(self.episode, e), 0, max(len(self.episode) - 1, 0))
        known = (self.episode[k] == e) & (f >= 0) & (f < self.length[k]) if len(self.episode) else np.zeros(len(e), bool)
        return np.where(known, self.start[k] + f, -1)

    def by_episode(self):
        """(episode, subtask_index [T] NumPy, subtask_text [T] Arrow) per episode, in order."""
        import pyarrow.parquet as pq

        pf = pq.ParquetFile(self.rows_path)
        for g in range(pf.num_row_groups):
            t = pf.read_row_group(g, columns=["episode_index", "subtask_index", "subtask_text"])
            ep = t["episode_index"].to_numpy()
            sub = t["subtask_index"].to_numpy()
            text = t["subtask_text"].combine_chunks()
            cut = np.concatenate([[0], np.nonzero(np.diff(ep))[0] + 1, [len(ep)]])
            for a, b in zip(cut[:-1], cut[1:]):
                if b > a:
                    yield int(ep[a]), sub[a:b], text.slice(int(a), int(b - a))

    def column(self, name: str) -> np.ndarray:
        import pyarrow.parquet as pq

        return pq.read_table(self.rows_path, columns=[name])[name].to_numpy()


def _check_release_verifies(release: Path) -> None:
    """A changed or corrupt release would be copied into the exported dataset in silence:
    export only what `focal-prep verify` passes."""
    from ..release.verify import verify_release

    rep = verify_release(release)
    if not rep.ok:
        bad = rep.failures()
        detail = "; ".join(f"{c.name}: {c.detail}" for c in bad[:3]) + (f" (and {len(bad) - 3} more)" if len(bad) > 3 else "")
        raise DataError(f"the release does not verify, so it is not exported ({detail}); run `focal-prep verify {release}`", file=str(release))


def _stage_subtasks(records: list, rows: ReleaseRows, staging_dir: Path, staging_cls) -> int:
    """Stage each dataset episode's subtask rows, walking the release's row groups in episode
    order beside LeRobot's episode records. Returns the number of subtask rows."""
    by_ep = {int(r.episode_index): r for r in records}
    done: set[int] = set()
    n_rows = 0
    for ep, sub, text in rows.by_episode():
        rec = by_ep.get(ep)
        if rec is None:  # an episode of the release that the dataset copy does not hold
            continue
        frames = np.asarray(rec.frame_indices, np.int64)
        bad = (frames < 0) | (frames >= len(sub))
        if len(frames) != len(sub) or bad.any() or len(np.unique(frames)) != len(frames):
            first = int(frames[np.argmax(bad)]) if bad.any() else None
            raise DataError(f"the release has {len(sub)} rows for this episode, the dataset {len(frames)} frames"
                            + (f" (first frame without a row: {first})" if first is not None else ""), file=str(rec.data_path), episode=ep)
        import pyarrow as pa

        staged = subtask_rows(rec.frame_timestamps, sub[frames], text.take(pa.array(frames)))
        staging_cls(staging_dir, ep).write("plan", staged)
        n_rows += len(staged)
        done.add(ep)
    missing = sorted(set(by_ep) - done)
    if missing:
        raise DataError("the release has no rows for this episode of the dataset", file=str(by_ep[missing[0]].data_path), episode=missing[0])
    return n_rows


def _check_inputs(release: Path, dataset: Path, out: Path, manifest: dict) -> None:
    from ..hashing import sha256_file

    info_path = dataset / "meta" / "info.json"
    if not info_path.exists():
        raise DataError("not a LeRobot dataset: meta/info.json is missing", file=str(info_path))
    info = json.loads(info_path.read_text())
    if info.get("codebase_version") != "v3.0":
        raise DataError(f"export needs a LeRobot v3.0 dataset (LeRobot 0.6 reads no other); this one is {info.get('codebase_version')!r}",
                        file=str(info_path), field="codebase_version")
    src = manifest.get("source", {})
    want = src.get("info_json_sha256")
    if want is not None and sha256_file(info_path) != want:
        raise DataError(f"this dataset is not the release's source (meta/info.json SHA-256 differs from the release's {want[:12]}; "
                        f"release made from {src.get('repo_id')!r})", file=str(info_path))
    if out.exists():
        raise ConfigError(f"{out}: already exists; export writes a new folder and never overwrites one")
    if out.resolve() == dataset.resolve() or dataset.resolve() in out.resolve().parents:
        raise ConfigError(f"{out}: the export must not be inside the source dataset {dataset}")


def _add_extra_columns(data_files: list[Path], rows: ReleaseRows, fingerprint: str) -> None:
    """Append the extra per-frame columns to each data file of the copy (one row group per
    episode, as LeRobot writes them): the release's validity gathered by position with NumPy,
    appended as Arrow arrays (no Python object per row)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets.io_utils import write_table_one_row_group_per_episode

    cols = {name: rows.column(col).astype(bool) for name, col in EXTRA_VALIDITY.items()}
    for path in data_files:
        t = pq.read_table(path)
        pos = rows.positions(t["episode_index"].to_numpy(), t["frame_index"].to_numpy())
        if (pos < 0).any():
            j = int(np.argmax(pos < 0))
            raise DataError("the release has no row for this frame of the dataset", file=str(path),
                            episode=int(t["episode_index"][j].as_py()), frame=int(t["frame_index"][j].as_py()))
        for name, col in cols.items():
            t = t.append_column(name, pa.array(col[pos], type=pa.bool_()))
        t = t.append_column(EXTRA_FINGERPRINT, pa.repeat(pa.scalar(fingerprint, pa.string()), t.num_rows))
        tmp = path.with_suffix(".parquet.tmp")
        write_table_one_row_group_per_episode(t, tmp)
        os.replace(tmp, path)


def export_lerobot(release: str | Path, dataset: str | Path, out: str | Path, extras: bool = True) -> dict[str, Any]:
    """Write ``out``: a copy of ``dataset`` with subtask rows (and the extras). Returns a summary."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    try:
        from lerobot.annotations.steerable_pipeline.reader import iter_episodes
        from lerobot.annotations.steerable_pipeline.staging import EpisodeStaging
        from lerobot.annotations.steerable_pipeline.validator import StagingValidator
        from lerobot.annotations.steerable_pipeline.writer import LanguageColumnsWriter
        from lerobot.datasets.io_utils import load_info, write_info
        from lerobot.datasets.language import LANGUAGE_PERSISTENT, language_feature_info
    except ImportError as e:
        raise ConfigError(f"export lerobot needs lerobot 0.6 with its language columns ({e}); pip install 'lerobot>=0.6'") from None

    release, dataset, out = Path(release), Path(dataset), Path(out)
    _check_release_verifies(release)
    manifest = json.loads((release / "manifest.json").read_text())
    _check_inputs(release, dataset, out, manifest)
    rows = ReleaseRows(release)
    fingerprint = manifest["release_fingerprint"]

    tmp = make_tmp_dir(out.parent, out.name)
    try:
        shutil.copytree(dataset, tmp, dirs_exist_ok=True)
        for p in [tmp, *tmp.rglob("*")]:  # a read-only source stays read-only; the copy must be writable
            os.chmod(p, 0o755 if p.is_dir() else 0o644)
        records = list(iter_episodes(tmp))
        with tempfile.TemporaryDirectory(prefix=".staging-", dir=out.parent) as staging:
            staging_dir = Path(staging)
            n_rows = _stage_subtasks(records, rows, staging_dir, EpisodeStaging)
            report = StagingValidator().validate(records, staging_dir)
            if not report.ok:
                raise DataError("LeRobot's StagingValidator rejected the subtask rows: " + "; ".join(report.errors), file=str(release))
            if extras:
                _add_extra_columns(sorted({r.data_path for r in records}), rows, fingerprint)
            LanguageColumnsWriter(drop_existing_subtask_index=False).write_all(records, staging_dir, tmp)
        info = load_info(tmp)
        features = {**info.features, **language_feature_info()}
        if extras:
            features |= {name: {"dtype": "bool", "shape": (1,), "names": None} for name in EXTRA_VALIDITY}
            features[EXTRA_FINGERPRINT] = {"dtype": "string", "shape": (1,), "names": None}
        info.features = features
        write_info(info, tmp)
        commit_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {"path": str(out), "episodes": len(records), "subtask_rows": n_rows, "column": LANGUAGE_PERSISTENT,
            "extras": sorted([*EXTRA_VALIDITY, EXTRA_FINGERPRINT]) if extras else [], "release_fingerprint": fingerprint,
            "validator": report.summary()}
