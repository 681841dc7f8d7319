"""``spawn:``: the VLM servers ``focal-prep run`` starts for the annotate stage, and stops.

``stages.annotate.spawn: {server: vllm, count: 4, port: 8000}`` starts ``vllm serve MODEL``
(or ``transformers serve``, or any ``command``) ``count`` times on this machine's loopback,
server i on 127.0.0.1:port+i, each in its own process group with its log in
``<output_root>/logs/vlm_servers/server-<i>.log``; waits until every one answers
``GET /v1/models``; runs the plan; and stops them all (SIGTERM to the group, SIGKILL after a
grace period) as soon as the annotate stage has no units left, so the GPUs they hold are free
for the teachers of the same run. No server outlives the run:

- the run ends, fails, or is interrupted (Ctrl-C): the context manager's exit stops them;
- the run is killed (SIGKILL, out of memory): on Linux each server is started with
  ``PR_SET_PDEATHSIG`` = SIGTERM, so the kernel tells it when the process that started it dies
  (vLLM then stops its engine processes itself).

The annotator's requests go to the same addresses (``VLMAnnotatorParams.base_urls``), so
worker processes need nothing from the driver. Servers are started only when the plan runs
annotate units; an answer they give is cached like any other.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any, Callable, Iterator

from ..errors import ConfigError

LOG_TAIL_LINES = 20


def executable(spawn: Any) -> str:
    """The server program: ``spawn.executable``, else beside this Python, else on PATH."""
    if spawn.server == "command":
        prog = spawn.command[0]
        found = shutil.which(prog)
        if found is None:
            raise ConfigError(f"stages.annotate.spawn.command: {prog!r} is not an executable file or on PATH")
        return found
    name = spawn.executable or spawn.server
    if spawn.executable is None:
        beside = Path(sys.executable).parent / name
        if beside.is_file():
            return str(beside)
    found = shutil.which(name)
    if found is None:
        hint = " (vLLM usually has its own environment: set spawn.executable to its `vllm`)" if spawn.server == "vllm" else " (pip install 'transformers[serving]')"
        raise ConfigError(f"stages.annotate.spawn: the {spawn.server} server program {name!r} is not found{hint}")
    return found


def server_commands(spawn: Any, model_dir: Path) -> list[list[str]]:
    """The command line of each server (127.0.0.1:port+i); requests name the model by its folder."""
    host, model = "127.0.0.1", str(model_dir)
    exe = executable(spawn)
    out = []
    for i in range(spawn.count):
        port = str(spawn.port + i)
        if spawn.server == "vllm":
            cmd = [exe, "serve", model, "--host", host, "--port", port, "--served-model-name", model]
        elif spawn.server == "transformers":
            cmd = [exe, "serve", model, "--host", host, "--port", port]
        else:
            cmd = [exe] + [a.format(host=host, port=port, model=model, index=i) for a in spawn.command[1:]]
        out.append(cmd + list(spawn.args))
    return out


def gpu_assignment(spawn: Any) -> list[str | None]:
    """``CUDA_VISIBLE_DEVICES`` of each server (None: inherit)."""
    if spawn.gpus_per_server is None:
        return [None] * spawn.count
    if spawn.gpus_per_server == 0:
        return [""] * spawn.count
    from ..engine.executors import visible_gpus

    gpus, n = visible_gpus(), spawn.gpus_per_server
    if len(gpus) < n * spawn.count:
        raise ConfigError(f"stages.annotate.spawn: {spawn.count} servers x {n} GPUs need {n * spawn.count} GPUs, this machine shows {len(gpus)} ({gpus})")
    return [",".join(gpus[i * n : (i + 1) * n]) for i in range(spawn.count)]


def port_in_use(port: int) -> bool:
    """Whether something listens on 127.0.0.1:port (SO_REUSEADDR, as servers bind: connections
    of an earlier server still in TIME_WAIT do not count)."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return True
    return False


