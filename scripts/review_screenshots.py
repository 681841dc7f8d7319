"""docs/review_list.png and docs/review_episode.png: the review page on the robosuite demo.

The demo annotated by the ``gripper-events`` heuristic (so that its boundaries differ from the
ground truth), served by ``focal-prep review --serve --ground-truth``, a few decisions made
through the page itself (accept episode 3; move a boundary of episode 2 and accept the edit;
reject episode 1), then the list and episode 0 photographed in headless Chromium.

Needs the demo's teacher outputs (``bash scripts/demo.sh`` once; otherwise the first run here
computes them, minutes), Chromium and Playwright (``scripts/test.sh`` installs both):

    PYTHONPATH=. .venv/bin/python scripts/review_screenshots.py [--out docs]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import yaml  # noqa: E402

from tests.browser import ReviewServer, launch_chromium  # noqa: E402


def demo_config(tmp: Path, output_root: Path) -> Path:
    m = ROOT / "manifests" / "demo"
    raw = yaml.safe_load((m / "robosuite.yaml").read_text())
    raw["dataset"]["root"] = str(ROOT / "demo/robosuite/dataset")
    raw["tasks"] = str(m / "robosuite_tasks.yaml")
    raw["output_root"] = str(output_root)
    raw["stages"]["annotate"] = {"annotator": "gripper-events", "review": str(tmp / "review.json")}
    raw["stages"]["masks"]["sidecar"] = str(ROOT / "demo/robosuite/sidecar")
    (tmp / "run.yaml").write_text(yaml.safe_dump(raw))
    return tmp / "run.yaml"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(ROOT / "docs"))
    ap.add_argument("--output-root", default=str(ROOT / "out" / "demo"), help="the demo's output root (its teacher caches are reused)")
    args = ap.parse_args()
    from focal_prep.config import load_run_config
    from focal_prep.engine import build_plan, run_plan

    tmp = Path(tempfile.mkdtemp(prefix="review-shots-"))
    cfg = demo_config(tmp, Path(args.output_root))
    rep = run_plan(build_plan(load_run_config(cfg), until="pool"), progress=False)
    assert rep.ok, rep.describe()
    srv = ReviewServer(cfg, "--ground-truth", str(ROOT / "demo/robosuite/ground_truth.json"))
    pw, browser = launch_chromium()
    try:
        page = browser.new_page(viewport={"width": 1320, "height": 900}, device_scale_factor=1)
        page.goto(srv.url)
        page.wait_for_selector("#episodes tbody tr[data-episode]")

        def open_episode(i: int) -> None:
            page.goto(f"{srv.url}#/episode/{i}")
            page.wait_for_selector(f'body[data-ready="{i}"]', timeout=120_000)

        open_episode(3)
        page.keyboard.press("a")
        page.wait_for_selector("#message.ok")
        open_episode(2)
        page.locator('.handle[data-boundary="2"]').focus()
        for _ in range(4):
            page.keyboard.press("ArrowRight")
        page.keyboard.press("a")
        page.wait_for_selector("#message.ok")
        open_episode(1)
        page.keyboard.press("r")
        page.wait_for_selector("#message.ok")
        page.goto(f"{srv.url}#/")
        page.wait_for_selector('#episodes tbody tr[data-episode="3"] .status-accepted')
        page.keyboard.press("ArrowDown")
        out = Path(args.out)
        page.screenshot(path=str(out / "review_list.png"), clip={"x": 0, "y": 0, "width": 1320, "height": 330})
        open_episode(0)
        page.evaluate("Page.seek(40)")
        page.screenshot(path=str(out / "review_episode.png"), full_page=True)
        print(f"wrote {out / 'review_list.png'} and {out / 'review_episode.png'}")
    finally:
        browser.close()
        pw.stop()
        srv.stop()


if __name__ == "__main__":
    main()
