"""Offline HTML reports of ``focal-prep eval`` (``--report DIR``): PNGs drawn with matplotlib
(the ``report`` extra) and one ``index.html`` with the summary table; no JavaScript, nothing
fetched, readable from a file browser or a copy of the folder. Files are written atomically.
"""

from __future__ import annotations

import html
import io
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic import write_bytes_atomic

MAX_EPISODES = 24  # timelines / IoU plots drawn for at most this many episodes (the worst first)
CSS = """body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:24px;color:#222;max-width:1200px}
h1{font-size:20px}h2{font-size:16px;margin-top:28px}table{border-collapse:collapse;font-size:13px}
td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}th{background:#f0f0f0}td.l,th.l{text-align:left}
tr.total td{font-weight:bold;background:#fafafa}.bad{color:#b00}.muted{color:#777;font-size:12px}img{max-width:100%;border:1px solid #eee;margin:4px 0}"""


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, metadata={"Software": None})
    _plt().close(fig)
    write_bytes_atomic(path, buf.getvalue())
    return path.name


def _fmt(v: Any, fmt: str = ".2f") -> str:
    return "-" if v is None else format(v, fmt)


def _page(title: str, body: list[str]) -> str:
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title><style>{CSS}</style></head>"
            f"<body><h1>{html.escape(title)}</h1>{''.join(body)}</body></html>")


# ----------------------------------------------------------------------------- annotations


def _colours(descriptions: list[str]) -> dict[str, Any]:
    plt = _plt()
    cmap = plt.get_cmap("tab20")
    return {d: cmap(i % 20) for i, d in enumerate(dict.fromkeys(descriptions))}


def _timeline(ax, starts: list[int], descs: list[str], length: int, y: float, colours: dict[str, Any]) -> None:
    ends = starts[1:] + [length]
    for s, e, d in zip(starts, ends, descs):
        ax.broken_barh([(s, e - s)], (y - 0.35, 0.7), facecolors=colours.get(d, "#999"), edgecolor="white")
    for s in starts[1:]:
        ax.plot([s, s], [y - 0.45, y + 0.45], color="black", lw=1)


