"""Loopback servers for the VLM annotator's tests and benchmark (127.0.0.1 only, bounded).

- ``ScriptedServer``: an OpenAI-compatible ``/v1/chat/completions`` answering from a script
  (JSON text, an HTTP status, a delay), recording every request body it received and the
  most requests it held at once.
- ``valid_answer(body)``: a valid answer to any annotate request (evenly spaced starts, the
  first vocabulary entity), read from the request's own schema and prompt.
- As a program (``python -m tests.vlm_servers --port P --latency 1 --fail-first 3``): one
  scripted server answering ``valid_answer`` after a fixed latency, the first N requests with
  503: the benchmark's servers and ``spawn: {server: command}``'s in the tests, in processes
  of their own (their CPU is not the annotator's).
- ``transformers_serve``: a real ``transformers serve`` process for a local model folder
  (started through the annotator's own ``spawn`` code).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import socket
import threading
import time
import urllib.request
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any, Callable


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_ports(n: int) -> int:
    """The first of ``n`` consecutive free loopback ports (spawn's port, port+1, ...)."""
    import random

    for _ in range(200):
        first = random.randrange(20000, 60000 - n)
        socks = []
        try:
            for p in range(first, first + n):
                s = socket.socket()
                socks.append(s)
                s.bind(("127.0.0.1", p))
            return first
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no {n} consecutive free ports")


def stats(url: str) -> dict[str, int]:
    """A scripted server's counts: requests, peak (most at once), failed (answered with an error)."""
    with urllib.request.urlopen(f"{url}/stats", timeout=5) as r:
        return json.loads(r.read())


class ScriptedServer:
    """``script(body, n) -> reply`` for the n-th request (0-based); a reply is
    {"text": str} (200 with that message content), {"status": int} (an error),
    {"sleep": s, ...} (wait first). ``models`` are the served names; another name gets 404."""

    def __init__(self, script: Callable[[dict[str, Any], int], dict[str, Any]], models: tuple[str, ...] = ("scripted",), port: int = 0) -> None:
        self.script, self.models = script, models
        self.bodies: list[dict[str, Any]] = []
        self.live = self.peak = self.failed = 0  # requests being answered now / at most at once / answered with an error
        self._lock = threading.Lock()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *a):  # quiet
                pass

            def _send(self, code: int, obj: Any) -> None:
                data = json.dumps(obj).encode()
                try:
                    self.send_response(code)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):  # the client gave up (timeout test)
                    pass

            def do_GET(self):
                if self.path.rstrip("/").endswith("/stats"):  # the tests' and benchmark's view of the load
                    with outer._lock:
                        return self._send(200, {"requests": len(outer.bodies), "peak": outer.peak, "failed": outer.failed})
                if self.path.rstrip("/").endswith("/models"):
                    self._send(200, {"object": "list", "data": [{"id": m, "object": "model", "owned_by": "test", "created": 0} for m in outer.models]})
                else:
                    self._send(404, {"error": {"message": "not found"}})

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers.get("Content-Length", 0))))
                with outer._lock:
                    n = len(outer.bodies)
                    outer.bodies.append(body)
                if body.get("model") not in outer.models:
                    return self._send(404, {"error": {"message": f"model {body.get('model')!r} not found", "type": "not_found"}})
                with outer._lock:
                    outer.live += 1
                    outer.peak = max(outer.peak, outer.live)
                try:
                    reply = outer.script(body, n)
                    if reply.get("sleep"):
                        time.sleep(reply["sleep"])
                finally:
                    with outer._lock:
                        outer.live -= 1
                if "status" in reply:
                    with outer._lock:
                        outer.failed += 1
                    return self._send(reply["status"], {"error": {"message": f"scripted {reply['status']}"}})
                self._send(200, {"id": f"c{n}", "object": "chat.completion", "created": 0, "model": body["model"],
                                 "choices": [{"index": 0, "finish_reason": "stop", "message": {"role": "assistant", "content": reply["text"]}}],
                                 "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2}})

        self.httpd = ThreadingHTTPServer(("127.0.0.1", port), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    @property
    def count(self) -> int:
        return len(self.bodies)

    def __enter__(self) -> "ScriptedServer":
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


class TransformersServe:
    """A ``transformers serve`` process on 127.0.0.1 with ``model_dir`` preloaded, started by
    the annotator's ``spawn`` code (``SpawnedServers``, server: transformers). ``start()``
    returns at once (the server loads while other work runs); ``wait()`` blocks until it answers
    and returns the base URL. ``stop()`` ends its process group."""

    def __init__(self, model_dir: Path, log: Path | None = None, startup_timeout_s: float = 180.0) -> None:
        from focal_prep.annotators.vlm_spawn import SpawnedServers
        from focal_prep.config import VLMSpawnParams

        self.model_dir, self.log = Path(model_dir), log
        self.port = free_port()
        spawn = VLMSpawnParams(server="transformers", port=self.port, args=["--device", "cpu", "--log-level", "warning"],
                               env={"HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}, startup_timeout_s=startup_timeout_s)
        log_dir = Path(log).parent if log else Path(os.environ.get("TMPDIR", "/tmp")) / f"transformers-serve-{self.port}"
        self.servers = SpawnedServers(spawn, self.model_dir, log_dir)
        self.url = self.servers.urls[0]
        self.startup_s: float | None = None

    def start(self) -> "TransformersServe":
        self.servers.start()
        return self

    def wait(self) -> str:
        if self.startup_s is None:
            self.servers.wait_ready(poll_s=0.25)
            self.startup_s = self.servers.startup_s
        return self.url

    def stop(self) -> None:
        self.servers.stop()


@contextlib.contextmanager
def transformers_serve(model_dir: Path, log: Path | None = None):
    """Context manager: (base_url, startup seconds) of a started and healthy server."""
    srv = TransformersServe(model_dir, log).start()
    try:
        url = srv.wait()
        yield url, srv.startup_s
    finally:
        srv.stop()


# ----------------------------------------------------------------------------- valid answers


def valid_answer(body: dict[str, Any]) -> str:
    """A valid answer to an annotate request: n items with evenly spaced starts over the
    episode and the vocabulary's first entity, n and the vocabulary read from the schema in
    the request (``response_format``, else the one printed in the prompt)."""
    schema = (body.get("response_format") or {}).get("json_schema", {}).get("schema")
    text = body["messages"][0]["content"][-1]["text"]
    if schema is None:
        schema = json.loads(text[text.index("matching this schema:") + len("matching this schema:"):].strip())
    n = schema["properties"]["subtasks"]["maxItems"]
    ent = schema["properties"]["subtasks"]["items"]["properties"]["entities"]["items"]
    last = int(re.search(r"frames 0 to (\d+);", text).group(1))
    name = ent["enum"][0] if "enum" in ent else "object"
    return json.dumps({"subtasks": [{"index": i, "start": round(i * (last + 1) / n), "entities": [name]} for i in range(n)]})


def main(argv: list[str] | None = None) -> None:
    """One scripted server until SIGTERM (see the module docstring)."""
    import argparse
    import signal

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--model", action="append", default=None, help="served model name (repeatable; default: scripted)")
    ap.add_argument("--latency", type=float, default=0.0, help="seconds before each answer")
    ap.add_argument("--fail-first", type=int, default=0, help="answer the first N requests with --fail-status")
    ap.add_argument("--fail-status", type=int, default=503)
    ap.add_argument("--pid-dir", help="write <pid> here while running (tests check that it is stopped)")
    args = ap.parse_args(argv)

    def script(body: dict[str, Any], n: int) -> dict[str, Any]:
        if n < args.fail_first:
            return {"status": args.fail_status}
        return {"sleep": args.latency, "text": valid_answer(body)}

    srv = ScriptedServer(script, models=tuple(args.model or ["scripted"]), port=args.port)
    if args.pid_dir:
        Path(args.pid_dir).mkdir(parents=True, exist_ok=True)
        (Path(args.pid_dir) / str(os.getpid())).write_text(str(args.port))
    signal.signal(signal.SIGTERM, lambda *a: (_ for _ in ()).throw(SystemExit(0)))
    print(f"scripted server on {srv.url}", flush=True)
    try:
        srv.httpd.serve_forever()
    finally:
        srv.httpd.server_close()


if __name__ == "__main__":
    main()
