"""VLM annotator: throughput against several servers, and the robosuite demo end to end.
All servers run on 127.0.0.1.

`throughput` (40 synthetic episodes, 4 scripted servers with a fixed 1 s latency, each in
its own process, started by the annotator's own `spawn:`):
  a. The annotate stage's own wall time (reports/last_run.json `wall_per_stage.annotate`) of the
     real CLI, `focal-prep run CONFIG --stage annotate --force`, with max_concurrency 1 (serial)
     and 16 (pooled: the engine runs `VLMAnnotatorParams.unit_concurrency()` units at once).
  b. The same in this process through `run_plan`, to count CPU ms per episode of this process
     until the stage's last unit (the servers' CPU is not in it).
  c. One server answers 503 to its first 8 requests: no episode is lost (pooled, 4 servers).
  d. CPU per episode of what the issue named, before vs after, on the same episodes: decoding
     every frame vs only the sampled ones, Pillow PNG level 6 vs the request encoder, a
     fsync'd vs a plain atomic cache write.

`robosuite` (the shipped robosuite demo, 4 episodes):
1. Annotate twice against a real `transformers serve` with a tiny random Qwen3-VL (built here,
   offline): requests, cache hits, wall time; the second run (annotate forced) must make 0
   requests and write the same bytes. Baseline in the same run: the gripper-events annotator.
2. QA: a scripted server answers the ground truth with each episode's boundaries shifted by a
   known offset; `focal-prep review --qa` must report errors equal to the offsets.
3. Review flow: the scripted server names a hallucinated entity for episode 2 (flagged), the
   reviewer edits it with `focal-prep review --edit-starts`, the next plan re-runs only
   episode 2's units (annotate and everything downstream of it).

    PYTHONPATH=. .venv/bin/python benchmarks/vlm_annotate.py [throughput|robosuite|all] [--demo DIR]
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


def robosuite(tmp: Path) -> None:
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


# ----------------------------------------------------------------------------- throughput


def _synthetic_demo(path: Path | None, tmp: Path, episodes: int) -> Path:
    from focal_prep.demo import synthetic

    if path is not None and (path / "dataset" / "meta" / "info.json").exists():
        return path
    path = path or tmp / "demo"
    t0 = time.perf_counter()
    synthetic.make_synthetic_demo(path, episodes_per_task=episodes // 2, size=128, seed=0)
    print(f"synthetic demo: {episodes} episodes written in {time.perf_counter() - t0:.0f} s ({path})")
    return path


def _throughput_config(tmp: Path, demo: Path, annotate: dict) -> Path:
    raw = yaml.safe_load((demo / "run.yaml").read_text())
    raw["dataset"]["root"] = str(demo / "dataset")
    raw["tasks"] = str(demo / "tasks.yaml")
    raw["output_root"] = str(tmp / "out")
    raw["stages"]["ingest"] = {"decode_check": False}
    raw["stages"]["annotate"] = annotate
    tmp.mkdir(parents=True, exist_ok=True)
    (tmp / "run.yaml").write_text(yaml.safe_dump(raw))
    return tmp / "run.yaml"


def _fresh_annotate(path: Path) -> None:
    """Forget earlier answers: the next run asks the servers again."""
    import shutil

    cfg = load_run_config(path)
    shutil.rmtree(cfg.path(cfg.output_root) / "cache" / "vlm_responses", ignore_errors=True)


def _cli_annotate_wall(path: Path) -> tuple[float, dict]:
    import subprocess

    _fresh_annotate(path)
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    r = subprocess.run([sys.executable, "-m", "focal_prep.cli", "-q", "run", str(path), "--stage", "annotate", "--force"], env=env, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"focal-prep run failed ({r.returncode}):\n{r.stdout}\n{r.stderr}")
    cfg = load_run_config(path)
    rep = json.loads((cfg.path(cfg.output_root) / "reports" / "last_run.json").read_text())
    return rep["wall_per_stage"]["annotate"], rep


class _CPUAtStageEnd:
    """The run's executor; notes this process's CPU time when the annotate stage has no units
    left (before the executor frees the stage's models: a gc pass, not per-episode work)."""

    def __init__(self, inner) -> None:
        self._inner, self.cpu_at_end = inner, None

    def stage_done(self, name: str) -> None:
        if name == "annotate":
            self.cpu_at_end = time.process_time()
        self._inner.stage_done(name)

    def __getattr__(self, name: str):
        return getattr(self._inner, name)


def _inprocess_annotate(path: Path) -> tuple[float, float, object]:
    """(annotate wall, CPU s of this process during the stage, report) of run_plan over the
    annotate stage with the engine's serial executor (which runs unit_concurrency() units at
    once on threads); the servers run in their own processes: their CPU is not in it."""
    from focal_prep.annotators import make_annotator
    from focal_prep.annotators.vlm_spawn import servers_for_run
    from focal_prep.engine.executors import SerialExecutor

    _fresh_annotate(path)
    cfg = load_run_config(path)
    plan = build_plan(cfg, stage="annotate", force=True)
    ex = SerialExecutor()
    make_annotator(cfg.stages.annotate, cfg).backend  # built once per process (imports, clients): not per-episode CPU
    marked = _CPUAtStageEnd(ex)
    with servers_for_run(plan, marked) as run_with:
        c0 = time.process_time()
        rep = run_plan(plan, run_with, progress=False)
    ex.finish()
    assert rep.ok, rep.describe()
    return rep.wall_per_stage["annotate"], marked.cpu_at_end - c0, rep


def _annotated(path: Path) -> tuple[int, int]:
    """(episodes with an annotation, of them valid and not flagged)."""
    cfg = load_run_config(path)
    recs = annotations(cfg)
    ok = sum(1 for b in recs.values() if json.loads(b)["validation"]["ok"])
    return len(recs), ok


def _cpu_breakdown(demo: Path, views: list[str]) -> None:
    """d. CPU ms per episode of the three costs the issue named, old way vs new way."""
    import io

    from focal_prep.annotators.contact_sheet import make_tiles, pack_sheets, png_bytes, request_png_bytes, sample_frame_indices
    from focal_prep.atomic import write_json_atomic
    from focal_prep.sources import open_source

    src = open_source(demo / "dataset")
    eps = src.episodes()
    t = {k: 0.0 for k in ("decode_all", "decode_sampled", "png_pillow6", "png_request", "write_fsync", "write_plain")}
    same = True
    entry = {"format": "x", "key": "k" * 64, "parts": {"frames": list(range(48)), "text": "t" * 3000}, "response": {"text": "a" * 400}}
    scratch = Path(tempfile.mkdtemp(prefix="vlm-writes-"))
    for ep in eps:
        idx = sample_frame_indices(ep.length, ep.fps, 2.0, 48)
        c = time.process_time()
        full = {v: src.frames(ep, v) for v in views}
        t["decode_all"] += time.process_time() - c
        c = time.process_time()
        some = {v: src.frames(ep, v, indices=idx) for v in views}
        t["decode_sampled"] += time.process_time() - c
        old = pack_sheets(make_tiles(full, idx, 160), 12, 4)
        new = pack_sheets(make_tiles(some, idx, 160, sampled=True), 12, 4)
        same &= [png_bytes(a) for a in old] == [png_bytes(b) for b in new]
        c = time.process_time()
        for sh in new:
            io.BytesIO(png_bytes(sh))
        t["png_pillow6"] += time.process_time() - c
        c = time.process_time()
        for sh in new:
            request_png_bytes(sh)
        t["png_request"] += time.process_time() - c
        for key, durable in (("write_fsync", True), ("write_plain", False)):
            c = time.perf_counter()
            write_json_atomic(scratch / f"{key}.json", entry, durable=durable)
            t[key] += time.perf_counter() - c
    n = len(eps)
    ms = {k: 1000 * v / n for k, v in t.items()}
    print(f"  d. per episode ({n} episodes, views {views}, {len(idx)}-ish sampled frames of ~{sum(e.length for e in eps) // n}):")
    print(f"     decode: every frame {ms['decode_all']:.1f} ms CPU -> sampled frames only {ms['decode_sampled']:.1f} ms "
          f"({ms['decode_all'] / max(ms['decode_sampled'], 1e-9):.1f}x); contact sheets byte-identical: {same}")
    print(f"     PNG of the sheets: Pillow level 6 {ms['png_pillow6']:.1f} ms CPU -> request encoder {ms['png_request']:.1f} ms "
          f"({ms['png_pillow6'] / max(ms['png_request'], 1e-9):.1f}x)")
    print(f"     one response-cache write: fsync'd {ms['write_fsync']:.1f} ms wall -> plain atomic {ms['write_plain']:.1f} ms wall")


def throughput(tmp: Path, demo_dir: Path | None, episodes: int = 40, servers: int = 4, latency: float = 1.0, pooled: int = 16, cli: bool = True) -> None:
    from tests.vlm_servers import ScriptedServer, free_ports, stats, valid_answer

    demo = _synthetic_demo(demo_dir, tmp, episodes)
    model = tmp / "served-model"  # spawn serves a local folder; the scripted servers never read it
    model.mkdir(parents=True, exist_ok=True)
    (model / "config.json").write_text("{}\n")
    views = ["image", "wrist_image"]
    port = free_ports(servers)
    spawn = {"server": "command", "count": servers, "port": port, "startup_timeout_s": 60,
             "command": [sys.executable, "-m", "tests.vlm_servers", "--port", "{port}", "--latency", str(latency), "--model", "{model}"],
             "env": {"PYTHONPATH": str(ROOT)}}
    base = {"annotator": "vlm", "model": str(model), "spawn": spawn, "views": views, "max_retries": 3, "timeout_s": 30}
    path = _throughput_config(tmp / "throughput", demo, {**base, "max_concurrency": 1})
    plan = build_plan(load_run_config(path), until="ingest")
    n_eps = len(plan.episodes)
    rep = run_plan(plan, progress=False)
    assert rep.ok, rep.describe()
    print(f"\nthroughput: {n_eps} episodes, {servers} scripted servers (own processes, {latency:g} s latency per request), views {views}; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")

    def set_concurrency(c: int) -> None:
        raw = yaml.safe_load(path.read_text())
        raw["stages"]["annotate"]["max_concurrency"] = c
        path.write_text(yaml.safe_dump(raw))

    # a. the CLI
    if cli:
        set_concurrency(1)
        w_serial, r1 = _cli_annotate_wall(path)
        set_concurrency(pooled)
        w_pooled, r2 = _cli_annotate_wall(path)
        n, ok = _annotated(path)
        print(f"  a. CLI `focal-prep run --stage annotate`: wall_per_stage.annotate serial (max_concurrency 1) {w_serial:.1f} s, "
              f"pooled (max_concurrency {pooled}) {w_pooled:.1f} s: {w_serial / w_pooled:.1f}x; {n} episodes annotated, {ok} valid")
        if w_serial / w_pooled < 2:
            print("     (the engine ran one annotate unit at a time per worker: it does not honour unit_concurrency())")

    # b. in process, to count this process's CPU
    set_concurrency(1)
    ws, cs, _ = _inprocess_annotate(path)
    set_concurrency(pooled)
    wp, cp, _ = _inprocess_annotate(path)
    n, ok = _annotated(path)
    print(f"  b. run_plan in this process: one unit at a time {ws:.1f} s, {pooled} at once (threads) {wp:.1f} s: {ws / wp:.1f}x "
          f"(goal >= 10x); CPU of this process per episode: serial {1000 * cs / n_eps:.0f} ms, pooled {1000 * cp / n_eps:.0f} ms; "
          f"{n} annotated, {ok} valid")

    # c. a server that answers 503 to its first requests
    urls = []
    with contextlib.ExitStack() as stack:
        for i in range(servers):
            fail = 8 if i == 0 else 0
            srv = stack.enter_context(ScriptedServer(lambda b, k, fail=fail: {"status": 503} if k < fail else {"sleep": latency, "text": valid_answer(b)},
                                                     models=(str(model),)))
            urls.append(srv.url)
        raw = yaml.safe_load(path.read_text())
        ann = raw["stages"]["annotate"]
        ann.pop("spawn")
        ann["base_url"] = urls
        raw["output_root"] = str(tmp / "out-503")
        p503 = tmp / "throughput" / "run-503.yaml"
        p503.write_text(yaml.safe_dump(raw))
        rep = run_plan(build_plan(load_run_config(p503), until="ingest"), progress=False)
        w503, _, rep = _inprocess_annotate(p503)
        st = [stats(u) for u in urls]
    n, ok = _annotated(p503)
    failed = sum(1 for r in rep.results if r.status != "ok")
    print(f"  c. server 0 answers 503 to its first 8 requests: {n}/{n_eps} episodes annotated ({ok} valid), {failed} units failed, "
          f"annotate {w503:.1f} s; requests per server {[x['requests'] for x in st]}, 503s {[x['failed'] for x in st]}, "
          f"most at once per server {[x['peak'] for x in st]}")
    _cpu_breakdown(demo, views)
    print(f"  load average of this machine at the end: {os.getloadavg()[0]:.1f} (on {os.cpu_count()} cores; CPU-bound parts slow down with it)")
    print(f"\n  rerun: PYTHONPATH=. python benchmarks/vlm_annotate.py throughput --demo {demo}")


def main(argv: list[str] | None = None) -> None:
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("what", nargs="?", default="all", choices=["all", "throughput", "robosuite"])
    ap.add_argument("--demo", type=Path, help="throughput: a synthetic demo folder to reuse (written there if missing)")
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--concurrency", type=int, default=16, help="throughput: max_concurrency of the pooled runs")
    ap.add_argument("--no-cli", action="store_true", help="throughput: skip a. (the CLI runs)")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="vlm-bench-"))
    print(f"work dir {tmp}")
    if args.what in ("all", "throughput"):
        throughput(tmp, args.demo, args.episodes, pooled=args.concurrency, cli=not args.no_cli)
    if args.what in ("all", "robosuite"):
        robosuite(tmp)


if __name__ == "__main__":
    main()