def annotation_report(out: Path, res: dict[str, Any]) -> Path:
    """index.html with the summary table, an error histogram and a timeline per episode
    (truth above, prediction below, coloured by subtask description)."""
    plt = _plt()
    out.mkdir(parents=True, exist_ok=True)
    eps = res["episodes"]
    tols = res["tolerances"]
    descs = [d for m in eps.values() for d in m["true_descriptions"] + m["pred_descriptions"]]
    colours = _colours(descs)
    worst = sorted(eps, key=lambda e: (-(eps[e]["mean_abs_error"] or 0.0), int(e)))[:MAX_EPISODES]
    body = [f"<p>prediction: <b>{html.escape(res['prediction']['config'])}</b> ({html.escape(res['prediction']['annotator'])})<br>"
            f"reference: <b>{html.escape(res['reference'].get('file') or res['reference'].get('config', ''))}</b> ({html.escape(res['reference']['kind'])})</p>"]
    rows = ["<tr><th>episode</th><th>boundaries</th><th>|err| mean</th><th>median</th><th>max</th>"
            + "".join(f"<th>P@{k}</th><th>R@{k}</th><th>F1@{k}</th>" for k in tols)
            + "<th>text acc</th><th>entity acc</th><th class='l'>flagged / review</th></tr>"]
    for ep, m in list(eps.items()) + [("total", res["total"])]:
        total = ep == "total"
        n = f"{m['boundaries_predicted']}/{m['boundaries_true']}" if total else f"{m['predicted']}/{m['true']}"
        state = f"{m['flagged']} flagged, {m['rejected']} rejected" if total else ("FLAGGED " if m["flagged"] else "") + m["review_state"]
        cls = " class='total'" if total else ""
        rows.append(f"<tr{cls}><td class='l'>{ep}</td><td>{n}</td><td>{_fmt(m['mean_abs_error'])}</td><td>{_fmt(m['median_abs_error'], '.1f')}</td>"
                    f"<td>{_fmt(m['max_abs_error'], 'd')}</td>"
                    + "".join(f"<td>{_fmt(m[f'precision@{k}'])}</td><td>{_fmt(m[f'recall@{k}'])}</td><td>{_fmt(m[f'f1@{k}'])}</td>" for k in tols)
                    + f"<td>{_fmt(m['text_accuracy'], '.3f')}</td><td>{_fmt(m['entity_accuracy'], '.3f')}</td><td class='l'>{html.escape(state)}</td></tr>")
    body += ["<h2>Summary</h2><table>", *rows, "</table>",
             "<p class='muted'>boundaries: predicted/true starts after frame 0; errors of optimally paired boundaries (frames, prediction - truth); "
             "P/R/F1@k: one-to-one matches at most k frames apart (maximum matching, linear_sum_assignment).</p>"]
    errors = [e for m in eps.values() for e in m["errors"]]
    fig, ax = plt.subplots(figsize=(7, 2.8))
    if errors:
        lo, hi = min(errors + [-1]), max(errors + [1])
        ax.hist(errors, bins=np.arange(lo - 0.5, hi + 1.5, 1.0), color="#4a78b5", edgecolor="white")
    ax.set_xlabel("boundary error (frames, prediction - truth)")
    ax.set_ylabel("boundaries")
    ax.set_title(f"{len(errors)} boundaries in {len(eps)} episodes")
    fig.tight_layout()
    body.append(f"<h2>Boundary errors</h2><img src='{_save(fig, out / 'errors.png')}' alt='error histogram'>")
    body.append(f"<h2>Timelines</h2><p class='muted'>truth above, prediction below, coloured by subtask; "
                f"{len(worst)} of {len(eps)} episodes, largest mean error first.</p>")
    legend = "".join(f"<span style='display:inline-block;width:12px;height:12px;background:rgb({int(255 * c[0])},{int(255 * c[1])},{int(255 * c[2])});margin:0 4px 0 12px'></span>{html.escape(d)}"
                     for d, c in colours.items())
    body.append(f"<p>{legend}</p>")
    for ep in worst:
        m = eps[ep]
        fig, ax = plt.subplots(figsize=(11, 1.5))
        _timeline(ax, m["true_starts"], m["true_descriptions"], m["length"], 1, colours)
        _timeline(ax, m["pred_starts"], m["pred_descriptions"], m["length"], 0, colours)
        ax.set_yticks([0, 1], ["prediction", "truth"])
        ax.set_xlim(0, m["length"])
        ax.set_xlabel("frame")
        ax.set_title(f"episode {ep}: errors {m['errors']}", fontsize=10)
        fig.tight_layout()
        body.append(f"<img src='{_save(fig, out / f'timeline_{int(ep):06d}.png')}' alt='episode {ep} timeline'>")
    page = out / "index.html"
    write_bytes_atomic(page, _page("focal-prep eval annotations", body).encode())
    return page


# ----------------------------------------------------------------------------- masks


