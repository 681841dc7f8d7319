"""VLM annotator on the shipped robosuite demo (4 episodes), all servers on 127.0.0.1.

1. Annotate twice against a real `transformers serve` with a tiny random Qwen3-VL (built here,
   offline): requests, cache hits, wall time; the second run (annotate forced) must make 0
   requests and write the same bytes. Baseline in the same run: the gripper-events annotator.
2. QA: a scripted server answers the ground truth with each episode's boundaries shifted by a
   known offset; `focal-prep review --qa` must report errors equal to the offsets.
3. Review flow: the scripted server names a hallucinated entity for episode 2 (flagged), the
   reviewer edits it with `focal-prep review --edit-starts`, the next plan re-runs only
   episode 2's units (annotate and everything downstream of it).

    PYTHONPATH=. .venv/bin/python benchmarks/vlm_annotate.py
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import yaml  # noqa: E402

from focal_prep.annotators.vlm import TOTALS  # noqa: E402
from focal_prep.cli import main as cli  # noqa: E402
from focal_prep.config import load_run_config  # noqa: E402
from focal_prep.engine import build_plan, run_plan  # noqa: E402
from tests.tiny_qwen3vl import build_tiny_qwen3vl  # noqa: E402
from tests.vlm_servers import ScriptedServer, TransformersServe  # noqa: E402

DEMO = ROOT / "demo" / "robosuite"
GT = {int(k): v for k, v in json.loads((DEMO / "ground_truth.json").read_text())["episodes"].items()}
LENGTHS = {0: 130, 1: 64, 2: 119, 3: 65}


def config(tmp: Path, annotate: dict) -> Path:
    raw = yaml.safe_load((ROOT / "manifests/demo/robosuite.yaml").read_text())
    raw["dataset"]["root"] = str(DEMO / "dataset")
    raw["tasks"] = str(ROOT / "manifests/demo/robosuite_tasks.yaml")
    raw["output_root"] = str(tmp / "out")
    raw["stages"]["annotate"] = annotate
    raw["stages"]["masks"]["sidecar"] = str(DEMO / "sidecar")
    tmp.mkdir(parents=True, exist_ok=True)
    (tmp / "run.yaml").write_text(yaml.safe_dump(raw))
    return tmp / "run.yaml"


def timed_annotate(path: Path, force: bool = False) -> tuple[float, dict, dict]:
    cfg = load_run_config(path)
    before = TOTALS.snapshot()
    t0 = time.perf_counter()
    rep = run_plan(build_plan(cfg, until="annotate", force=force), progress=False)
    wall = time.perf_counter() - t0
    assert rep.ok, rep.describe()
    after = TOTALS.snapshot()
    return wall, {k: after[k] - before[k] for k in after}, annotations(cfg)


def annotations(cfg) -> dict:
    root = cfg.path(cfg.output_root) / "cache" / "annotate"
    out = {}
    for ep_dir in sorted(root.iterdir()):
        newest = max((d for d in ep_dir.iterdir() if (d / "annotation.json").exists()), key=lambda d: (d / "annotation.json").stat().st_mtime)
        out[ep_dir.name] = (newest / "annotation.json").read_bytes()
    return out


def which_episode(body: dict) -> int:
    text = body["messages"][0]["content"][-1]["text"]
    return next(e for e, n in LENGTHS.items() if f"frames 0 to {n - 1};" in text)


def answer(ep: int, offset: int = 0, entity_swap: tuple[str, str] | None = None) -> str:
    items = [{"index": i, "start": r["start"] + (offset if i else 0), "entities": list(r["entities"])} for i, r in enumerate(GT[ep])]
    if entity_swap:
        for it in items:
            it["entities"] = [entity_swap[1] if e == entity_swap[0] else e for e in it["entities"]]
    return json.dumps({"subtasks": items})


def capture(argv: list[str]) -> str:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = cli(argv)
    assert rc == 0, (argv, buf.getvalue())
    return buf.getvalue()


def main() -> None:
    tmp = Path(tempfile.mkdtemp(prefix="vlm-bench-"))
    print(f"work dir {tmp}")

    # 1 ------------------------------------------------------------------ transformers serve
    t0 = time.perf_counter()
    model = build_tiny_qwen3vl(tmp / "tiny-qwen3-vl")
    print(f"tiny Qwen3-VL built and saved in {time.perf_counter() - t0:.1f} s")
    srv = TransformersServe(model, log=tmp / "serve.log").start()
    try:
        url = srv.wait()
        print(f"transformers serve: /health answered {srv.startup_s:.1f} s after start")
        vlm = {"model": str(model), "base_url": url, "views": ["image", "wrist_image"], "sample_fps": 2.0, "tile_size": 96,
               "sampling": {"max_tokens": 48}, "max_retries": 1, "timeout_s": 120}
        path = config(tmp / "serve", {"annotator": "vlm", **vlm})
        w1, c1, a1 = timed_annotate(path)
        w2, c2, a2 = timed_annotate(path, force=True)
        flagged = sum(json.loads(b)["validation"].get("flagged", False) for b in a1.values())
        print(f"run 1: {c1['requests']} requests, {c1['cached']} cache hits, {c1['failed']} failed, {w1:.2f} s wall ({flagged}/4 flagged: garbage from random weights)")
        print(f"run 2 (annotate forced): {c2['requests']} requests, {c2['cached']} cache hits, {c2['failed']} failed, {w2:.2f} s wall; "
              f"annotation.json bytes identical: {a1 == a2}")
        w3, c3, _ = timed_annotate(path)
        print(f"run 3 (not forced, engine cache): {c3['requests']} requests, {c3['cached']} cache hits, {w3:.2f} s wall")
    finally:
        srv.stop()
    gpath = config(tmp / "gripper", {"annotator": "gripper-events"})
    wg, _, _ = timed_annotate(gpath)
    print(f"baseline gripper-events annotator, same 4 episodes: {wg:.2f} s wall; VLM run 1 / baseline = {w1 / wg:.1f}x, "
          f"VLM cached run / baseline = {w2 / wg:.2f}x")

    # 2 ------------------------------------------------------------------ QA with known offsets
    offsets = {0: 3, 1: -2, 2: 5, 3: 0}
    with ScriptedServer(lambda b, n: {"text": answer(which_episode(b), offsets[which_episode(b)])}) as ss:
        qpath = config(tmp / "qa", {"annotator": "vlm", "model": "scripted", "base_url": ss.url, "views": ["image"], "tile_size": 64})
        timed_annotate(qpath)
        print(f"scripted server answered {ss.count} requests")
    qa = json.loads(capture(["review", str(qpath), "--qa", "--ground-truth", str(DEMO / "ground_truth.json"), "--json"]))
    print(capture(["review", str(qpath), "--qa", "--ground-truth", str(DEMO / "ground_truth.json")]).rstrip())
    ok = all(qa["episodes"][str(e)]["errors"] == [o] * (len(GT[e]) - 1) for e, o in offsets.items())
    print(f"QA errors equal the offsets {offsets}: {ok}")
    print(capture(["review", str(qpath), "--qa"]).rstrip())

    # 3 ------------------------------------------------------------------ review flow
    def script(b, n):
        e = which_episode(b)
        return {"text": answer(e, entity_swap=("red_cube", "yellow_mug") if e == 2 else None)}

    with ScriptedServer(script) as ss:
        ann = {"annotator": "vlm", "review": "review.json", "model": "scripted", "base_url": ss.url, "views": ["image"], "tile_size": 64}
        rpath = config(tmp / "review", ann)
        cfg = load_run_config(rpath)
        t0 = time.perf_counter()
        rep = run_plan(build_plan(cfg), progress=False)
        assert rep.ok, rep.describe()
        print(f"\nreview flow: the whole pipeline (ingest..release) on 4 episodes in {time.perf_counter() - t0:.1f} s, {ss.count} VLM requests")
        print(capture(["review", str(rpath)]).rstrip())
        print(capture(["review", str(rpath), "--episode", "2", "--edit-starts", "0,23,55,76", "--edit-entities", "red_cube;red_cube,green_cube;blue_cube;blue_cube,red_cube", "--note", "entity fixed"]).rstrip())
        raw = yaml.safe_load(rpath.read_text())  # releases are immutable: the edited annotation goes into version 2
        raw["stages"]["release"]["version"] = "2"
        rpath.write_text(yaml.safe_dump(raw))
        plan = build_plan(load_run_config(rpath))
        for st in plan.selected:
            runs = [u for u in plan.units[st] if u.status == "run"]
            print(f"  after the edit, {st}: re-runs {[u.unit for u in runs]}" + (f" ({runs[0].reason})" if runs else ""))
        n0 = ss.count
        t0 = time.perf_counter()
        rep = run_plan(plan, progress=False)
        assert rep.ok, rep.describe()
        print(f"  re-run in {time.perf_counter() - t0:.1f} s, {ss.count - n0} VLM requests")
        print(capture(["review", str(rpath), "--episode", "2"]).rstrip())
        from focal_prep.release import ReleaseReader

        a2 = ReleaseReader(cfg.path(cfg.output_root) / "releases" / "robosuite-demo" / "2").episode(2)
        print(f"  release manifest, episode 2: review_state {a2['review_state']!r}, validation {json.dumps({k: a2['validation'][k] for k in ('ok', 'flagged', 'review', 'review_note')})}, "
              f"{len(a2['raw_response']['attempts'])} raw answers, starts {a2['subtask_starts']}")
        print(capture(["review", str(rpath), "--sheets", "--episode", "2"]).rstrip().splitlines()[0])


if __name__ == "__main__":
    main()
