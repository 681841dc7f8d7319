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

from ..atomic import commit_dir, make_tmp_dir
from ..errors import ConfigError, DataError

EXTRA_PREFIX = "focal_prep."
# extra feature name -> rows.parquet column it copies
EXTRA_VALIDITY = {
    f"{EXTRA_PREFIX}geometry_valid": "geometry_valid_subtask",
    f"{EXTRA_PREFIX}motion_valid": "motion_valid_subtask",
}
EXTRA_FINGERPRINT = f"{EXTRA_PREFIX}release_fingerprint"


def subtask_rows(frame_timestamps: list[float], subtask_index: list[int], subtask_text: list[str]) -> list[dict[str, Any]]:
    """Persistent ``subtask`` rows of one episode: one per frame where ``subtask_index``
    changes (frame 0 included), stamped with that frame's source timestamp. An episode with
    no subtask (index -1, an excluded episode) gets no row."""
    rows: list[dict[str, Any]] = []
    prev = None
    for ts, idx, text in zip(frame_timestamps, subtask_index, subtask_text):
        if idx != prev and idx >= 0:
            rows.append({"role": "assistant", "content": text, "style": "subtask", "timestamp": float(ts), "camera": None, "tool_calls": None})
        prev = idx
    return rows


def _release_by_episode(reader) -> dict[int, dict[int, int]]:
    """episode -> frame -> release row position."""
    out: dict[int, dict[int, int]] = {}
    for i, (e, f) in enumerate(zip(reader.column("episode_index"), reader.column("frame_index"))):
        out.setdefault(int(e), {})[int(f)] = i
    return out


def _check_release_verifies(release: Path) -> None:
    """A changed or corrupt release would be copied into the exported dataset in silence:
    export only what `focal-prep verify` passes."""
    from ..release.verify import verify_release

    rep = verify_release(release)
    if not rep.ok:
        bad = rep.failures()
        detail = "; ".join(f"{c.name}: {c.detail}" for c in bad[:3]) + (f" (and {len(bad) - 3} more)" if len(bad) > 3 else "")
        raise DataError(f"the release does not verify, so it is not exported ({detail}); run `focal-prep verify {release}`", file=str(release))


def _check_inputs(release: Path, dataset: Path, out: Path, reader) -> None:
    from ..hashing import sha256_file

    info_path = dataset / "meta" / "info.json"
    if not info_path.exists():
        raise DataError("not a LeRobot dataset: meta/info.json is missing", file=str(info_path))
    info = json.loads(info_path.read_text())
    if info.get("codebase_version") != "v3.0":
        raise DataError(f"export needs a LeRobot v3.0 dataset (LeRobot 0.6 reads no other); this one is {info.get('codebase_version')!r}",
                        file=str(info_path), field="codebase_version")
    src = reader.manifest.get("source", {})
    want = src.get("info_json_sha256")
    if want is not None and sha256_file(info_path) != want:
        raise DataError(f"this dataset is not the release's source (meta/info.json SHA-256 differs from the release's {want[:12]}; "
                        f"release made from {src.get('repo_id')!r})", file=str(info_path))
    if out.exists():
        raise ConfigError(f"{out}: already exists; export writes a new folder and never overwrites one")
    if out.resolve() == dataset.resolve() or dataset.resolve() in out.resolve().parents:
        raise ConfigError(f"{out}: the export must not be inside the source dataset {dataset}")


