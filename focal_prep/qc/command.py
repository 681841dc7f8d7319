"""``focal-prep qc RELEASE | CONFIG``: the measurements of every episode as a table, ``--json``
(one object per episode: every measurement, its version, the flags), ``--report DIR`` (the
offline HTML format of ``focal-prep eval``), ``--where`` (what a load-time filter keeps).

From a release, everything comes from episodes.parquet (and rows.parquet for ``--where``);
from a run config, from the qc stage's cache under the config's current fingerprints (run
``focal-prep run CONFIG --stage qc`` first: minutes of CPU, before any teacher runs).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from ..errors import ConfigError, DataError

COLUMNS = [("idle_fraction", "idle", ".0%"), ("longest_idle_s", "longest idle s", ".1f"), ("frozen_frames", "frozen", "d"),
           ("black_frames", "black", "d"), ("duplicated_frames", "dup", "d"), ("max_step_s", "max step s", ".3f"),
           ("jitter_s", "jitter ms", "ms"), ("state_jumps", "state jumps", "d"), ("action_jumps", "action jumps", "d"),
           ("replay_drift", "replay drift", ".2f"), ("success", "success", "b")]


def _fmt(v: Any, f: str) -> str:
    if v is None:
        return "-"
    if f == "b":
        return "yes" if v else "NO"
    if f == "ms":
        return f"{v * 1000:.1f}"
    return format(v, f)


def records_from_release(root: Path) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """One record per episode (headline columns, ``qc`` decoded), and the manifest."""
    import pyarrow.parquet as pq

    from ..release.layout import EPISODES, MANIFEST

    man = json.loads((root / MANIFEST).read_text())
    pf = pq.ParquetFile(root / EPISODES)
    if "qc" not in pf.schema_arrow.names:
        raise DataError(f"this release has no quality measurements (layout {man.get('schema_version')}: they came with focal-prep/release@3); "
                        "rebuild it with this focal-prep, or run `focal-prep qc` on its run config", file=str(root / EPISODES))
    out = []
    for g in range(pf.num_row_groups):
        for row in pf.read_row_group(g, columns=["episode_index", "length", "split", "task", "excluded", "qc", "qc_flags", *[c for c, _, _ in COLUMNS], "camera_calibration"]).to_pylist():
            row["qc"] = json.loads(row["qc"]) if row["qc"] else None
            row["camera_calibration"] = json.loads(row["camera_calibration"]) if row["camera_calibration"] else None
            out.append(row)
    return out, man


def records_from_config(config: Path, episodes: list[int] | None = None) -> list[dict[str, Any]]:
    from ..config import load_run_config
    from ..eval.commands import _current_units
    from ..release.writer import quality_record
    from ..stages.qc import QC_FILE

    cfg = load_run_config(config)
    dirs, plan = _current_units(cfg, "qc", episodes)
    info = {e.episode_index: e for e in plan.episodes}
    out = []
    for ep in sorted(info):
        if ep not in dirs:  # excluded upstream
            out.append({"episode_index": ep, "length": info[ep].length, "split": cfg.split.split_of(ep), "task": info[ep].task,
                        "excluded": "excluded upstream", "qc": None, "qc_flags": None, **{c: None for c, _, _ in COLUMNS}, "camera_calibration": None})
            continue
        q = json.loads((dirs[ep] / QC_FILE).read_text())
        rec = quality_record(q)
        out.append({"episode_index": ep, "length": info[ep].length, "split": cfg.split.split_of(ep), "task": info[ep].task, "excluded": None,
                    **{c: rec[c] for c, _, _ in COLUMNS}, "qc_flags": q["flags"], "qc": {"format": q["format"], "measurements": q["measurements"], "flags": q["flags"]},
                    "camera_calibration": q["measurements"].get("calibration")})
    return out


def describe(records: list[dict[str, Any]], title: str) -> str:
    head = ["episode", "frames", "split", *[h for _, h, _ in COLUMNS], "flags"]
    rows = []
    for r in records:
        flags = "EXCLUDED" if r["excluded"] else (", ".join(r["qc_flags"] or []) or "-")
        rows.append([str(r["episode_index"]), str(r["length"]), r["split"] or "-", *[_fmt(r[c], f) for c, _, f in COLUMNS], flags])
    widths = [max(len(h), *(len(x[i]) for x in rows)) if rows else len(h) for i, h in enumerate(head)]
    line = lambda cells: "  ".join(c.ljust(w) if i in (2, len(head) - 1) else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))  # noqa: E731
    out = [title, line(head), *[line(x) for x in rows]]
    flagged = [r for r in records if r["qc_flags"]]
    counts: dict[str, int] = {}
    for r in flagged:
        for f in r["qc_flags"]:
            counts[f] = counts.get(f, 0) + 1
    measured = [r for r in records if r["qc"] is not None]
    out.append(f"{len(measured)} episodes measured, {len(flagged)} flagged" + (": " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())) if counts else ""))
    return "\n".join(out)


def qc_command(args: argparse.Namespace) -> int:
    target = Path(args.target)
    is_release = target.is_dir() or target.name == "manifest.json"
    if is_release:
        from ..cli import read_release_manifest

        root = read_release_manifest(target)
        records, man = records_from_release(root)
        title = f"qc {root} ({man.get('name')} v{man.get('version')}; measurements {man.get('quality', {}).get('measurements')})"
    else:
        from ..cli import parse_episodes

        root = None
        records = records_from_config(target, parse_episodes(args.episodes))
        title = f"qc {target} (from the qc stage's cache)"
    if args.episodes and is_release:
        from ..cli import parse_episodes

        keep = set(parse_episodes(args.episodes) or [])
        records = [r for r in records if r["episode_index"] in keep]
    selection = None
    if args.where:
        if root is None:
            raise ConfigError("--where reads a release's rows: give a release folder (a run config's cache has no rows table)")
        from ..release import ReleaseReader

        reader = ReleaseReader(root, scopes=(), where=args.where)
        import numpy as np

        sel = reader.selection
        eps = reader.table["episode_index"].to_numpy()
        kept = {int(e): int(n) for e, n in zip(*np.unique(eps[sel], return_counts=True))}
        selection = {"where": args.where, "rows": int(len(sel)), "of_rows": len(reader.table), "episodes": len(kept), "of_episodes": len(records),
                     "rows_by_episode": {str(k): v for k, v in sorted(kept.items())}}
        records = [r | {"selected_rows": kept.get(r["episode_index"], 0)} for r in records if r["episode_index"] in kept]
    if args.json:
        print(json.dumps({"target": str(target), "selection": selection, "episodes": records}, indent=2, sort_keys=True))
    else:
        print(describe(records, title))
        if selection:
            print(f"where {args.where!r}: {selection['rows']} of {selection['of_rows']} rows, {selection['episodes']} of {selection['of_episodes']} episodes")
    if args.report:
        from .report import qc_report

        page = qc_report(Path(args.report), records, title)
        print(f"report: {page}")
    if args.strict and any(r["qc_flags"] for r in records):
        return 1
    return 0
