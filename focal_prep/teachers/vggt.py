"""VGGT geometry teacher (kind ``vggt``): last aggregator layer's patch tokens, 2048-d.

The ``vggt`` package (facebookresearch/vggt) is on no package index: install it from its git
source (README, "Real teachers"). Weights are a local ``model.pt`` or ``from_pretrained``
folder (``config.json`` + ``model.safetensors``) of ``facebook/VGGT-1B``; nothing is downloaded.

Model interface (what ``forward`` calls; tests inject small torch modules honouring it):
    ``model.aggregator(images)`` with ``images`` float [B, V, 3, h, w] in [0, 1] (the model
    applies ImageNet normalisation itself) -> ``(layers, patch_start_idx)``: ``layers`` a
    sequence of [B, V, patch_start_idx + rows*cols, dim] tensors, one per layer; the patch
    tokens are row-major (PatchEmbed's flatten). VGGT-1B: 24 layers, patch_start_idx 5 (1 camera
    + 4 register tokens), dim 2048 (frame-attention ++ global-attention output, no final norm).
Frames are batched along B (exact: attention never crosses batch elements); the views of one
frame go along V in the configured order, view 0 being VGGT's reference frame.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError
from ..hashing import checkpoint_sha256, sha256_json, sha256_file
from ..math.coverage import GridMap
from .preprocess import VGGTPreprocess

DIM = 2048
LAYER = (
    "aggregator output list [-1] (last of 24 alternating-attention layers: frame-attention ++ "
    "global-attention tokens, raw, no final norm); tokens [patch_start_idx:] (5 = 1 camera + 4 register "
    "dropped), row-major rows x cols"
)
def _missing_vggt() -> ConfigError:
    """The central missing-extra error (plan time checks it first: ``focal_prep.components``)."""
    from ..components import missing_extra_error
    from ..config import GEOMETRY_TEACHERS

    return missing_extra_error("stages.geometry.teacher.kind", GEOMETRY_TEACHERS, "vggt", ["vggt"])
_HEADS = ("camera_head", "point_head", "depth_head", "track_head")


def vggt_code_sha256() -> str:
    """SHA-256 of the installed vggt package's model code (aggregator and layers), found
    without importing it; a missing package is the ConfigError that says how to install it."""
    spec = importlib.util.find_spec("vggt")
    if spec is None or not spec.submodule_search_locations:
        raise _missing_vggt()
    root = Path(list(spec.submodule_search_locations)[0])
    files = sorted([root / "models" / "aggregator.py", *(root / "layers").glob("*.py")])
    return sha256_json([[f.relative_to(root).as_posix(), sha256_file(f)] for f in files if f.is_file()])


def torch_load_state(file: Path) -> Any:
    """``torch.load`` of a weights file on CPU, tensors only (``weights_only``); memory-mapped
    when the file is in the zip format, read whole when it is the legacy format."""
    import torch

    try:
        return torch.load(file, map_location="cpu", weights_only=True, mmap=True)
    except RuntimeError as e:
        if "mmap" not in str(e):
            raise
        return torch.load(file, map_location="cpu", weights_only=True)


def read_vggt_checkpoint(path: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """(state dict, VGGT constructor kwargs) of a local checkpoint: ``model.pt`` (or any torch
    file), a ``.safetensors`` file, or a from_pretrained folder. A missing path, an unreadable
    file, or one without VGGT aggregator weights is a ConfigError naming the path."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"VGGT checkpoint not found: {path}")
    kwargs: dict[str, Any] = {}
    file = path
    if path.is_dir():
        for name in ("model.safetensors", "model.pt"):
            if (path / name).is_file():
                file = path / name
                break
        else:
            raise ConfigError(f"VGGT checkpoint folder {path} has neither model.safetensors nor model.pt")
        if (path / "config.json").is_file():
            try:
                cfg = json.loads((path / "config.json").read_text())
            except (OSError, json.JSONDecodeError) as e:
                raise ConfigError(f"VGGT checkpoint folder {path}: config.json is not valid JSON ({e})") from None
            kwargs = {k: cfg[k] for k in ("img_size", "patch_size", "embed_dim") if k in cfg}
    try:
        if file.suffix == ".safetensors":
            from safetensors.torch import load_file

            sd = load_file(str(file))
        else:
            sd = torch_load_state(file)
    except Exception as e:  # noqa: BLE001 - any failure to read is the same user error
        raise ConfigError(f"VGGT checkpoint {file} cannot be read as a torch/safetensors state dict: {type(e).__name__}: {e}") from None
    if isinstance(sd, dict) and isinstance(sd.get("model"), dict):
        sd = sd["model"]  # a training checkpoint {"model": state_dict, ...}
    if not isinstance(sd, dict) or "aggregator.camera_token" not in sd or "aggregator.frame_blocks.0.attn.qkv.weight" not in sd:
        first = list(sd)[:3] if isinstance(sd, dict) else type(sd).__name__
        raise ConfigError(f"{file} is not a VGGT checkpoint: no aggregator weights (first keys: {first})")
    embed = int(sd["aggregator.camera_token"].shape[-1])
    if 2 * embed != DIM:
        raise ConfigError(f"{file}: aggregator width {embed} gives {2 * embed}-d tokens; this teacher is VGGT-1B's ({DIM}-d)")
    return sd, kwargs


