"""The dataset card (``README.md``) inside a release, generated from its manifest.

``dataset_card(manifest)`` is pure (the same manifest gives the same text), so the card can be
regenerated and compared at any time; ``write_card`` writes it into a release being built and
returns the manifest entry (path, bytes, SHA-256) that lists it like the other files.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

CARD = "README.md"


def _short(h: Any) -> str:
    return f"`{h[:16]}…`" if isinstance(h, str) and len(h) > 16 else f"`{h}`"


def _size(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n} B" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} GB"


def dataset_card(manifest: dict[str, Any]) -> str:
    """Markdown describing a release: what it is, counts, teachers, scopes, statistics, loading."""
    m = manifest
    src, tg, counts, st = m["source"], m["targets"], m["counts"], m["statistics"]
    excluded = m.get("excluded_episodes", {})
    scopes = tg.get("scopes", ["subtask", "task", "full"])
    name, version = m["name"], m["version"]
    rel = f"path/to/releases/{name}/{version}"
    out: list[str] = [
        f"# {name} v{version}: FOCAL-VLA distillation targets for `{src.get('repo_id')}`",
        "",
        "Per frame of the source LeRobot dataset: a **geometry** target (teacher patch features pooled over "
        "the current subtask's entities, averaged over views, "
        f"{tg['geometry']['dim']}-d), a **future-motion** target ({tg['motion']['dim']}-d, from a clip of the "
        "frame and its future), and the current **subtask text**. Written by focal-prep "
        f"{m['code'].get('focal_prep')} (git {str(m['code'].get('git_commit'))[:12]}"
        f"{', dirty' if m['code'].get('git_dirty') else ''}); schema `{m['schema_version']}`.",
        "",
        f"- release fingerprint: `{m['release_fingerprint']}`",
        f"- source: `{src.get('repo_id')}`, LeRobot {src.get('codebase_version')}, {src.get('fps'):g} fps, "
        f"meta/info.json SHA-256 {_short(src.get('info_json_sha256'))}",
        "- generated from `manifest.json` (which records the full provenance); do not edit by hand",
        "",
        "## Counts",
        "",
        f"{m['episodes']['count']:,} episodes ({len(excluded)} excluded), {counts['rows']:,} rows (one per source frame).",
        "",
        "| split | episodes | rows |",
        "| --- | ---: | ---: |",
    ]
    for split, sc in sorted(m.get("splits", {}).items()):
        out.append(f"| {split} | {sc['episodes']:,} | {sc['rows']:,} |")
    out += ["", "Valid rows (a row is valid when its mask has mass; motion also needs a complete clip):", "",
            "| branch | " + " | ".join(scopes) + " |", "| --- |" + " ---: |" * len(scopes)]
    for branch in ("geometry", "motion"):
        out.append(f"| {branch} | " + " | ".join(f"{counts[branch][s]:,}" for s in scopes) + " |")
    if excluded:
        out += ["", "Excluded episodes (all targets zero, `excluded` true in rows.parquet):", ""]
        out += [f"- episode {k}: {v}" for k, v in sorted(excluded.items(), key=lambda kv: int(kv[0]))]
    out += ["", "## Teachers", "", "| branch | model | checkpoint SHA-256 | layer | dim |", "| --- | --- | --- | --- | ---: |"]
    for branch, t in m["teachers"].items():
        out.append(f"| {branch} | {t.get('model')} | {_short(t.get('checkpoint_sha256'))} | {t.get('layer')} | {t.get('dim', tg[branch]['dim'])} |")
    ann, masks = m.get("annotator", {}), m.get("mask_source", {})
    mo = tg["motion"]
    out += [
        "",
        f"- geometry views (in teacher order; the first is the reference frame): {', '.join(f'`{v}`' for v in tg['geometry']['views'])}",
        f"- motion view `{mo['view']}`, horizon H={mo['horizon']}, K={mo['clip_frames']} future frames: {mo['clip_schedule']}",
        f"- subtask annotator: `{ann.get('kind')}`" + (f" ({ann.get('model')})" if ann.get("model") else ""),
        f"- masks: `{masks.get('kind')}`",
        f"- invalid rows: {tg.get('invalid_rows', 'exact zeros')}",
        "",
        "## Scopes",
        "",
        "Every target exists in three scopes from the same teacher pass: `subtask` (pooled over the current "
        "subtask's entities: the method), `task` (all entities of the task) and `full` (the whole image); "
        "`task` and `full` are for ablations.",
        "",
        "## Statistics",
        "",
        f"Mean and population std (float64, floored at {st.get('std_floor')}) over the valid rows of the train "
        f"split ({st.get('train_episodes', {}).get('count', 0):,} episodes, listed by `split` in `episodes.parquet`), in `stats.npz` as `<branch>|<scope>|mean` and `|std`. "
        "The loaders standardize with them unless asked for raw values.",
        "",
        "| branch | scope | train rows | usable | floored dims |",
        "| --- | --- | ---: | --- | ---: |",
    ]
    for branch, per in st.get("branches", {}).items():
        for s in scopes:
            b = per.get(s, {})
            out.append(f"| {branch} | {s} | {b.get('count', 0):,} | {'yes' if b.get('usable') else 'no'} | {len(b.get('floored_dims', []))} |")
    shards = m.get("shards", [])
    total = sum(s["bytes"] for s in shards) + m["rows"]["bytes"] + m["episodes"]["bytes"] + m["statistics_file"]["bytes"]
    out += [
        "",
        "## Files",
        "",
        "- `manifest.json`: provenance, counts, statistics and the SHA-256 of every file (its size does not grow with the dataset)",
        f"- `rows.parquet`: {m['rows']['count']:,} rows keyed by `episode_index`, `frame_index` (and the source's `index`): "
        "split, subtask index and text, entities, validity and mask mass per branch and scope",
        f"- `episodes.parquet`: {m['episodes']['count']:,} rows, one per source episode: length, global start, content fingerprint, "
        "split, task, exclusion, every per-episode stage fingerprint and the annotation's provenance",
        "- `stats.npz`: the statistics above",
        f"- `shards/`: {len(shards)} float32 `.npy` files (raw targets, row ranges in the manifest)",
        f"- total {_size(total)}; check everything with `focal-prep verify {rel}`",
        "",
        "## How to load",
        "",
        "```python",
        "from focal_prep.release import ReleaseReader",
        f'targets = ReleaseReader("{rel}", scopes=("subtask",))  # standardized; raw=True for raw values',
        "row = targets.get(episode_index, frame_index)  # geometry_subtask, motion_subtask, *_valid_subtask, subtask_text",
        "```",
        "",
        "PyTorch: `focal_prep.release.reader.torch_dataset(path)`; joined to LeRobot samples: "
        "`examples/attach_targets.py`; an openpi-style transform and NumPy batches for JAX: "
        "`examples/openpi_transform.py`, `examples/numpy_batches.py`. Without focal-prep: numpy and pyarrow "
        "read every file (docs/release-format.md). The subtasks as LeRobot language rows: "
        f"`focal-prep export lerobot {rel} --dataset SOURCE --out NEW_ROOT`.",
        "",
    ]
    return "\n".join(out)


def write_card(release_dir: Path, manifest: dict[str, Any]) -> dict[str, Any]:
    """Write ``README.md`` into a release being built; return its manifest entry."""
    from ..atomic import write_bytes_atomic
    from ..hashing import sha256_bytes

    data = dataset_card(manifest).encode()
    write_bytes_atomic(Path(release_dir) / CARD, data)
    return {"path": CARD, "bytes": len(data), "sha256": sha256_bytes(data)}