def _pdeathsig_setter() -> Callable[[], None] | None:
    """A ``preexec_fn`` that asks the kernel for SIGTERM when the starting thread dies (Linux
    PR_SET_PDEATHSIG), or None where there is no such call. libc is looked up here, in the
    parent: between fork and exec the child only calls the resolved function."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    prctl.restype = ctypes.c_int
    return lambda: prctl(1, int(signal.SIGTERM))  # 1: PR_SET_PDEATHSIG


class SpawnedServers:
    """The servers of one ``spawn`` block (see the module docstring). ``start`` launches them,
    ``wait_ready`` blocks until all answer, ``stop`` ends them; as a context manager, all three."""

    def __init__(self, spawn: Any, model_dir: Path, log_dir: Path, stop_timeout_s: float = 30.0) -> None:
        self.spawn, self.model_dir, self.log_dir = spawn, Path(model_dir), Path(log_dir)
        self.stop_timeout_s = stop_timeout_s
        self.urls = [f"http://127.0.0.1:{spawn.port + i}/v1" for i in range(spawn.count)]
        self.procs: list[subprocess.Popen] = []
        self._logs: list[Any] = []
        self.startup_s: float | None = None

    @property
    def pids(self) -> list[int]:
        return [p.pid for p in self.procs]

    def log_path(self, i: int) -> Path:
        return self.log_dir / f"server-{i}.log"

    def start(self) -> "SpawnedServers":
        if not self.model_dir.is_dir():
            raise ConfigError(f"stages.annotate.model: {self.model_dir} is not a local model folder (spawn serves a local folder)")
        cmds = server_commands(self.spawn, self.model_dir)
        gpus = gpu_assignment(self.spawn)
        busy = [self.spawn.port + i for i in range(self.spawn.count) if port_in_use(self.spawn.port + i)]
        if busy:
            raise ConfigError(f"stages.annotate.spawn.port: 127.0.0.1 port(s) {busy} are in use (another server, or one left running?): choose another `port`")
        self.log_dir.mkdir(parents=True, exist_ok=True)
        # the kernel's parent-death signal follows the starting *thread*: only the main one lives as long as the run
        die_with_us = _pdeathsig_setter() if threading.current_thread() is threading.main_thread() else None
        self._t0 = time.perf_counter()
        try:
            for i, cmd in enumerate(cmds):
                env = {**os.environ, **self.spawn.env}
                if gpus[i] is not None:
                    env["CUDA_VISIBLE_DEVICES"] = gpus[i]
                log = open(self.log_path(i), "ab")
                self._logs.append(log)
                log.write(f"--- {time.strftime('%Y-%m-%dT%H:%M:%S')} {' '.join(cmd)}\n".encode())
                log.flush()
                self.procs.append(subprocess.Popen(
                    cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env,
                    start_new_session=True,  # its own process group: Ctrl-C is ours, stop() ends the whole group
                    preexec_fn=die_with_us,
                ))
        except BaseException:
            self.stop()
            raise
        return self

    def _log_tail(self, i: int) -> str:
        try:
            lines = self.log_path(i).read_text(errors="replace").splitlines()[-LOG_TAIL_LINES:]
        except OSError:
            return ""
        return "\n    ".join(["", *lines]) if lines else ""

    def wait_ready(self, poll_s: float = 0.5) -> list[str]:
        """Block until every server answers ``GET /v1/models`` with 200; a server that exits, or
        the startup timeout, is a ConfigError naming it and quoting its log."""
        pending = set(range(len(self.procs)))
        deadline = time.perf_counter() + self.spawn.startup_timeout_s
        while pending:
            for i in sorted(pending):
                rc = self.procs[i].poll()
                if rc is not None:
                    raise ConfigError(f"stages.annotate.spawn: server {i} ({self.urls[i]}) exited with code {rc} while starting; "
                                      f"its log {self.log_path(i)} ends:{self._log_tail(i)}")
                try:
                    with urllib.request.urlopen(f"{self.urls[i]}/models", timeout=2) as r:
                        if r.status == 200:
                            pending.discard(i)
                except (OSError, urllib.error.URLError):
                    pass
            if pending and time.perf_counter() > deadline:
                i = min(pending)
                raise ConfigError(f"stages.annotate.spawn: server {i} ({self.urls[i]}) did not answer within startup_timeout_s="
                                  f"{self.spawn.startup_timeout_s} s; its log {self.log_path(i)} ends:{self._log_tail(i)}")
            if pending:
                time.sleep(poll_s)
        self.startup_s = time.perf_counter() - self._t0
        return self.urls

    def stop(self) -> None:
        """SIGTERM to every server's process group, SIGKILL to those still there after the grace
        period. Safe to call twice."""
        for p in self.procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(p.pid, signal.SIGTERM)
        deadline = time.perf_counter() + self.stop_timeout_s
        for p in self.procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.perf_counter()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        for p in self.procs:  # the group's other members (vLLM's engine processes)
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(p.pid, signal.SIGKILL)
        for log in self._logs:
            log.close()
        self.procs, self._logs = [], []

    def __enter__(self) -> "SpawnedServers":
        self.start()
        try:
            self.wait_ready()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def check_spawn(params: Any, config: Any) -> None:
    """Plan time: the server program exists, the model folder exists, the GPUs suffice."""
    spawn = params.spawn
    model_dir = config.path(Path(params.model)) if config is not None else Path(params.model)
    if not model_dir.is_dir():
        raise ConfigError(f"stages.annotate.model: {model_dir} is not a local model folder (spawn serves a local folder)")
    executable(spawn)
    gpu_assignment(spawn)


class _StopAfterAnnotate:
    """The run's executor, which also stops the servers once the annotate stage has no units
    left (the runner's ``stage_done``), so a GPU they hold is free for the teachers."""

    def __init__(self, inner: Any, servers: SpawnedServers, say: Callable[[str], None]) -> None:
        self._inner, self._servers, self._say = inner, servers, say

    def stage_done(self, name: str) -> None:
        self._inner.stage_done(name)
        if name == "annotate" and self._servers.procs:
            self._servers.stop()
            self._say(f"annotate done: stopped the {self._servers.spawn.count} server(s)")

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


@contextlib.contextmanager
def servers_for_run(plan: Any, executor: Any, notify: Callable[[str], None] | None = None) -> Iterator[Any]:
    """The executor to run ``plan`` with while the block runs: with ``spawn`` and annotate units
    to run, the servers are up (and stopped after annotate's last unit, or when the block
    exits however it exits); otherwise ``executor`` itself."""
    cfg = plan.config
    p = cfg.stages.annotate
    spawn = getattr(p, "spawn", None)
    if spawn is None or "annotate" not in plan.selected or not any(u.status == "run" for u in plan.units["annotate"]):
        yield executor
        return
    servers = SpawnedServers(spawn, cfg.path(Path(p.model)), cfg.path(cfg.output_root) / "logs" / "vlm_servers")
    say = notify or (lambda msg: None)
    say(f"starting {spawn.count} {spawn.server} server(s) on 127.0.0.1:{spawn.port}-{spawn.port + spawn.count - 1} (logs: {servers.log_dir})")
    with servers:
        say(f"{spawn.count} server(s) answered after {servers.startup_s:.1f} s")
        yield _StopAfterAnnotate(executor, servers, say)