def mask_report(out: Path, res: dict[str, Any], cfg: Any, ref_cfg: Any) -> Path:
    """index.html with the per-track table, IoU over time per episode and overlay frames of
    the worst track (prediction filled red, reference outlined green)."""
    plt = _plt()
    out.mkdir(parents=True, exist_ok=True)
    per_frame: dict[tuple[int, str], np.ndarray] = res.get("_per_frame_iou", {})
    body = [f"<p>prediction: <b>{html.escape(res['prediction']['config'])}</b> ({html.escape(res['prediction']['source'])})<br>"
            f"reference: <b>{html.escape(res['reference']['config'])}</b> ({html.escape(res['reference']['source'])})</p>"]
    rows = ["<tr><th class='l'>view/entity</th><th>mean IoU</th><th>p5 IoU</th><th>pred empty, ref not</th><th>ref empty, pred not</th>"
            "<th>identity switches</th><th>wrong-identity frames</th><th>flagged</th><th>bad</th></tr>"]
    for key, t in list(res["tracks"].items()) + [("total", res["total"])]:
        total = key == "total"
        cls = " class='total'" if total else ""
        rows.append(f"<tr{cls}><td class='l'>{html.escape(key)}</td><td>{_fmt(t['mean_iou'], '.3f')}</td><td>{_fmt(t['p5_iou'], '.3f')}</td>"
                    f"<td>{t['pred_empty_ref_not']}</td><td>{t['ref_empty_pred_not']}</td><td>{t['id_switches']}</td><td>{t['wrong_identity_frames']}</td>"
                    f"<td>{'' if total else t['flagged']}</td><td>{'' if total else t['bad']}</td></tr>")
    q = res["qa_flags"]
    body += ["<h2>Summary</h2><table>", *rows, "</table>",
             f"<p>QA flags against the reference: {q['flagged']} of {q['tracks']} tracks flagged, {q['bad']} bad (mean IoU &lt; {res['bad_iou']} "
             f"or an identity switch): precision {_fmt(q['precision'])}, recall {_fmt(q['recall'])}.</p>",
             f"<p class='muted'>IoU over frames where either mask is non-empty; identity: the reference entity a track overlaps best with IoU &ge; {res['min_iou']}.</p>"]
    by_ep: dict[int, dict[str, np.ndarray]] = {}
    for (ep, key), iou in per_frame.items():
        by_ep.setdefault(ep, {})[key] = iou
    mean_of = {ep: np.nanmean(np.concatenate([v for v in d.values()])) if any((~np.isnan(v)).any() for v in d.values()) else 1.0 for ep, d in by_ep.items()}
    worst_eps = sorted(by_ep, key=lambda e: (mean_of[e], e))[:MAX_EPISODES]
    body.append(f"<h2>IoU over time</h2><p class='muted'>{len(worst_eps)} of {len(by_ep)} episodes, lowest mean IoU first; gaps: both masks empty.</p>")
    for ep in worst_eps:
        d = by_ep[ep]
        views = sorted({k.split("/", 1)[0] for k in d})
        fig, axes = plt.subplots(1, len(views), figsize=(5.5 * len(views), 2.4), squeeze=False)
        for ax, v in zip(axes[0], views):
            for key, iou in sorted(d.items()):
                if key.startswith(v + "/"):
                    ax.plot(iou, label=key.split("/", 1)[1], lw=1.2)
            ax.set_ylim(-0.02, 1.02)
            ax.set_title(f"episode {ep}, {v}", fontsize=10)
            ax.set_xlabel("frame")
            ax.set_ylabel("IoU")
            ax.legend(fontsize=7, loc="lower left")
        fig.tight_layout()
        body.append(f"<img src='{_save(fig, out / f'iou_{ep:06d}.png')}' alt='IoU over time, episode {ep}'>")
    if per_frame:
        body.append(_worst_overlays(out, res, per_frame, cfg))
    page = out / "index.html"
    write_bytes_atomic(page, _page("focal-prep eval masks", body).encode())
    return page


def _worst_overlays(out: Path, res: dict[str, Any], per_frame: dict[tuple[int, str], np.ndarray], cfg: Any, n: int = 4) -> str:
    """A few frames of the track with the lowest mean IoU: its frames of lowest IoU."""
    from ..sources import source_for
    from ..stages.common import read_masks

    plt = _plt()
    scored = [(float(np.nanmean(v)), ep, key) for (ep, key), v in per_frame.items() if (~np.isnan(v)).any()]
    if not scored:
        return ""
    mean, ep, key = min(scored)
    view, entity = key.split("/", 1)
    iou = per_frame[(ep, key)]
    order = [int(t) for t in np.argsort(np.nan_to_num(iou, nan=2.0)) if not np.isnan(iou[t])]
    frames: list[int] = []
    for t in order:  # spread over the episode: at least 5 frames apart
        if all(abs(t - f) >= 5 for f in frames):
            frames.append(t)
        if len(frames) == n:
            break
    frames.sort()
    dirs, ref_dirs = res["_mask_dirs"]
    pm, rm = read_masks(dirs[ep]).get(view, entity), read_masks(ref_dirs[ep]).get(view, entity)
    src = source_for(cfg)
    info = {e.episode_index: e for e in src.episodes()}[ep]
    images = src.frames(info, view)
    fig, axes = plt.subplots(1, len(frames), figsize=(3 * len(frames), 3.2), squeeze=False)
    for ax, t in zip(axes[0], frames):
        img = images[t].astype(np.float32) / 255.0
        over = img.copy()
        over[pm[t]] = 0.45 * over[pm[t]] + 0.55 * np.array([1.0, 0.1, 0.1])
        ax.imshow(over, interpolation="nearest")
        if rm[t].any():
            ax.contour(rm[t].astype(float), levels=[0.5], colors=["#00d000"], linewidths=1.2)
        ax.set_title(f"frame {t}: IoU {iou[t]:.2f}", fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    name = _save(fig, out / "worst_overlays.png")
    return (f"<h2>Worst track: episode {ep}, {html.escape(key)} (mean IoU {mean:.3f})</h2>"
            f"<p class='muted'>prediction filled red, reference outlined green; its {len(frames)} frames of lowest IoU.</p><img src='{name}' alt='overlays'>")
