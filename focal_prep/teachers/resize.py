"""PIL's bicubic resize of uint8 images, in torch, on any device (VGGT's preprocessing on the GPU).

VGGT's ``load_and_preprocess_images`` resizes with ``PIL.Image.resize(..., BICUBIC)``. PIL
resamples 8-bit images in two separable passes, horizontal first, each output pixel a
weighted sum of the input pixels under its filter window:

- the kernel is Keys' cubic with a = -0.5, support 2; when downscaling by s > 1 the kernel is
  stretched by s (support 2s: PIL's antialiasing), and each output's weights are normalised
  to sum to 1 (``precompute_coeffs`` in PIL's ``Resample.c``);
- weights are rounded to fixed point with 22 fractional bits (``normalize_coeffs_8bpc``), the
  sum starts at half a unit, and the result is shifted back and clamped to 0..255; the
  horizontal pass's output is stored as uint8 before the vertical pass (except for an image
  more than 100 times taller than wide that shrinks vertically: ``Image.resize`` does that
  pass first).

``resize_bicubic_pil`` does exactly this with int32 tensors (products < 2^30, sums < 2^31, as
in PIL), so it is PIL's result bit for bit (tests compare many sizes, up and down, square and
not); one pass per filter tap keeps the memory at one output-sized int32 buffer.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import numpy as np

PRECISION_BITS = 32 - 8 - 2  # PIL's fixed point for 8-bit images
SUPPORT = 2.0  # bicubic


def _bicubic(x: np.ndarray, a: float = -0.5) -> np.ndarray:
    x = np.abs(x)
    return np.where(x < 1.0, ((a + 2.0) * x - (a + 3.0)) * x * x + 1, np.where(x < 2.0, (((x - 5) * x + 8) * x - 4) * a, 0.0))


@lru_cache(maxsize=64)
def pil_bicubic_coeffs(in_size: int, out_size: int) -> tuple[np.ndarray, np.ndarray]:
    """(indices [out, K] int64, weights [out, K] int32): PIL's taps for one axis, fixed point.
    Taps past an output's window have weight 0 (their index is clamped into the image)."""
    scale = in_size / out_size
    filterscale = max(scale, 1.0)
    support = SUPPORT * filterscale
    ksize = int(math.ceil(support)) * 2 + 1
    center = (np.arange(out_size) + 0.5) * scale
    xmin = np.maximum(np.trunc(center - support + 0.5).astype(np.int64), 0)  # C's (int) cast truncates
    xmax = np.minimum(np.trunc(center + support + 0.5).astype(np.int64), in_size) - xmin  # taps per output
    k = np.arange(ksize)
    valid = k[None, :] < xmax[:, None]
    w = np.where(valid, _bicubic((k[None, :] + xmin[:, None] - center[:, None] + 0.5) / filterscale), 0.0)
    ww = w.sum(axis=1, keepdims=True)
    w = np.where(ww != 0.0, w / np.where(ww != 0.0, ww, 1.0), w)
    fixed = np.where(w < 0, np.trunc(-0.5 + w * (1 << PRECISION_BITS)), np.trunc(0.5 + w * (1 << PRECISION_BITS))).astype(np.int32)
    idx = np.minimum(xmin[:, None] + k[None, :], in_size - 1)
    return idx, np.where(valid, fixed, 0).astype(np.int32)


def _pass(x: Any, dim: int, out_size: int) -> Any:
    """One PIL pass along ``dim`` of an int32 [N, H, W, C] tensor -> uint8-valued int32."""
    import torch

    idx, w = pil_bicubic_coeffs(int(x.shape[dim]), out_size)
    idx_t = torch.from_numpy(idx).to(x.device)
    w_t = torch.from_numpy(w).to(x.device)
    shape = [1, 1, 1, 1]
    shape[dim] = out_size
    acc = torch.full((*x.shape[:dim], out_size, *x.shape[dim + 1 :]), 1 << (PRECISION_BITS - 1), dtype=torch.int32, device=x.device)
    for k in range(idx.shape[1]):
        acc += torch.index_select(x, dim, idx_t[:, k]) * w_t[:, k].view(shape)
    return torch.clamp(acc >> PRECISION_BITS, 0, 255)


def resize_bicubic_pil(images: Any, height: int, width: int) -> Any:
    """uint8 [N, H, W, C] tensor (any device) -> uint8 [N, height, width, C], equal to
    ``PIL.Image.fromarray(img).resize((width, height), Image.Resampling.BICUBIC)`` per image.
    As PIL, an axis whose size does not change is not resampled."""
    import torch

    if images.dtype != torch.uint8 or images.dim() != 4:
        raise ValueError(f"resize_bicubic_pil expects uint8 [N, H, W, C], got {images.dtype} {tuple(images.shape)}")
    x = images.to(torch.int32)
    h, w = int(images.shape[1]), int(images.shape[2])
    if h > w * 100 and height < h:  # PIL's Image.resize shrinks a very tall image vertically first
        x = _pass(x, 1, height)
        return (_pass(x, 2, width) if width != w else x).to(torch.uint8)
    if width != w:
        x = _pass(x, 2, width)
    if height != h:
        x = _pass(x, 1, height)
    return x.to(torch.uint8)