def _add_extra_columns(data_files: list[Path], reader, positions: dict[int, dict[int, int]], fingerprint: str) -> None:
    """Append the extra per-frame columns to each data file of the copy (one row group per
    episode, as LeRobot writes them)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets.io_utils import write_table_one_row_group_per_episode

    cols = {name: reader.column(col) for name, col in EXTRA_VALIDITY.items()}
    for path in data_files:
        t = pq.read_table(path)
        eps, frames = t["episode_index"].to_pylist(), t["frame_index"].to_pylist()
        pos = [positions[int(e)][int(f)] for e, f in zip(eps, frames)]
        for name, col in cols.items():
            t = t.append_column(name, pa.array([bool(col[i]) for i in pos], type=pa.bool_()))
        t = t.append_column(EXTRA_FINGERPRINT, pa.array([fingerprint] * t.num_rows, type=pa.string()))
        tmp = path.with_suffix(".parquet.tmp")
        write_table_one_row_group_per_episode(t, tmp)
        os.replace(tmp, path)


def export_lerobot(release: str | Path, dataset: str | Path, out: str | Path, extras: bool = True, where: str | None = None) -> dict[str, Any]:
    """Write ``out``: a copy of ``dataset`` with subtask rows (and the extras). Returns a summary.
    ``where``: only the episodes a load-time filter selects frames of (``export/evidence.py``)."""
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

    from ..release import ReleaseReader

    release, dataset, out = Path(release), Path(dataset), Path(out)
    _check_release_verifies(release)
    reader = ReleaseReader(release, scopes=())
    _check_inputs(release, dataset, out, reader)
    positions = _release_by_episode(reader)
    sub_idx, sub_text = reader.column("subtask_index").tolist(), reader.column("subtask_text").to_pylist()  # NumPy, Arrow
    fingerprint = reader.manifest["release_fingerprint"]

    from .evidence import add_episode_metadata, add_frame_features, select_subset

    subset = select_subset(release, dataset, out, where, sorted(positions), repo_id=reader.manifest["source"]["repo_id"])
    positions = subset.remap(positions)  # exported episode -> its source episode's release rows
    tmp = make_tmp_dir(out.parent, out.name)
    try:
        shutil.copytree(subset.dataset, tmp, dirs_exist_ok=True)
        for p in [tmp, *tmp.rglob("*")]:  # a read-only source stays read-only; the copy must be writable
            os.chmod(p, 0o755 if p.is_dir() else 0o644)
        records = list(iter_episodes(tmp))
        with tempfile.TemporaryDirectory(prefix=".staging-", dir=out.parent) as staging:
            staging_dir = Path(staging)
            n_rows = 0
            for rec in records:
                ep = rec.episode_index
                frames = positions.get(ep)
                if frames is None:
                    raise DataError("the release has no rows for this episode of the dataset", file=str(rec.data_path), episode=ep)
                missing = [f for f in rec.frame_indices if f not in frames]
                if missing or len(frames) != len(rec.frame_indices):
                    raise DataError(f"the release has {len(frames)} rows for this episode, the dataset {len(rec.frame_indices)} frames"
                                    + (f" (first frame without a row: {missing[0]})" if missing else ""), file=str(rec.data_path), episode=ep)
                pos = [frames[f] for f in rec.frame_indices]
                rows = subtask_rows(list(rec.frame_timestamps), [sub_idx[i] for i in pos], [sub_text[i] for i in pos])
                EpisodeStaging(staging_dir, ep).write("plan", rows)
                n_rows += len(rows)
            report = StagingValidator().validate(records, staging_dir)
            if not report.ok:
                raise DataError("LeRobot's StagingValidator rejected the subtask rows: " + "; ".join(report.errors), file=str(release))
            if extras:
                _add_extra_columns(sorted({r.data_path for r in records}), reader, positions, fingerprint)
            evidence_features = add_frame_features(sorted({r.data_path for r in records}), release, positions, subset, extras)
            LanguageColumnsWriter(drop_existing_subtask_index=False).write_all(records, staging_dir, tmp)
        info = load_info(tmp)
        features = {**info.features, **language_feature_info()}
        if extras:
            features |= {name: {"dtype": "bool", "shape": (1,), "names": None} for name in EXTRA_VALIDITY}
            features[EXTRA_FINGERPRINT] = {"dtype": "string", "shape": (1,), "names": None}
        info.features = features | evidence_features
        write_info(info, tmp)
        episode_columns = add_episode_metadata(tmp, release, subset) if extras else []
        commit_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        subset.cleanup()
    return {"path": str(out), "episodes": len(records), "subtask_rows": n_rows, "column": LANGUAGE_PERSISTENT,
            "extras": sorted([*EXTRA_VALIDITY, EXTRA_FINGERPRINT, *evidence_features]) if extras else sorted(evidence_features), "release_fingerprint": fingerprint,
            "validator": report.summary(), "where": where, "source_episodes": [subset.old_of_new[r.episode_index] for r in records],
            "episode_metadata": episode_columns}
