"""Where a VLM answer comes from: one module-level class per backend, same small interface.

``complete(request) -> {"text", "model", "finish_reason"}`` answers one chat request, or raises
``VLMRequestError`` when no answer could be had (after retries). A backend never validates:
the annotator does that for every backend alike.

- ``OpenAIBackend``: any OpenAI-compatible server (vLLM, SGLang, ``transformers serve``, a
  hosted endpoint) through the ``openai`` client, which retries 408/409/429/5xx, connection
  errors and timeouts with exponential backoff (``max_retries``). The API key is read from the
  environment variable the config *names*; it is never logged, hashed or written.
- ``TransformersBackend``: Qwen3-VL (any ``AutoModelForImageTextToText``) in-process from a
  local ``from_pretrained`` folder, built once per worker through ``engine.models.shared_model``.
  No constrained decoding: the client-side validation is what keeps its answers honest.

Both bound the requests in flight per process with a semaphore (``concurrency``).
"""

from __future__ import annotations

import base64
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import ConfigError, FocalPrepError

if TYPE_CHECKING:
    from PIL import Image

    from ..config import VLMAnnotatorParams


class VLMRequestError(FocalPrepError):
    """No answer after retries (unreachable server, unknown model, HTTP error, timeout).

    Deliberately not a ``DataError``: the episode is fine, the request failed, so the unit fails
    (and is retried by the next run) instead of being cached as an excluded episode."""


@dataclass
class ChatRequest:
    """One request: contact sheets, the prompt text, and for a re-prompt the earlier turns."""

    images: list["Image.Image"]
    text: str
    schema: dict[str, Any]
    followups: list[tuple[str, str]] = field(default_factory=list)  # (assistant answer, user correction)


def _png_data_uri(image: "Image.Image") -> str:
    from .contact_sheet import png_bytes

    return "data:image/png;base64," + base64.b64encode(png_bytes(image)).decode()


def _missing_extra(module: str) -> ConfigError:
    from ..components import missing_extra_error
    from ..config import ANNOTATORS

    return missing_extra_error("stages.annotate.backend", ANNOTATORS, "vlm", [module])


class OpenAIBackend:
    def __init__(self, params: "VLMAnnotatorParams") -> None:
        try:
            import openai
        except ImportError:
            raise _missing_extra("openai") from None
        if not params.base_url:
            raise ConfigError("stages.annotate.base_url: the openai backend needs the server's URL (e.g. http://127.0.0.1:8000/v1)")
        key = "EMPTY"  # local servers accept any key
        if params.api_key_env:
            key = os.environ.get(params.api_key_env, "")
            if not key:
                raise ConfigError(f"stages.annotate.api_key_env: environment variable {params.api_key_env!r} is not set (it must hold the API key)")
        self.p = params
        self._openai = openai
        self.client = openai.OpenAI(base_url=params.base_url, api_key=key, timeout=params.timeout_s, max_retries=params.max_retries)
        self._slots = threading.BoundedSemaphore(params.concurrency)

    def identity(self) -> dict[str, Any]:
        # the served name, not the URL: moving a server keeps the cache
        return {"backend": "openai", "model": self.p.model}

    def _messages(self, req: ChatRequest) -> list[dict[str, Any]]:
        content: list[dict[str, Any]] = [{"type": "image_url", "image_url": {"url": _png_data_uri(im)}} for im in req.images]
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
        where = f"{self.p.base_url} (model {self.p.model!r})"
        with self._slots:
            try:
                r = self.client.chat.completions.create(
                    model=self.p.model, messages=self._messages(req), temperature=s.temperature, top_p=s.top_p,
                    max_tokens=s.max_tokens, seed=s.seed, **kwargs,
                )
            except oa.NotFoundError as e:
                raise VLMRequestError(f"{where}: model not found ({self._served_models()}): {e.message}") from None
            except oa.APITimeoutError:
                raise VLMRequestError(f"{where}: no answer within {self.p.timeout_s} s after {self.p.max_retries} retries") from None
            except oa.APIConnectionError as e:
                raise VLMRequestError(f"{where}: server unreachable after {self.p.max_retries} retries ({e.__cause__ or e})") from None
            except oa.APIStatusError as e:
                raise VLMRequestError(f"{where}: HTTP {e.status_code} after {self.p.max_retries} retries: {e.message}") from None
        if not r.choices:
            raise VLMRequestError(f"{where}: the answer has no choices")
        c = r.choices[0]
        return {"text": c.message.content or "", "model": r.model, "finish_reason": c.finish_reason}

    def _served_models(self) -> str:
        try:
            return "served: " + ", ".join(m.id for m in self.client.models.list())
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
    """The backend for a config, one per process (``shared_model``)."""
    from ..engine.models import shared_model

    if params.backend == "openai":
        key = {"component": "vlm-client", "base_url": params.base_url, "model": params.model, "api_key_env": params.api_key_env,
               "timeout_s": params.timeout_s, "max_retries": params.max_retries, "concurrency": params.concurrency, "structured": params.structured_output,
               "sampling": params.sampling.model_dump()}
        return shared_model(key, lambda: OpenAIBackend(params))
    model_dir = config.path(Path(params.model)) if config is not None else Path(params.model)
    return shared_model({"component": "vlm-local", "dir": str(model_dir), "params": params.model_dump(mode="json")}, lambda: TransformersBackend(params, model_dir))
