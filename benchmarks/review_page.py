"""The review page on the shipped robosuite demo, in headless Chromium: time to first frame and
time per scrub step.

The demo as shipped (manual annotator), run up to masks in a temporary output root, served by
`focal-prep review --serve` (a child process, as a user starts it). Per episode:

- time to first frame: from opening the episode page to both views' first frames painted,
  cold (the strip is decoded from the dataset's video now) and warm (from the strip cache);
- scrub step: key press to frame and overlays painted, from the page's strip (ImageBitmaps);
- baseline, same page, same frames: one request per frame and view per step (what a page
  without the strip does: fetch, decode, draw), so the ratio says what the strip buys.

Figures come from the page's own clock (performance.now()). Needs Chromium and Playwright
(scripts/test.sh installs both):

    PYTHONPATH=. .venv/bin/python benchmarks/review_page.py [--steps 60]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import yaml  # noqa: E402

from tests.browser import ReviewServer, launch_chromium, measure_episode  # noqa: E402

BASELINE_JS = """async (steps) => {
  const out = [];
  for (let t = 1; t <= steps; t++) {
    const began = performance.now();
    await Promise.all(Page.views.map(async (v) => {
      const r = await fetch(`/api/episodes/${Page.index}/frames/${encodeURIComponent(v.name)}/${t}.jpg`, {cache: "no-store"});
      const b = await createImageBitmap(await r.blob());
      v.pctx.drawImage(b, 0, 0, v.width, v.height);
      b.close();
    }));
    Page.frame = t;
    Page.drawOverlays();
    await new Promise((r) => requestAnimationFrame(() => r()));
    out.push(performance.now() - began);
  }
  return out;
}"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=60)
    args = ap.parse_args()
    from focal_prep.config import load_run_config
    from focal_prep.engine import build_plan, run_plan

    tmp = Path(tempfile.mkdtemp(prefix="review-bench-"))
    m = ROOT / "manifests" / "demo"
    raw = yaml.safe_load((m / "robosuite.yaml").read_text())
    raw["dataset"]["root"] = str(ROOT / "demo/robosuite/dataset")
    raw["tasks"] = str(m / "robosuite_tasks.yaml")
    raw["output_root"] = str(tmp / "out")
    raw["stages"]["annotate"].update(path=str(ROOT / "demo/robosuite/ground_truth.json"), review=str(tmp / "review.json"))
    raw["stages"]["masks"]["sidecar"] = str(ROOT / "demo/robosuite/sidecar")
    (tmp / "run.yaml").write_text(yaml.safe_dump(raw))
    rep = run_plan(build_plan(load_run_config(tmp / "run.yaml"), until="masks"), progress=False)
    assert rep.ok, rep.describe()
    srv = ReviewServer(tmp / "run.yaml", "--ground-truth", str(ROOT / "demo/robosuite/ground_truth.json"))
    pw, browser = launch_chromium()
    rows = []
    try:
        page = browser.new_page(viewport={"width": 1400, "height": 1000})
        page.goto(srv.url)
        page.wait_for_selector("#episodes tbody tr[data-episode]")
        for ep, length in ((0, 130), (1, 64), (2, 119), (3, 65)):
            steps = min(args.steps, length - 2)
            cold = measure_episode(page, srv.url, ep, steps=steps)
            page.reload()
            warm = measure_episode(page, srv.url, ep, steps=steps)
            page.evaluate("Page.seek(0)")
            base = page.evaluate(BASELINE_JS, steps)
            rows.append((ep, length, cold, warm, statistics.median(base), max(base)))
    finally:
        browser.close()
        pw.stop()
        srv.stop()
    print(f"review page, robosuite demo (2 views of 128x128), Chromium {browser.version}; {args.steps} scrub steps at most per episode")
    print("episode frames | first frame cold / warm ms | strip+bitmaps ms | masks ms | scrub median / max ms | baseline (request per frame) median / max ms | ratio")
    for ep, length, cold, warm, bmed, bmax in rows:
        s = cold["scrub_median_ms"]
        print(f"{ep:7d} {length:6d} | {cold['first_frame_ms']:8.0f} / {warm['first_frame_ms']:5.0f} | {cold['strip_ms']:8.0f} | {cold['masks_ms']:6.0f} | "
              f"{s:6.1f} / {cold['scrub_max_ms']:5.1f} | {bmed:6.1f} / {bmax:6.1f} | {bmed / s:4.1f}x")


if __name__ == "__main__":
    main()
