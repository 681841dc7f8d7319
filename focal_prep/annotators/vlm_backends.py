"""Where a VLM answer comes from: one module-level class per backend, same small interface.

``complete(request) -> {"text", "model", "finish_reason"}`` answers one chat request, or raises
``VLMRequestError`` when no answer could be had (after retries). A backend never validates:
the annotator does that for every backend alike. Backends are shared by every annotate unit
of a process (``make_backend``) and are thread-safe: the engine runs up to
``VLMAnnotatorParams.unit_concurrency()`` units of one process at once, in threads.

- ``OpenAIBackend``: any OpenAI-compatible servers (vLLM, SGLang, ``transformers serve``, a
  hosted endpoint) through the ``openai`` client. ``base_url`` may list several servers:
  requests go round-robin (``ServerPool``); a 408/409/429/5xx, a timeout or a connection error
  moves the request to the next server and cools the failing one down (exponential backoff, or
  the server's ``Retry-After``), so a server that is still loading or overloaded costs no
  episode while another answers. At most ``max_concurrency`` requests are in flight per
  process. The API key is read from the environment variable the config *names*; it is never
  logged, hashed or written.
- ``TransformersBackend``: Qwen3-VL (any ``AutoModelForImageTextToText``) in-process from a
  local ``from_pretrained`` folder, built once per worker through ``engine.models.shared_model``;
  one ``generate`` at a time. No constrained decoding: the client-side validation is what
  keeps its answers honest.
"""

from __future__ import annotations

import base64
import logging
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from ..errors import ConfigError, FocalPrepError

if TYPE_CHECKING:
    from PIL import Image

    from ..config import VLMAnnotatorParams

log = logging.getLogger("focal_prep")


class VLMRequestError(FocalPrepError):
    """No answer after retries (unreachable server, unknown model, HTTP error, timeout).

    Deliberately not a ``DataError``: the episode is fine, the request failed, so the unit fails
    (and is retried by the next run) instead of being cached as an excluded episode. Transient
    (the servers' state), except a 404 (unknown model) or another 4xx, which is the config's."""


class Sheets:
    """An episode's contact sheets: rendered on first use (an answer from the cache needs none)
    and PNG-encoded once for all the requests about that episode (a re-prompt sends them again)."""

    def __init__(self, render: "Callable[[], list[Image.Image]] | list[Image.Image]") -> None:
        self._render = render if callable(render) else (lambda: render)
        self._images: list["Image.Image"] | None = None
        self._uris: list[str] | None = None

    @property
    def images(self) -> list["Image.Image"]:
        if self._images is None:
            self._images = list(self._render())
        return self._images

    def data_uris(self) -> list[str]:
        if self._uris is None:
            from .contact_sheet import request_png_bytes

            self._uris = ["data:image/png;base64," + base64.b64encode(request_png_bytes(im)).decode() for im in self.images]
        return self._uris


@dataclass
class ChatRequest:
    """One request: contact sheets, the prompt text, and for a re-prompt the earlier turns."""

    sheets: Sheets
    text: str
    schema: dict[str, Any]
    followups: list[tuple[str, str]] = field(default_factory=list)  # (assistant answer, user correction)

    def __post_init__(self) -> None:
        if not isinstance(self.sheets, Sheets):
            self.sheets = Sheets(self.sheets)

    @property
    def images(self) -> list["Image.Image"]:
        return self.sheets.images


def _missing_extra(module: str) -> ConfigError:
    from ..components import missing_extra_error
    from ..config import ANNOTATORS

    return missing_extra_error("stages.annotate.backend", ANNOTATORS, "vlm", [module])


def retryable_status(code: int) -> bool:
    """Statuses worth asking again (elsewhere): timeout, conflict, rate limit, server errors."""
    return code in (408, 409, 429) or code >= 500


