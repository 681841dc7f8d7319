"""The review page's HTTP side: a Starlette app served by uvicorn.

Routes (JSON unless said; every path parameter is an episode index, a view name from the run
config or a frame number, checked against the dataset: no request string is ever joined into
a file path, and ``/static`` is Starlette's ``StaticFiles``, which refuses paths outside its
folder)::

    GET  /                                   the page (static/index.html)
    GET  /api/summary                        episode list, counts, QA totals
    GET  /api/episodes/{ep}                  one episode: annotation, review entry and version, ground truth, gripper events, masks
    GET  /api/episodes/{ep}/frames/{view}/{t}.jpg    one frame of the strip (JPEG)
    GET  /api/episodes/{ep}/strip/{view}     the strip's index (byte offsets)
    GET  /api/episodes/{ep}/strip/{view}/data        the whole strip (JPEGs end to end)
    GET  /api/episodes/{ep}/masks/{view}     the entities' mask planes (bit-packed bytes)
    GET  /api/episodes/{ep}/plan             the dry-run plan for the episode and the dataset
    POST /api/episodes/{ep}/decision         {decision, starts?, entities?, note?, base_version}: 200, 400, 409 when stale
    POST /api/episodes/{ep}/run              start `focal-prep run CONFIG --episodes ep`
    GET  /api/jobs/{id}                      that run's state and report

The guard (``Guard``) sits in front of everything: without a token the server listens on a
loopback address only and answers only requests whose Host header names it (a page on another
site cannot reach it through DNS rebinding); with a token every request must carry it (the
``Authorization: Bearer`` header, or the cookie the page gets from the printed ``/?token=``
link). Requests that change something must be JSON from the page's own origin (no cross-site
form posts), and every response forbids framing and foreign scripts.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import os
import socket
import sys
from http.cookies import SimpleCookie
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs

from ..errors import ConfigError, FocalPrepError
from .session import Busy, NotFound, RequestError, ReviewSession, StaleDecision

STATIC = Path(__file__).resolve().parent / "static"
TOKEN_ENV = "FOCAL_PREP_REVIEW_TOKEN"
MIN_TOKEN = 12
STRIP_MEDIA_TYPE = "application/vnd.focal-prep.jpeg-strip"  # JPEGs end to end (media.Strip)
SECURITY_HEADERS = [
    (b"content-security-policy", b"default-src 'self'; img-src 'self' blob: data:; style-src 'self'; script-src 'self'; "
                                 b"connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'self'"),
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"no-referrer"),
    (b"cache-control", b"no-store"),
]


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_bind(host: str, token: str | None) -> None:
    """Before anything is loaded: another address than loopback needs a token."""
    if not is_loopback(host) and not token:
        raise ConfigError(f"--host {host} is not a loopback address: anyone who can reach it could read the dataset and write decisions, "
                          f"so it needs --token T (or ${TOKEN_ENV}); every request must then carry it")
    if token is not None and len(token) < MIN_TOKEN:
        raise ConfigError(f"--token must be at least {MIN_TOKEN} characters (e.g. python -c 'import secrets; print(secrets.token_urlsafe())')")


class Guard:
    """ASGI middleware: Host check (no token), token check (token), JSON-only same-origin
    writes, security headers on every response."""

    def __init__(self, app: Any, token: str | None, cookie: str) -> None:
        self.app, self.token, self.cookie = app, token, cookie

    def _host_ok(self, host: str) -> bool:
        """Without a token, only a loopback name may be in the Host header (any port: an ssh
        tunnel forwards another one); a page served from another name (DNS rebinding) is refused."""
        if self.token is not None:
            return True
        name = host.rsplit(":", 1)[0] if not host.endswith("]") else host
        return name.strip("[]") in ("127.0.0.1", "localhost", "::1")

    def _token_ok(self, given: str | None) -> bool:
        return given is not None and self.token is not None and hmac.compare_digest(given.encode(), self.token.encode())

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        host = headers.get("host", "")
        if not self._host_ok(host):
            return await _plain(send, 403, f"unexpected Host header {host!r}: open the page at the address focal-prep review printed")
        if self.token is not None:
            query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
            if scope["path"] == "/" and "token" in query:  # the printed link: keep the token in a cookie, drop it from the address bar
                if not self._token_ok(query["token"][0]):
                    return await _plain(send, 401, "wrong token")
                cookie = f"{self.cookie}={self.token}; Path=/; HttpOnly; SameSite=Strict"
                return await _plain(send, 303, "see /", [(b"location", b"/"), (b"set-cookie", cookie.encode())])
            auth = headers.get("authorization", "")
            given = auth[7:] if auth.lower().startswith("bearer ") else None
            if given is None and "cookie" in headers:
                jar = SimpleCookie()
                try:
                    jar.load(headers["cookie"])
                except Exception:  # noqa: BLE001 - a malformed cookie header is just no token
                    jar = SimpleCookie()
                given = jar[self.cookie].value if self.cookie in jar else None
            if not self._token_ok(given):
                return await _plain(send, 401, "this server needs its token: open the /?token=... link focal-prep review printed, "
                                               "or send the header 'Authorization: Bearer <token>'")
        if scope["method"] not in ("GET", "HEAD"):
            if not headers.get("content-type", "").startswith("application/json"):
                return await _plain(send, 415, "send JSON (Content-Type: application/json)")
            origin = headers.get("origin")
            if origin is not None and origin not in (f"http://{host}", f"https://{host}"):
                return await _plain(send, 403, f"cross-origin request from {origin!r} refused")

        async def send_with_headers(message: dict) -> None:
            if message["type"] == "http.response.start":
                have = {k.lower() for k, _ in message.get("headers", [])}
                message = {**message, "headers": [*message.get("headers", []), *[(k, v) for k, v in SECURITY_HEADERS if k not in have]]}
            await send(message)

        return await self.app(scope, receive, send_with_headers)


async def _plain(send: Any, status: int, text: str, extra: list[tuple[bytes, bytes]] | None = None) -> None:
    body = (text + "\n").encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"text/plain; charset=utf-8"), (b"content-length", str(len(body)).encode()), *SECURITY_HEADERS, *(extra or [])]})
    await send({"type": "http.response.body", "body": body})


def create_app(session: ReviewSession, token: str | None = None, port: int = 0) -> Any:
    from starlette.applications import Starlette
    from starlette.concurrency import run_in_threadpool
    from starlette.middleware import Middleware
    from starlette.middleware.gzip import GZipMiddleware
    from starlette.requests import Request
    from starlette.responses import FileResponse, JSONResponse, Response
    from starlette.routing import Mount, Route
    from starlette.staticfiles import StaticFiles

    def ep_of(request: Request) -> int:
        return int(request.path_params["ep"])

    def index(request: Request) -> Response:
        return FileResponse(STATIC / "index.html", media_type="text/html")

    def summary(request: Request) -> Response:
        return JSONResponse(session.summary())

    def episode(request: Request) -> Response:
        return JSONResponse(session.detail(ep_of(request)))

    def frame(request: Request) -> Response:
        strip = session.strip(ep_of(request), request.path_params["view"])
        t = int(request.path_params["t"])
        if not 0 <= t < strip.frames:
            raise NotFound(f"episode {ep_of(request)} has frames 0..{strip.frames - 1}, not {t}")
        return Response(strip.frame(t), media_type="image/jpeg", headers={"cache-control": "private, max-age=3600"})

    def strip_index(request: Request) -> Response:
        return JSONResponse(session.strip(ep_of(request), request.path_params["view"]).index())

    def strip_data(request: Request) -> Response:
        return Response(session.strip(ep_of(request), request.path_params["view"]).data, media_type=STRIP_MEDIA_TYPE)

    def masks(request: Request) -> Response:
        return Response(session.masks(ep_of(request), request.path_params["view"]), media_type="application/octet-stream")

    def plan(request: Request) -> Response:
        return JSONResponse(session.episode_plan(ep_of(request)))

    async def decision(request: Request) -> Response:
        body = await _json_body(request)
        return JSONResponse(await run_in_threadpool(session.decide, ep_of(request), body))

    async def run(request: Request) -> Response:
        await _json_body(request)
        return JSONResponse(await run_in_threadpool(session.runs.start, ep_of(request)))

    def job(request: Request) -> Response:
        return JSONResponse(session.runs.get(int(request.path_params["job"])))

    def error(status: int):
        def handler(request: Request, exc: Exception) -> Response:
            extra = {"current": exc.current, "current_version": exc.current_version} if isinstance(exc, StaleDecision) else {}
            return JSONResponse({"error": str(exc), "kind": type(exc).__name__, **extra}, status_code=status)
        return handler

    routes = [
        Route("/", index),
        Route("/favicon.ico", lambda request: Response(status_code=204)),
        Route("/api/summary", summary),
        Route("/api/episodes/{ep:int}", episode),
        Route("/api/episodes/{ep:int}/frames/{view}/{t:int}.jpg", frame),
        Route("/api/episodes/{ep:int}/strip/{view}", strip_index),
        Route("/api/episodes/{ep:int}/strip/{view}/data", strip_data),
        Route("/api/episodes/{ep:int}/masks/{view}", masks),
        Route("/api/episodes/{ep:int}/plan", plan),
        Route("/api/episodes/{ep:int}/decision", decision, methods=["POST"]),
        Route("/api/episodes/{ep:int}/run", run, methods=["POST"]),
        Route("/api/jobs/{job:int}", job),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ]
    handlers = {StaleDecision: error(409), Busy: error(409), NotFound: error(404), RequestError: error(400), FocalPrepError: error(400)}
    gzip = Middleware(GZipMiddleware, minimum_size=1024, exclude_content_types=("image/jpeg", STRIP_MEDIA_TYPE))  # JPEGs are compressed already
    app = Starlette(routes=routes, middleware=[gzip], exception_handlers=handlers)
    return Guard(app, token, cookie=f"focal_prep_review_{port}")


async def _json_body(request: Any) -> dict[str, Any]:
    try:
        body = json.loads(await request.body() or b"{}")
    except ValueError as e:
        raise RequestError(f"the request body is not JSON: {e}") from None
    if not isinstance(body, dict):
        raise RequestError("the request body must be a JSON object")
    return body


def listen(host: str, port: int) -> socket.socket:
    """The listening socket, bound here so that a busy port is a clear error (and port 0 a
    free one)."""
    family = socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host.strip("[]"), port))
    except OSError as e:
        sock.close()
        raise ConfigError(f"--host {host} --port {port}: cannot listen there ({e.strerror or e}); pick another --port (0: any free one)") from None
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


def serve(cfg: Any, host: str = "127.0.0.1", port: int = 8765, token: str | None = None, ground_truth: Path | None = None,
          tolerance: int = 3, verbose: bool = False) -> int:
    import uvicorn

    token = token or os.environ.get(TOKEN_ENV) or None
    check_bind(host, token)
    session = ReviewSession(cfg, ground_truth=ground_truth, tolerance=tolerance)
    session.plan()  # the first plan reads every episode's fingerprint: before the URL is printed
    sock = listen(host, port)
    port = sock.getsockname()[1]
    app = create_app(session, token=token, port=port)
    shown = host if is_loopback(host) or host not in ("0.0.0.0", "::") else socket.gethostname()
    url = f"http://{'[' + shown.strip('[]') + ']' if ':' in shown else shown}:{port}/"
    print(f"focal-prep review: {len(session.episodes)} episodes of {cfg.source_path}; decisions go to {session.review_path}")
    print(f"serving {url + ('?token=' + token if token else '')}  (Ctrl-C to stop)", flush=True)
    config = uvicorn.Config(app, log_level="info" if verbose else "warning", access_log=verbose, server_header=False, proxy_headers=False,
                            timeout_graceful_shutdown=2)
    server = uvicorn.Server(config)
    try:
        server.run(sockets=[sock])
    except KeyboardInterrupt:
        pass
    finally:
        sock.close()
    print("focal-prep review: stopped", file=sys.stderr)
    return 0