def load_vggt(checkpoint: Path, device: str) -> Any:
    """The VGGT model from a local checkpoint, heads dropped (only the aggregator runs),
    in eval mode (training mode turns on activation checkpointing) on ``device``."""
    import inspect

    try:
        from vggt.models.vggt import VGGT
    except ImportError as e:
        raise ConfigError(f"{_missing_vggt()} (import failed: {e})") from None
    sd, kwargs = read_vggt_checkpoint(checkpoint)
    params = inspect.signature(VGGT.__init__).parameters
    kwargs.update({f"enable_{h.split('_')[0]}": False for h in _HEADS if f"enable_{h.split('_')[0]}" in params})
    model = VGGT(**kwargs)
    missing, unexpected = model.load_state_dict(sd, strict=False)
    missing_agg = [k for k in missing if k.startswith("aggregator.")]
    foreign = [k for k in unexpected if not k.startswith(_HEADS)]
    if missing_agg or foreign:
        raise ConfigError(
            f"{checkpoint} does not match the installed vggt's VGGT: {len(missing_agg)} aggregator weights missing "
            f"(e.g. {missing_agg[:2]}), {len(foreign)} unexpected (e.g. {foreign[:2]})"
        )
    for h in _HEADS:
        if getattr(model, h, None) is not None:
            setattr(model, h, None)  # VGGT.forward skips a None head; only the aggregator runs here
    del sd
    return model.eval().requires_grad_(False).to(device)