class ServerPool:
    """Which server the next attempt goes to: round-robin over the servers, skipping those
    cooling down after a failure and preferring those this request has not tried yet. A
    failure cools its server for ``base_delay_s * 2**(failures in a row - 1)`` seconds (at most
    ``max_delay_s``), or for the ``Retry-After`` the server sent; when every server is cooling,
    the attempt waits for the first to be ready: that is the backoff. Thread-safe."""

    def __init__(self, n: int, base_delay_s: float = 0.5, max_delay_s: float = 30.0, clock: Callable[[], float] = time.monotonic) -> None:
        if n < 1:
            raise ValueError("a server pool needs at least one server")
        self.n, self.base, self.cap, self.clock = n, base_delay_s, max_delay_s, clock
        self._lock = threading.Lock()
        self._next = 0
        self._fails = [0] * n
        self._until = [0.0] * n

    def pick(self, tried: set[int] = frozenset()) -> tuple[int, float]:  # type: ignore[assignment]
        """(server, seconds to wait before sending to it)."""
        with self._lock:
            now = self.clock()
            order = [(self._next + j) % self.n for j in range(self.n)]
            ready = [i for i in order if self._until[i] <= now]
            pick = next((i for i in ready if i not in tried), ready[0] if ready else None)
            wait = 0.0
            if pick is None:
                pick = min(order, key=lambda i: (self._until[i], i in tried))
                wait = self._until[pick] - now
            self._next = (pick + 1) % self.n
            return pick, wait

    def failed(self, i: int, retry_after_s: float | None = None) -> float:
        """Cool server ``i`` down; returns for how long. Failures of requests that were already
        out when it began cooling (many threads hit one overloaded server at once) count once."""
        with self._lock:
            now = self.clock()
            if self._until[i] > now and retry_after_s is None:
                return self._until[i] - now
            self._fails[i] += 1
            delay = retry_after_s if retry_after_s is not None else self.base * 2 ** (self._fails[i] - 1)
            delay = max(0.0, min(self.cap, delay))
            self._until[i] = max(self._until[i], now + delay)
            return self._until[i] - now

    def failures(self, i: int) -> int:
        with self._lock:
            return self._fails[i]

    def succeeded(self, i: int) -> None:
        with self._lock:
            self._fails[i] = 0


def _retry_after(e: Any) -> float | None:
    try:
        v = e.response.headers.get("retry-after")
        return float(v) if v is not None else None
    except (AttributeError, TypeError, ValueError):  # absent, or an HTTP date: our own backoff
        return None


