"""VLM throughput (issue 23, item 7; issue 28): several servers, units side by side, spawned
servers, and decoding only the sampled frames.

All servers are scripted loopback servers (tests/vlm_servers.py), in this process or, for
``spawn``, in processes of their own.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("openai", reason="needs the vlm extra: pip install 'focal-prep[vlm]'")

from focal_prep.annotators.vlm_backends import VLMRequestError  # noqa: E402
from focal_prep.config import VLMAnnotatorParams, load_run_config  # noqa: E402
from focal_prep.errors import ConfigError  # noqa: E402

from .test_vlm_annotator import annotate, demo, gt_answer, scripted, write_config  # noqa: E402,F401
from .vlm_servers import ScriptedServer, free_port, free_ports  # noqa: E402

REPO = Path(__file__).resolve().parent.parent


# ----------------------------------------------------------------------------- several servers, units side by side


def test_server_pool_round_robin_cooldown_and_backoff():
    from focal_prep.annotators.vlm_backends import ServerPool

    now = [100.0]
    pool = ServerPool(3, base_delay_s=0.5, max_delay_s=4.0, clock=lambda: now[0])
    assert [pool.pick()[0] for _ in range(4)] == [0, 1, 2, 0]  # round-robin
    assert pool.failed(1) == 0.5 and pool.failed(1) == 0.5 and pool.failures(1) == 1  # failures while it cools count once
    now[0] += 1.0
    assert pool.failed(1) == 1.0  # the next spell: exponential per server
    assert [pool.pick()[0] for _ in range(3)] == [2, 0, 2]  # 1 cools down
    assert pool.pick(tried={2})[0] == 0  # a retry prefers a server it has not tried
    assert pool.failed(0, retry_after_s=3.0) == 3.0  # the server's Retry-After wins
    assert pool.failed(2) == 0.5
    i, wait = pool.pick()  # every server cooling: wait for the first ready one (the backoff)
    assert (i, wait) == (2, 0.5)
    now[0] += 1.0
    assert pool.pick()[0] in (1, 2) and pool.pick(tried={1, 2})[0] in (1, 2)  # 0 still cooling (3 s)
    pool.succeeded(1)
    assert pool.failed(1) == 0.5  # a success resets the backoff
    for expect in (1.0, 2.0, 4.0, 4.0):  # each once the last cool-down is over; capped
        now[0] += 10
        assert pool.failed(2) == expect


def test_max_concurrency_unit_concurrency_and_old_name():
    p = VLMAnnotatorParams(model="m", base_url=["http://127.0.0.1:1/v1", "http://127.0.0.1:2/v1"], views=["image"], concurrency=6)
    assert p.max_concurrency == 6 and p.unit_concurrency() == 6 and p.base_urls == ["http://127.0.0.1:1/v1", "http://127.0.0.1:2/v1"]
    assert VLMAnnotatorParams(backend="transformers", model="m", views=["image"]).unit_concurrency() == 1  # one generate at a time
    with pytest.raises(ValueError, match="distinct server URLs"):
        VLMAnnotatorParams(model="m", base_url=["http://a/v1", "http://a/v1"], views=["image"])
    s = VLMAnnotatorParams(model="m", views=["image"], spawn={"server": "vllm", "count": 3, "port": 9000})
    assert s.base_urls == [f"http://127.0.0.1:{9000 + i}/v1" for i in range(3)]
    with pytest.raises(ValueError, match="leave `base_url` out"):
        VLMAnnotatorParams(model="m", views=["image"], base_url="http://a/v1", spawn={})


def test_failing_servers_move_the_request_on(demo, tmp_path):
    """A dead server (connection refused), a slow one (timeout) and a good one: the request ends
    at the good one; when every server fails, the error names them; a 400 is not retried."""
    dead = f"http://127.0.0.1:{free_port()}/v1"
    with ScriptedServer(lambda b, n: {"sleep": 3, "text": gt_answer(1)}) as slow, ScriptedServer(lambda b, n: {"text": gt_answer(1)}) as good:
        ann = scripted([dead, slow.url, good.url], tmp_path, timeout_s=0.5, max_retries=2)
        rec = annotate(ann, demo, 1)
        assert rec.validation["ok"] and slow.count == 1 and good.count == 1 and ann.counter.failed == 0
    with ScriptedServer(lambda b, n: {"status": 500}) as a, ScriptedServer(lambda b, n: {"status": 502}) as b:
        with pytest.raises(VLMRequestError, match=r"HTTP 50[02] after 3 retries.*servers tried: .*" + str(a.url.split(":")[-1].split("/")[0])):
            annotate(scripted([a.url, b.url], tmp_path / "c2", max_retries=3), demo, 1)
        assert a.count == 2 and b.count == 2  # alternating
    with ScriptedServer(lambda b, n: {"status": 400}) as bad, ScriptedServer(lambda b, n: {"text": gt_answer(1)}) as other:
        with pytest.raises(VLMRequestError, match="HTTP 400"):
            annotate(scripted([bad.url, other.url], tmp_path / "c3"), demo, 1)
        assert bad.count == 1 and other.count == 0  # the request itself is wrong: no other server is asked


def test_units_side_by_side_over_several_servers_same_bytes(tmp_path):
    """The annotate stage with 4 units at once (the engine's threads for unit_concurrency())
    over 4 servers, one answering 503 to its first 3 requests, writes the same annotation
    bytes as one unit at a time against one server: no episode lost, none mixed up."""
    from focal_prep.engine import build_plan, run_plan

    from .vlm_servers import valid_answer

    both = threading.Event()  # requests wait (up to 20 s) until 2 are in flight at once: proves overlap
    live = [0]
    lock = threading.Lock()

    def script(fail_first):
        def answer(body, n):
            if n < fail_first:
                return {"status": 503}
            with lock:
                live[0] += 1
                if live[0] >= 2:
                    both.set()
            both.wait(20)
            with lock:
                live[0] -= 1
            return {"text": valid_answer(body)}
        return answer

    vlm = {"model": "scripted", "views": ["image", "wrist_image"], "tile_size": 48, "max_retries": 3, "timeout_s": 30}
    with ScriptedServer(lambda b, n: {"text": valid_answer(b)}) as one:
        serial = write_config(tmp_path / "serial", {**vlm, "base_url": one.url, "max_concurrency": 1})
        plan = build_plan(load_run_config(serial), until="annotate")
        assert plan.spec("annotate").resources.concurrency == 1
        rep = run_plan(plan, progress=False)
        assert rep.ok, rep.describe()
        assert one.peak == 1
    servers = [ScriptedServer(script(3 if i == 0 else 0)) for i in range(4)]
    for srv in servers:
        srv.__enter__()
    try:
        pooled = write_config(tmp_path / "pooled", {**vlm, "base_url": [s.url for s in servers], "max_concurrency": 4})
        plan = build_plan(load_run_config(pooled), until="annotate")
        assert plan.spec("annotate").resources.concurrency == 4  # unit_concurrency() reached the engine
        rep = run_plan(plan, progress=False)
    finally:
        for srv in servers:
            srv.__exit__(None, None, None)
    assert rep.ok and not rep.failures, rep.describe()
    assert both.is_set() and sum(s.peak for s in servers) >= 2  # requests were in flight at once
    assert servers[0].failed >= 1 and all(s.count - s.failed >= 1 for s in servers[1:])  # 503s moved on; every other server answered
    assert sum(s.count - s.failed for s in servers) == 4  # one answer per episode (all valid: no re-prompt)

    def records(path):
        root = path.parent / "out" / "cache" / "annotate"
        return {d.name: next(d.iterdir()).joinpath("annotation.json").read_bytes() for d in sorted(root.iterdir())}

    a, b = records(serial), records(pooled)
    assert len(a) == 4 and a == b


# ----------------------------------------------------------------------------- spawn


def _spawn(port: int, count: int, pid_dir: Path, latency: float = 0.0, **over) -> dict:
    """`spawn:` of ``count`` scripted servers (python -m tests.vlm_servers), each writing its pid."""
    return {"server": "command", "count": count, "port": port, "startup_timeout_s": 60,
            "command": [sys.executable, "-m", "tests.vlm_servers", "--port", "{port}", "--model", "{model}", "--latency", str(latency), "--pid-dir", str(pid_dir)],
            "env": {"PYTHONPATH": str(REPO)}, **over}


def _model_folder(tmp: Path) -> Path:
    d = tmp / "served-model"
    d.mkdir(parents=True, exist_ok=True)
    (d / "config.json").write_text("{}\n")
    return d


def _pids(pid_dir: Path) -> list[int]:
    return sorted(int(p.name) for p in pid_dir.iterdir()) if pid_dir.exists() else []


def _gone(pids: list[int], within_s: float = 20.0) -> bool:
    from focal_prep.atomic import pid_alive

    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        if not any(pid_alive(p) and _not_zombie(p) for p in pids):
            return True
        time.sleep(0.1)
    return False


def _not_zombie(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


@pytest.fixture()
def cli_main():
    import logging

    from focal_prep.cli import main

    lg = logging.getLogger("focal_prep")
    saved = (list(lg.handlers), lg.level, lg.propagate)
    yield main
    lg.handlers[:], lg.level, lg.propagate = saved


def test_spawn_through_the_cli_serves_the_run_and_stops(tmp_path, cli_main):
    """`focal-prep run --stage annotate` starts 2 servers, sends the episodes' requests to both,
    and stops them after the annotate stage; a second run (all cached) starts none."""
    pid_dir, port = tmp_path / "pids", free_ports(2)
    path = write_config(tmp_path, {"model": str(_model_folder(tmp_path)), "views": ["image"], "tile_size": 48,
                                   "spawn": _spawn(port, 2, pid_dir), "max_concurrency": 2})
    assert cli_main(["-q", "run", str(path), "--stage", "annotate", "--episodes", "0-3"]) == 0
    pids = _pids(pid_dir)
    assert len(pids) == 2 and _gone(pids)
    logs = sorted((tmp_path / "out" / "logs" / "vlm_servers").glob("server-*.log"))
    assert [p.name for p in logs] == ["server-0.log", "server-1.log"] and "tests.vlm_servers" in logs[0].read_text()
    recs = [json.loads(p.read_text()) for p in (tmp_path / "out" / "cache" / "annotate").rglob("annotation.json")]
    assert len(recs) == 4 and all(r["validation"]["ok"] for r in recs)
    ident = recs[0]["annotator"]
    assert ident["backend"] == "openai" and ident["server"] == "command" and ident["model"] == "served-model" and len(ident["checkpoint_sha256"]) == 64
    for p in pids:
        (pid_dir / str(p)).unlink()
    assert cli_main(["-q", "run", str(path), "--stage", "annotate", "--episodes", "0-3"]) == 0
    assert _pids(pid_dir) == []  # nothing to annotate: no server started


def test_spawn_stops_servers_on_ctrl_c(tmp_path, cli_main):
    pid_dir, port = tmp_path / "pids", free_ports(2)
    path = write_config(tmp_path, {"model": str(_model_folder(tmp_path)), "views": ["image"], "tile_size": 48,
                                   "spawn": _spawn(port, 2, pid_dir, latency=30.0), "max_concurrency": 2})
    main_thread = threading.main_thread().ident

    def interrupt_once_serving():
        deadline = time.monotonic() + 60
        while len(_pids(pid_dir)) < 2 or not (tmp_path / "out" / "cache" / "annotate").exists():
            if time.monotonic() > deadline:
                return
            time.sleep(0.1)
        time.sleep(0.5)  # a request is out (30 s latency)
        signal.pthread_kill(main_thread, signal.SIGINT)

    t = threading.Thread(target=interrupt_once_serving, daemon=True)
    t.start()
    t0 = time.monotonic()
    assert cli_main(["-q", "run", str(path), "--stage", "annotate"]) == 130
    assert time.monotonic() - t0 < 30  # stopped, not answered
    pids = _pids(pid_dir)
    assert len(pids) == 2 and _gone(pids)


def test_spawn_servers_die_with_a_killed_run(tmp_path):
    """SIGKILL to the process that spawned them (no cleanup can run): the kernel's parent-death
    signal stops the servers."""
    pid_dir, port = tmp_path / "pids", free_ports(2)
    spawn = _spawn(port, 2, pid_dir)
    code = (
        "import sys, time, json\n"
        "from pathlib import Path\n"
        "from focal_prep.annotators.vlm_spawn import SpawnedServers\n"
        "from focal_prep.config import VLMSpawnParams\n"
        f"s = SpawnedServers(VLMSpawnParams(**json.loads({json.dumps(json.dumps(spawn))})), Path({str(_model_folder(tmp_path))!r}), Path({str(tmp_path / 'logs')!r}))\n"
        "s.start(); s.wait_ready(); print('ready', flush=True); time.sleep(120)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        assert proc.stdout.readline().strip() == "ready"
        pids = _pids(pid_dir)
        assert len(pids) == 2
        proc.kill()
        proc.wait()
        assert _gone(pids), "servers outlived the killed run"
    finally:
        if proc.poll() is None:
            proc.kill()


def test_spawn_checked_at_plan_time_and_start_errors_named(tmp_path):
    from focal_prep.annotators.vlm_spawn import SpawnedServers, server_commands
    from focal_prep.config import VLMSpawnParams
    from focal_prep.engine import build_plan

    model = _model_folder(tmp_path)
    # command lines: requests name the model by its folder
    vllm = VLMSpawnParams(server="vllm", count=2, port=8100, executable=sys.executable, args=["--max-model-len", "8192"])
    assert server_commands(vllm, model)[1] == [sys.executable, "serve", str(model), "--host", "127.0.0.1", "--port", "8101",
                                                "--served-model-name", str(model), "--max-model-len", "8192"]
    tf = VLMSpawnParams(server="transformers", port=8200, executable=sys.executable)
    assert server_commands(tf, model)[0][:6] == [sys.executable, "serve", str(model), "--host", "127.0.0.1", "--port"]
    # plan time: the program, the model folder, the GPUs
    for spawn, err in [({"server": "vllm", "executable": "/nonexistent/vllm"}, "server program '/nonexistent/vllm' is not found"),
                       ({"server": "vllm", "executable": sys.executable, "gpus_per_server": 64}, "need 64 GPUs")]:
        path = write_config(tmp_path / err[:6].replace(" ", "_"), {"model": str(model), "views": ["image"], "spawn": spawn})
        with pytest.raises(ConfigError, match=err):
            build_plan(load_run_config(path), until="annotate")
    path = write_config(tmp_path / "nofolder", {"model": "missing-model", "views": ["image"], "spawn": {"server": "vllm", "executable": sys.executable}})
    with pytest.raises(ConfigError, match="missing-model is not a local model folder"):
        build_plan(load_run_config(path), until="annotate")
    # start: a port in use, a server that exits
    with ScriptedServer(lambda b, n: {"text": "{}"}) as other:
        busy = int(other.url.split(":")[-1].split("/")[0])
        with pytest.raises(ConfigError, match=rf"port\(s\) \[{busy}\] are in use"):
            SpawnedServers(VLMSpawnParams(server="command", port=busy, command=[sys.executable, "-c", "pass"]), model, tmp_path / "l1").start()
    crash = VLMSpawnParams(server="command", port=free_port(), command=[sys.executable, "-c", "print('no GPU for me'); raise SystemExit(3)"])
    with pytest.raises(ConfigError, match=r"(?s)server 0 .* exited with code 3 while starting.*no GPU for me"):
        with SpawnedServers(crash, model, tmp_path / "l2"):
            pass


# ----------------------------------------------------------------------------- only the sampled frames


def _random_indices(rng, length: int) -> list[list[int]]:
    from focal_prep.annotators.contact_sheet import sample_frame_indices

    return [sample_frame_indices(length, 10, 2, 48), [length - 1, 0, 3, 3], sorted(rng.choice(length, size=min(5, length), replace=False).tolist()),
            [length // 2], list(range(length))]


@pytest.mark.parametrize("layout", ["v3.0-video", "v2.0-embedded"])
def test_sampled_decode_is_the_whole_decodes_rows(layout, request):
    from focal_prep.errors import DataError
    from focal_prep.sources import open_source

    root = REPO / "demo" / "robosuite" / "dataset" if layout == "v3.0-video" else request.getfixturevalue("v20_dataset")
    src = open_source(root)
    rng = np.random.default_rng(0)
    eps = src.episodes()
    for ep in eps[:3]:
        for view in ep.cameras:
            full = src.frames(ep, view)
            for idx in _random_indices(rng, ep.length):
                assert np.array_equal(src.frames(ep, view, indices=idx), full[idx]), (ep.episode_index, view, idx)
    with pytest.raises(DataError, match=rf"frame {eps[0].length} is outside the episode"):
        src.frames(eps[0], next(iter(eps[0].cameras)), indices=[0, eps[0].length])


def test_contact_sheets_byte_identical_to_whole_episode_decode(demo, tmp_path):
    """The sheets the annotator sends (sampled frames only) equal those made from the whole
    decoded episode (the former path); the request PNG decodes to the same pixels."""
    import io

    from PIL import Image

    from focal_prep.annotators.contact_sheet import make_tiles, pack_sheets, png_bytes, request_png_bytes

    cfg, src, eps = demo
    ann = scripted("http://127.0.0.1:9/v1", tmp_path, views=["image", "wrist_image"], tile_size=96, tiles_per_sheet=6)
    for ep in eps.values():
        frames = ann.sampled_frames(ep)
        _, sheets = ann.contact_sheets(src, ep, frames)
        before = pack_sheets(make_tiles({v: src.frames(ep, v) for v in ("image", "wrist_image")}, frames, 96), 6, 4)
        assert len(sheets) == len(before) >= 2 and [png_bytes(a) for a in sheets] == [png_bytes(b) for b in before]
        for sh in sheets:
            back = Image.open(io.BytesIO(request_png_bytes(sh)))
            assert back.size == sh.size and back.convert("RGB").tobytes() == sh.tobytes()
