"""``focal-prep qc --report DIR``: the offline HTML format of ``focal-prep eval`` (matplotlib
PNGs, one ``index.html``, no JavaScript; the helpers of ``focal_prep.eval.report``): the table,
per-episode bars of the headline measurements (flagged episodes in red), their distributions,
and a timeline per flagged episode (idle, frozen and black frames, clock gaps, jumps).
"""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic import write_bytes_atomic
from ..eval.report import MAX_EPISODES, _page, _plt, _save
from .command import COLUMNS, _fmt

BARS = [("idle_fraction", "idle fraction"), ("frozen_frames", "frozen frames"), ("black_frames", "black frames"),
        ("duplicated_frames", "duplicated frames"), ("max_step_s", "largest clock step (s)"), ("state_jumps", "state jumps")]
HISTS = [("idle_fraction", "idle fraction"), ("longest_idle_s", "longest idle stretch (s)"), ("jitter_s", "clock jitter (s)"),
         ("max_step_s", "largest clock step (s)")]


def qc_report(out: Path, records: list[dict[str, Any]], title: str) -> Path:
    plt = _plt()
    out.mkdir(parents=True, exist_ok=True)
    measured = [r for r in records if r["qc"] is not None]
    flagged = [r for r in measured if r["qc_flags"]]
    body = [f"<p>{html.escape(title)}</p>",
            f"<p>{len(measured)} episodes measured, <b>{len(flagged)}</b> flagged. Measurements are evidence with their versions; "
            "the flags are the run config's thresholds (stages.qc, docs/qc.md); filter at load time with <code>where=</code>.</p>"]
    head = "".join(f"<th>{html.escape(h)}</th>" for _, h, _ in COLUMNS)
    rows = [f"<tr><th>episode</th><th>frames</th><th class='l'>split</th>{head}<th class='l'>flags</th></tr>"]
    for r in records:
        flags = "EXCLUDED" if r["excluded"] else ", ".join(r["qc_flags"] or []) or "-"
        cls = " class='bad'" if r["qc_flags"] or r["excluded"] else ""
        cells = "".join(f"<td>{_fmt(r[c], f)}</td>" for c, _, f in COLUMNS)
        rows.append(f"<tr{cls}><td>{r['episode_index']}</td><td>{r['length']}</td><td class='l'>{html.escape(r['split'] or '-')}</td>{cells}"
                    f"<td class='l'>{html.escape(flags)}</td></tr>")
    body += ["<h2>Episodes</h2><table>", *rows, "</table>"]
    if measured:
        eps = [r["episode_index"] for r in measured]
        colour = ["#c0392b" if r["qc_flags"] else "#4a78b5" for r in measured]
        fig, axes = plt.subplots(len(BARS), 1, figsize=(max(6, min(16, 0.25 * len(eps) + 3)), 1.6 * len(BARS)), sharex=True, squeeze=False)
        for ax, (key, label) in zip(axes[:, 0], BARS):
            ax.bar(range(len(eps)), [r[key] or 0 for r in measured], color=colour)
            ax.set_ylabel(label, fontsize=8)
        axes[-1, 0].set_xticks(range(len(eps)), [str(e) for e in eps], fontsize=7, rotation=90 if len(eps) > 30 else 0)
        axes[-1, 0].set_xlabel("episode (red: flagged)")
        fig.tight_layout()
        body.append(f"<h2>Per episode</h2><img src='{_save(fig, out / 'episodes.png')}' alt='per-episode measurements'>")
        fig, axes = plt.subplots(1, len(HISTS), figsize=(3.2 * len(HISTS), 2.6), squeeze=False)
        for ax, (key, label) in zip(axes[0], HISTS):
            vals = [r[key] for r in measured if r[key] is not None]
            if vals:
                ax.hist(vals, bins=min(30, max(5, len(vals))), color="#4a78b5", edgecolor="white")
            ax.set_xlabel(label, fontsize=8)
        axes[0, 0].set_ylabel("episodes")
        fig.tight_layout()
        body.append(f"<h2>Distributions</h2><img src='{_save(fig, out / 'distributions.png')}' alt='distributions'>")
    body.append(f"<h2>Flagged episodes</h2><p class='muted'>{min(len(flagged), MAX_EPISODES)} of {len(flagged)}: what was found, frame by frame.</p>")
    for r in flagged[:MAX_EPISODES]:
        body.append(f"<img src='{_save(_timeline(plt, r), out / f'timeline_{int(r['episode_index']):06d}.png')}' alt='episode {r['episode_index']}'>")
    page = out / "index.html"
    write_bytes_atomic(page, _page("focal-prep qc", body).encode())
    return page


def _timeline(plt, r: dict[str, Any]):
    """One row per kind of evidence over the episode's frames."""
    m, T = r["qc"]["measurements"], r["length"]
    lanes: list[tuple[str, list[tuple[int, int]], str]] = []
    lanes.append(("idle", [(a, b - a) for a, b in (m.get("idle") or {}).get("ranges", [])], "#999999"))
    for v, f in ((m.get("frames") or {}).get("views") or {}).items():
        lanes.append((f"frozen {v}", [(a, b - a) for a, b in f["frozen_ranges"]], "#8e44ad"))
        lanes.append((f"black {v}", [(t, 1) for t in f["black_frames"]], "#000000"))
    tm = m.get("timing") or {}
    lanes.append(("clock gap", [(t, 1) for t in tm.get("gap_frames", []) + tm.get("backwards_frames", [])], "#e67e22"))
    for sig, j in (m.get("jumps") or {}).items():
        if not isinstance(j, dict):  # its "version"
            continue
        lanes.append((f"{sig} jump", [(t, 1) for t in j["frames"]], "#c0392b"))
    fig, ax = plt.subplots(figsize=(11, 0.35 * len(lanes) + 0.9))
    for y, (_, spans, col) in enumerate(lanes):
        if spans:
            ax.broken_barh(spans, (y - 0.35, 0.7), facecolors=col)
    ax.set_yticks(np.arange(len(lanes)), [name for name, _, _ in lanes], fontsize=8)
    ax.set_xlim(0, T)
    ax.set_xlabel("frame")
    succ = (m.get("success") or {}).get("value")
    ax.set_title(f"episode {r['episode_index']}: {', '.join(r['qc_flags'])}" + ("" if succ is None else f" (success: {succ})"), fontsize=10)
    fig.tight_layout()
    return fig