class OpenAIBackend:
    def __init__(self, params: "VLMAnnotatorParams", model_dir: Path | None = None) -> None:
        try:
            import openai
        except ImportError:
            raise _missing_extra("openai") from None
        urls = params.base_urls
        if not urls:
            raise ConfigError("stages.annotate.base_url: the openai backend needs the server's URL (e.g. http://127.0.0.1:8000/v1) or `spawn`")
        key = "EMPTY"  # local servers accept any key
        if params.api_key_env:
            key = os.environ.get(params.api_key_env, "")
            if not key:
                raise ConfigError(f"stages.annotate.api_key_env: environment variable {params.api_key_env!r} is not set (it must hold the API key)")
        self.p = params
        self._openai = openai
        self.urls = urls
        # spawned servers serve the local folder under its path; its hash is the model's identity
        self.model_dir = model_dir
        self.served_model = str(model_dir) if model_dir is not None else params.model
        self.sha256: str | None = None
        if model_dir is not None:
            from ..hashing import checkpoint_sha256

            if not Path(model_dir).is_dir():
                raise ConfigError(f"stages.annotate.model: {model_dir} is not a local model folder (spawn serves a local folder)")
            self.sha256 = checkpoint_sha256(model_dir)
        # the pool retries (on the next server); the client itself never does. One HTTP client
        # (connection pool, TLS context) serves every server.
        http = openai.DefaultHttpxClient() if hasattr(openai, "DefaultHttpxClient") else None
        self.clients = [openai.OpenAI(base_url=u, api_key=key, timeout=params.timeout_s, max_retries=0, http_client=http) for u in urls]
        self.pool = ServerPool(len(urls))
        self._slots = threading.BoundedSemaphore(params.max_concurrency)

    def identity(self) -> dict[str, Any]:
        # the served name, not the URLs: moving a server keeps the cache
        if self.model_dir is None:
            return {"backend": "openai", "model": self.p.model}
        assert self.p.spawn is not None
        return {"backend": "openai", "model": Path(self.model_dir).name, "checkpoint_sha256": self.sha256, "server": self.p.spawn.server}

    def _messages(self, req: ChatRequest) -> list[dict[str, Any]]:
        content: list[dict[str, Any]] = [{"type": "image_url", "image_url": {"url": uri}} for uri in req.sheets.data_uris()]
        content.append({"type": "text", "text": req.text})
        msgs: list[dict[str, Any]] = [{"role": "user", "content": content}]
        for answer, correction in req.followups:
            msgs += [{"role": "assistant", "content": answer}, {"role": "user", "content": [{"type": "text", "text": correction}]}]
        return msgs

    def complete(self, req: ChatRequest) -> dict[str, Any]:
        s = self.p.sampling
        kwargs: dict[str, Any] = {}
        if self.p.structured_output != "none":
            kwargs["response_format"] = {"type": "json_schema", "json_schema": {"name": "subtask_segmentation", "schema": req.schema, "strict": True}}
        if self.p.structured_output == "vllm":  # vLLM >= 0.12: `structured_outputs`; the old `guided_json` is ignored
            kwargs["extra_body"] = {"structured_outputs": {"json": req.schema}}
        oa = self._openai
        messages = self._messages(req)
        tried: set[int] = set()
        last: tuple[str, str, str] = ("", "", "")  # where, what, detail of the last failure
        with self._slots:
            for _attempt in range(self.p.max_retries + 1):
                i, wait = self.pool.pick(tried)
                if wait > 0:
                    time.sleep(wait)
                tried.add(i)
                where = f"{self.urls[i]} (model {self.served_model!r})"
                try:
                    r = self.clients[i].chat.completions.create(
                        model=self.served_model, messages=messages, temperature=s.temperature, top_p=s.top_p,
                        max_tokens=s.max_tokens, seed=s.seed, **kwargs,
                    )
                except oa.NotFoundError as e:
                    raise VLMRequestError(f"{where}: model not found ({self._served_models(i)}): {e.message}") from None
                except oa.APITimeoutError:
                    last = (where, f"no answer within {self.p.timeout_s} s", "")
                    self._cool(i, last[1])
                except oa.APIConnectionError as e:
                    last = (where, "server unreachable", f" ({e.__cause__ or e})")
                    self._cool(i, last[1])
                except oa.APIStatusError as e:
                    if not retryable_status(e.status_code):
                        raise VLMRequestError(f"{where}: HTTP {e.status_code}: {e.message}") from None
                    last = (where, f"HTTP {e.status_code}", f": {e.message}")
                    self._cool(i, last[1], _retry_after(e))
                else:
                    self.pool.succeeded(i)
                    break
            else:
                tried_txt = f" (servers tried: {', '.join(self.urls[j] for j in sorted(tried))})" if len(self.urls) > 1 else ""
                raise VLMRequestError(f"{last[0]}: {last[1]} after {self.p.max_retries} retries{last[2]}{tried_txt}")
        if not r.choices:
            raise VLMRequestError(f"{where}: the answer has no choices")
        c = r.choices[0]
        return {"text": c.message.content or "", "model": r.model, "finish_reason": c.finish_reason}

    def _cool(self, i: int, what: str, retry_after_s: float | None = None) -> None:
        before = self.pool.failures(i)
        delay = self.pool.failed(i, retry_after_s)
        if before == 0 and self.pool.failures(i) == 1:  # said once per bad spell, not per request
            then = f"requests go to the other {len(self.urls) - 1} server(s) for {delay:.1f} s" if len(self.urls) > 1 else f"asking it again in {delay:.1f} s"
            log.warning("VLM server %s: %s; %s (backoff)", self.urls[i], what, then, extra={"stage": "annotate", "episode": "-"})

    def _served_models(self, i: int) -> str:
        try:
            return "served: " + ", ".join(m.id for m in self.clients[i].models.list())
        except Exception:  # the listing is a courtesy; the 404 is the error
            return "the server does not list its models"