class VGGTGeometryTeacher:
    """The geometry teacher of FOCAL-VLA: VGGT's last-layer patch tokens per view.

    ``model``: anything with the interface in the module docstring (tests); by default the
    real VGGT, built once per worker process through ``shared_model`` on ``worker_device()``.
    """

    kind = "vggt"

    def __init__(self, params: Any, model: Any = None, *, dim: int = DIM, device: str | None = None) -> None:
        from ..engine.models import shared_model, worker_device
        from .gpu import resolve_dtype

        self.params = params
        self.pre = VGGTPreprocess(mode=params.mode)
        self.dim = dim
        self.device = device or worker_device(params.device)
        self.precision = resolve_dtype(params.dtype, self.device)
        self._batch = params.batch_frames
        self.resize = getattr(params, "resize", "pil")
        if model is None:
            key = {"teacher": "vggt", "checkpoint_sha256": checkpoint_sha256(params.checkpoint), "device": self.device}
            model = shared_model(key, lambda: load_vggt(params.checkpoint, self.device))
        self.model = model

    @classmethod
    def describe(cls, params: Any) -> dict[str, Any]:
        """The manifest identity, without loading the model (hashes files only)."""
        ckpt = checkpoint_sha256(params.checkpoint)  # first: a missing checkpoint is the more specific error
        return {
            "model": "facebookresearch/vggt VGGT-1B aggregator (vggt.models.vggt.VGGT)",
            "code_sha256": vggt_code_sha256(),
            "checkpoint_sha256": ckpt,
            "preprocessing": VGGTPreprocess(mode=params.mode).describe(),  # resize pil | torch: bit-equal (tests), not here
            "layer": LAYER,
            "dim": DIM,
            "views": "jointly along S in the configured order; view 0 is the reference frame",
            "batching": "frames along B (exact: no attention across batch elements)",
            "precision": {"dtype": params.dtype, "auto": "bf16 on compute capability >= 8, fp16 below, fp32 on CPU"},
        }

    def identity(self) -> dict[str, Any]:
        return type(self).describe(self.params)

    @classmethod
    def check_frame_size(cls, params: Any, height: int, width: int) -> GridMap:
        """Plan-time check (no model): the patch grid of a ``height`` x ``width`` view; a size
        VGGT's preprocessing turns into an empty grid (extremely wide or tiny) is a ConfigError."""
        pre = VGGTPreprocess(mode=params.mode)
        if height < 1 or width < 1:
            raise ConfigError(f"VGGT cannot take a {width}x{height} image")
        g = pre.grid_map(height, width)
        if g.rows.n_cells < 1 or g.cols.n_cells < 1 or g.rows.scale <= 0 or g.cols.scale <= 0:  # pad: resized to 0 px
            raise ConfigError(f"VGGT preprocessing ({pre.mode}) turns a {width}x{height} image into an empty patch grid")
        return g

    @classmethod
    def grid_map_for(cls, params: Any, height: int, width: int) -> GridMap:
        """The registry's plan-time grid (``teachers.base.geometry_grid_map``): no model."""
        return cls.check_frame_size(params, height, width)

    def grid_map(self, height: int, width: int) -> GridMap:
        return self.check_frame_size(self.params, height, width)

    def prepare(self, frames: np.ndarray) -> Any:
        """uint8 [B, V, H, W, 3] -> float32 [B, V, 3, h, w] in [0, 1], VGGT's exact
        ``load_and_preprocess_images`` (no normalisation: the model does it); pinned with CUDA.
        With ``resize: torch`` the frames stay uint8 [B, V, H, W, 3] here (a pinned copy: 1/4 of
        the bytes to move) and ``forward`` resizes them on the device, bit-equal to PIL."""
        import torch

        from .gpu import pin

        frames = np.asarray(frames)
        if frames.ndim != 5 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
            raise ValueError(f"VGGT prepare expects uint8 [B, V, H, W, 3], got {frames.dtype} {frames.shape}")
        self.grid_map(*frames.shape[2:4])
        if self.resize == "torch":
            return pin(torch.from_numpy(np.ascontiguousarray(frames)))
        B, V = frames.shape[:2]
        imgs = np.stack([np.stack([self.pre.apply(frames[b, v]) for v in range(V)]) for b in range(B)])  # [B,V,h,w,3]
        return pin(torch.from_numpy(imgs).permute(0, 1, 4, 2, 3).contiguous())

    def _forward_chunk(self, images: Any) -> Any:
        import torch

        from .gpu import autocast

        B, V, _, h, w = images.shape
        with torch.inference_mode(), autocast(self.device, self.precision):
            layers, start = self.model.aggregator(images)
        tokens = layers[-1]
        rows, cols = h // self.pre.patch, w // self.pre.patch
        expect = (B, V, int(start) + rows * cols, self.dim)
        if tuple(tokens.shape) != expect:
            raise ConfigError(f"VGGT aggregator returned tokens {tuple(tokens.shape)}, expected {expect} (B, V, patch_start_idx + rows*cols, dim)")
        return tokens[:, :, int(start) :].reshape(B, V, rows * cols, self.dim).float()

    def preprocess_on_device(self, frames: Any) -> Any:
        """uint8 [B, V, H, W, 3] tensor -> float32 [B, V, 3, h, w]: ``prepare``'s output of the
        PIL path, computed where the tensor lives (``resize: torch``)."""
        B, V = frames.shape[:2]
        x = self.pre.apply_torch(frames.reshape(B * V, *frames.shape[2:]))
        return x.reshape(B, V, *x.shape[1:]).permute(0, 1, 4, 2, 3).contiguous()

    def forward(self, prepared: Any) -> Any:
        """[B, V, 3, h, w] (or uint8 [B, V, H, W, 3] with ``resize: torch``) -> float32
        [B, V, rows*cols, 2048] on the model's device.

        Runs in chunks of ``batch_frames`` frames; on CUDA out-of-memory the chunk is halved
        (kept smaller for later batches), down to one frame."""
        import torch

        from .gpu import forward_with_oom_fallback, to_device

        images = to_device(prepared, self.device)
        if images.dtype == torch.uint8:  # resize: torch -> VGGT's preprocessing here, on the device
            images = self.preprocess_on_device(images)
        out, self._batch = forward_with_oom_fallback(self._forward_chunk, images, self._batch, what="VGGT")
        return out
