"""Accelerator plumbing shared by the model-backed teachers (torch imported lazily).

- ``resolve_dtype``: the autocast precision of a teacher (bf16 on compute capability >= 8,
  fp16 below, fp32 on CPU), from the configured ``dtype``.
- ``pin`` / ``to_device``: page-locked host tensors and non-blocking copies, so that the copy
  of batch n+1 overlaps the model on batch n when ``prepare`` runs ahead on a CPU thread.
- ``forward_with_oom_fallback``: runs a forward over a batch in chunks; on CUDA out-of-memory it
  halves the chunk and retries, down to one item; at one item it raises a named error.
- ``check_finite_features``: NaN/Inf in a teacher's output is a named error with the frame.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

from ..errors import DataError, TransientError


class TeacherOutOfMemoryError(TransientError):
    """The teacher does not fit on the device even with one item per forward pass (transient:
    the GPU may be shared, or a later attempt may land on a larger one; never an exclusion)."""


def resolve_dtype(requested: str, device: str, capability: tuple[int, int] | None = None) -> str:
    """'bf16', 'fp16' or 'fp32': the precision a teacher runs at on ``device``.

    ``auto``: bf16 on CUDA compute capability >= 8 (Ampere and later), fp16 below (as VGGT's
    own demo does), fp32 on CPU (half-precision CPU kernels are slow and not what upstream ran).
    An explicit choice is honoured, except half precision on CPU (refused: not upstream's path).
    """
    from ..errors import ConfigError

    on_cuda = device.startswith("cuda")
    if requested == "auto":
        if not on_cuda:
            return "fp32"
        if capability is None:
            import torch

            capability = torch.cuda.get_device_capability(device)
        return "bf16" if capability[0] >= 8 else "fp16"
    if requested in ("bf16", "fp16") and not on_cuda:
        raise ConfigError(f"teacher dtype {requested!r} needs a CUDA device (this worker runs on {device}); use 'auto' or 'fp32'")
    if requested not in ("bf16", "fp16", "fp32"):
        raise ConfigError(f"unknown teacher dtype {requested!r} (auto, bf16, fp16, fp32)")
    return requested


def autocast(device: str, dtype: str) -> Any:
    """The autocast context for ``dtype`` on ``device`` (a no-op context for fp32)."""
    import contextlib

    import torch

    if dtype == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device_type="cuda" if device.startswith("cuda") else "cpu", dtype={"bf16": torch.bfloat16, "fp16": torch.float16}[dtype])


def pin(tensor: Any) -> Any:
    """Page-locked copy of a CPU tensor when CUDA is available (enables async copies)."""
    import torch

    return tensor.pin_memory() if torch.cuda.is_available() else tensor


def to_device(tensor: Any, device: str) -> Any:
    """Copy to ``device``; non-blocking from pinned memory (overlaps the running kernels)."""
    return tensor.to(device, non_blocking=True)


def _is_oom(exc: BaseException) -> bool:
    import torch

    return isinstance(exc, torch.cuda.OutOfMemoryError)


def forward_with_oom_fallback(
    forward: Callable[[Any], Any], batch: Any, batch_size: int, *, what: str = "teacher", frames: Sequence[int] | None = None
) -> tuple[Any, int]:
    """``forward`` over ``batch`` (a tensor, split along dim 0) in chunks of ``batch_size``.

    On ``torch.cuda.OutOfMemoryError`` the CUDA cache is emptied, the chunk size halved and
    the failed chunk retried; the smaller size is kept for the rest of the batch (returned, so
    a caller can start the next batch there). At chunk size 1 the error is
    ``TeacherOutOfMemoryError`` naming the frame. Returns (outputs concatenated along dim 0,
    the chunk size that worked).
    """
    import torch

    n = int(batch.shape[0])
    size = max(1, min(int(batch_size), n))
    outs = []
    i = 0
    while i < n:
        chunk = batch[i : i + size]
        try:
            outs.append(forward(chunk))
        except Exception as exc:
            if not _is_oom(exc):
                raise
            del exc
            if torch.cuda.is_available():
                torch.cuda.empty_cache()
            if size == 1:
                where = f" (frame {frames[i]})" if frames is not None else f" (item {i} of the batch)"
                raise TeacherOutOfMemoryError(
                    f"{what} ran out of device memory with a batch of 1{where}; free the GPU, use a larger one, or set the teacher's `device: cpu`"
                ) from None
            size = max(1, size // 2)
            continue
        i += size
    return (outs[0] if len(outs) == 1 else torch.cat(outs, dim=0)), size


def check_finite_features(features: Any, what: str, *, episode: int | None = None, frames: Sequence[int] | None = None) -> None:
    """Raise ``DataError`` naming the first frame (index along dim 0) whose features hold NaN
    or Inf. One reduction on the device; the per-frame search only runs when one is bad."""
    import torch

    if bool(torch.isfinite(features).all()):
        return
    bad = ~torch.isfinite(features.reshape(features.shape[0], -1)).all(dim=1)
    first = int(torch.nonzero(bad)[0, 0])
    frame = int(frames[first]) if frames is not None else first
    raise DataError(f"{what} contain NaN or Inf", episode=episode, frame=frame, field=what)