class TransformersBackend:
    def __init__(self, params: "VLMAnnotatorParams", model_dir: Path) -> None:
        try:
            import transformers  # noqa: F401
        except ImportError:
            raise _missing_extra("transformers") from None
        if not Path(model_dir).is_dir():
            raise ConfigError(f"stages.annotate.model: {model_dir} is not a local model folder (from_pretrained layout)")
        from ..hashing import checkpoint_sha256

        self.p = params
        self.model_dir = Path(model_dir)
        self.sha256 = checkpoint_sha256(self.model_dir)
        self._lock = threading.Lock()  # one generate at a time on one model

    def identity(self) -> dict[str, Any]:
        return {"backend": "transformers", "model": self.model_dir.name, "checkpoint_sha256": self.sha256}

    def _model(self):
        from ..engine.models import shared_model, worker_device

        def build():
            from transformers import AutoModelForImageTextToText, AutoProcessor

            device = worker_device(self.p.device)
            proc = AutoProcessor.from_pretrained(self.model_dir)
            model = AutoModelForImageTextToText.from_pretrained(self.model_dir).to(device).eval()
            return proc, model, device

        return shared_model({"component": "vlm", **self.identity(), "device": self.p.device}, build)

    def complete(self, req: ChatRequest) -> dict[str, Any]:
        import torch

        proc, model, device = self._model()
        content: list[dict[str, Any]] = [{"type": "image", "image": im} for im in req.images] + [{"type": "text", "text": req.text}]
        msgs: list[dict[str, Any]] = [{"role": "user", "content": content}]
        for answer, correction in req.followups:
            msgs += [{"role": "assistant", "content": [{"type": "text", "text": answer}]}, {"role": "user", "content": [{"type": "text", "text": correction}]}]
        s = self.p.sampling
        with self._lock:
            inputs = proc.apply_chat_template(msgs, tokenize=True, add_generation_prompt=True, return_dict=True, return_tensors="pt").to(device)
            gen: dict[str, Any] = {"max_new_tokens": s.max_tokens, "do_sample": s.temperature > 0}
            if s.temperature > 0:
                gen.update(temperature=s.temperature, top_p=s.top_p)
                torch.manual_seed(s.seed)
            with torch.inference_mode():
                out = model.generate(**inputs, **gen)
        new = out[0, inputs["input_ids"].shape[1] :]
        eos = model.generation_config.eos_token_id
        eos = set(eos if isinstance(eos, list) else [eos])
        finish = "stop" if len(new) and int(new[-1]) in eos else "length"
        return {"text": proc.decode(new, skip_special_tokens=True), "model": self.model_dir.name, "finish_reason": finish}


def make_backend(params: "VLMAnnotatorParams", config: Any):
    """The backend for a config, one per process (``shared_model``), shared by its threads."""
    from ..engine.models import shared_model

    if params.backend == "openai":
        model_dir = None
        if params.spawn is not None:
            model_dir = config.path(Path(params.model)) if config is not None else Path(params.model)
        key = {"component": "vlm-client", "base_urls": params.base_urls, "model": params.model, "model_dir": str(model_dir), "api_key_env": params.api_key_env,
               "timeout_s": params.timeout_s, "max_retries": params.max_retries, "max_concurrency": params.max_concurrency, "structured": params.structured_output,
               "sampling": params.sampling.model_dump()}
        return shared_model(key, lambda: OpenAIBackend(params, model_dir))
    model_dir = config.path(Path(params.model)) if config is not None else Path(params.model)
    return shared_model({"component": "vlm-local", "dir": str(model_dir), "params": params.model_dump(mode="json")}, lambda: TransformersBackend(params, model_dir))
