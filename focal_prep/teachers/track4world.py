"""Track4World motion teacher (kind ``track4world``): the 3D flow-feature aggregator, 256-d.

Track4World (TencentARC/Track4World, academic-use licence) is on no package index and loads
its DA3 backbone by hub name: this adapter imports it from a local checkout (``repo``), points
that hub name at a local DA3 snapshot folder (``da3_snapshot``), and loads the local
``track4world_da3.pth`` (``checkpoint``). Nothing is downloaded.

Model interface (what ``forward`` calls; tests inject small torch modules honouring it):
    ``model.get_fmaps(x, 1, T, None, False)`` with ``x`` float [T, 3, 640, 640], ImageNet-
    normalised (upstream's ``forward_sliding`` does the same before calling it); its return
    value is ignored. During that call ``model.flow_aggregator3d`` (a torch module) must run
    exactly once; the last element of its output is [1, T, 45*45, 256], row-major. The teacher
    reads it through a forward hook at [0, 0] (batch 0, time 0 = the anchor frame).
Never ``infer()``: it pads clips to 16 frames by repeating the last one and resizes the
cached features to 80x80. One clip per call: clips batched together share one attention context.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError
from ..hashing import checkpoint_sha256, sha256_file, sha256_json
from ..math.coverage import GridMap
from .preprocess import Track4WorldPreprocess

DIM = 256
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
LAYER = (
    "flow_aggregator3d output [-1] (last of its 4 global-attention blocks over frames x patches), "
    "[batch 0, time 0], read by a forward hook around get_fmaps(x, 1, T, None, False)"
)
SETUP = "follow Track4World's README: requirements.txt, the utils3d clone and the Pi3 sparse checkout (see our README 'Real teachers')"


def _code_files(repo: Path) -> list[Path]:
    return sorted([*(repo / "track4world" / "nets").glob("*.py"), repo / "track4world" / "config" / "eval" / "v1.json"])


def check_paths(params: Any) -> tuple[Path, Path, Path]:
    """(repo, checkpoint, da3_snapshot), each checked to exist and look right (plan time)."""
    repo, ckpt, da3 = Path(params.repo), Path(params.checkpoint), Path(params.da3_snapshot)
    if not (repo / "track4world" / "nets" / "model.py").is_file():
        raise ConfigError(f"stages.motion.teacher.repo: {repo} is not a Track4World checkout (no track4world/nets/model.py)")
    if not (repo / "track4world" / "config" / "eval" / "v1.json").is_file():
        raise ConfigError(f"stages.motion.teacher.repo: {repo} has no track4world/config/eval/v1.json")
    if not ckpt.is_file():
        raise ConfigError(f"stages.motion.teacher.checkpoint: Track4World checkpoint not found: {ckpt}")
    if not (da3.is_dir() and (da3 / "config.json").is_file()):
        raise ConfigError(f"stages.motion.teacher.da3_snapshot: {da3} is not a DA3 snapshot folder (no config.json)")
    return repo, ckpt, da3


class ConvNeXtWeightsMissing(ConfigError):
    """Neither the Track4World checkpoint nor a configured local file holds the weights of its
    ConvNeXt context encoder (upstream would download torchvision's ``convnext_tiny``)."""


class NetworkAccessAtLoad(ConfigError):
    """The upstream code asked ``torch.hub`` for something while the model was being built."""


CTX = "ctx_encoder."


def _no_hub(what: str) -> Any:
    def refuse(*args: Any, **kwargs: Any) -> Any:
        raise NetworkAccessAtLoad(
            f"Track4World's code asked torch.hub.{what}({', '.join(map(repr, args))}) while loading; focal-prep loads "
            "every weight from local files (checkpoint, da3_snapshot, convnext_weights) and never downloads"
        )

    return refuse


def convnext_state_from_torchvision(file: Path, own: dict[str, Any]) -> dict[str, Any]:
    """The context encoder's weights from a local torchvision ``convnext_tiny`` state dict,
    transformed as upstream's ``ConvNeXt(init_weights=True)`` does (keys the encoder has; the
    2x2 downsampling conv ``features.4.1.weight`` resampled to the encoder's dilated 3x3, bicubic,
    times 4/9). A file without them, or of other shapes, is a ConfigError naming it."""
    import torch.nn.functional as F

    from .vggt import torch_load_state

    try:
        sd = torch_load_state(file)
    except Exception as e:  # noqa: BLE001
        raise ConfigError(f"stages.motion.teacher.convnext_weights: {file} cannot be read as a torch state dict: {type(e).__name__}: {e}") from None
    if isinstance(sd, dict) and isinstance(sd.get("state_dict"), dict):
        sd = sd["state_dict"]
    if not isinstance(sd, dict):
        raise ConfigError(f"stages.motion.teacher.convnext_weights: {file} is not a state dict")
    out = {}
    for k, v in sd.items():
        if k not in own:
            continue
        if k == "features.4.1.weight" and tuple(v.shape[-2:]) == (2, 2):
            v = F.interpolate(v.float(), (3, 3), mode="bicubic", align_corners=True) * (4 / 9.0)
        if tuple(v.shape) != tuple(own[k].shape):
            raise ConfigError(f"stages.motion.teacher.convnext_weights: {file}: {k} is {tuple(v.shape)}, the context encoder's is {tuple(own[k].shape)}")
        out[k] = v
    missing = [k for k in own if k not in out]
    if missing:
        raise ConfigError(f"stages.motion.teacher.convnext_weights: {file} lacks {len(missing)} weights of the ConvNeXt context encoder (e.g. {missing[:2]}); "
                          "it should be torchvision's convnext_tiny state dict (convnext_tiny-983f1562.pth)")
    return out


def import_track4world(repo: Path) -> Any:
    """``track4world.nets.model`` from the checkout ``repo`` (its root and ``utils3d`` clone put
    on ``sys.path``); an import from anywhere else is a ConfigError."""
    for p in (repo / "utils3d", repo):  # the README clones utils3d into the checkout's root
        if p.is_dir() and str(p) not in sys.path:
            sys.path.insert(0, str(p))
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    try:
        import track4world.nets.model as t4w
    except ImportError as e:
        raise ConfigError(f"cannot import Track4World from {repo}: {e}; {SETUP}") from None
    if not str(Path(t4w.__file__).resolve()).startswith(str(Path(repo).resolve())):
        raise ConfigError(f"`track4world` was imported from {t4w.__file__}, not from the configured checkout {repo}")
    return t4w


def build_track4world(t4w: Any, repo: Path, backbone: Any) -> Any:
    """Upstream's ``Track4World(**v1.json, seqlen=16, use_3d=True, use_model="depthanythingv3")``
    with no network: ``backbone(hub_name)`` replaces ``DepthAnything3.from_pretrained``, the
    ConvNeXt context encoder is built without torchvision's download (``init_weights=False``;
    its weights come later, from the checkpoint), and a ``torch.hub`` download is a named error."""
    from unittest import mock

    import torch

    config = json.loads((Path(repo) / "track4world" / "config" / "eval" / "v1.json").read_text())
    convnext = t4w.ConvNeXt

    def convnext_offline(*args: Any, **kwargs: Any) -> Any:
        kwargs["init_weights"] = False  # upstream passes True: torchvision's pretrained download
        return convnext(*args, **kwargs)

    with (mock.patch.object(t4w.DepthAnything3, "from_pretrained", lambda name, *a, **k: backbone(name)),
          mock.patch.object(t4w, "ConvNeXt", convnext_offline),
          mock.patch.object(torch.hub, "load_state_dict_from_url", _no_hub("load_state_dict_from_url")),
          mock.patch.object(torch.hub, "load", _no_hub("load")), mock.patch.object(torch.hub, "download_url_to_file", _no_hub("download_url_to_file"))):
        return t4w.Track4World(**config["model"], seqlen=16, use_3d=True, use_model="depthanythingv3")


def load_track4world(params: Any, device: str) -> Any:
    """Upstream's ``load_model`` (demo.py) for the DA3 variant, from local paths only.

    No network: the DA3 hub name is pointed at the local snapshot, the ConvNeXt context
    encoder is built without torchvision's download and gets its weights from the checkpoint
    (``ctx_encoder.*``) or else from ``convnext_weights`` (a local torchvision ``convnext_tiny``
    file; neither: ``ConvNeXtWeightsMissing``), and any ``torch.hub`` download during the build
    is a named error (``NetworkAccessAtLoad``). ``HF_HUB_OFFLINE`` is set if unset."""
    from .vggt import torch_load_state

    repo, ckpt, da3 = check_paths(params)
    t4w = import_track4world(repo)
    try:
        sd = torch_load_state(ckpt)
    except Exception as e:  # noqa: BLE001
        raise ConfigError(f"Track4World checkpoint {ckpt} cannot be read as a torch state dict: {type(e).__name__}: {e}") from None
    if not isinstance(sd, dict) or not any(k.startswith("flow_aggregator3d.") for k in sd):
        raise ConfigError(f"{ckpt} is not a Track4World (DA3) checkpoint: no flow_aggregator3d weights")
    hub_load = t4w.DepthAnything3.from_pretrained
    model = build_track4world(t4w, repo, lambda _hub_name: hub_load(str(da3)))
    ctx_own = {k[len(CTX):]: v for k, v in model.state_dict().items() if k.startswith(CTX)}
    in_ckpt = [k for k in ctx_own if CTX + k in sd]
    if len(in_ckpt) < len(ctx_own):
        if params.convnext_weights is None:
            raise ConvNeXtWeightsMissing(
                f"{ckpt} has {len(in_ckpt)} of the {len(ctx_own)} weights of Track4World's ConvNeXt context encoder (ctx_encoder.*), and "
                "stages.motion.teacher.convnext_weights is not set: upstream would download torchvision's convnext_tiny weights, "
                "focal-prep never downloads. Set convnext_weights to a local copy of torchvision's convnext_tiny-983f1562.pth "
                "(docs/teachers.md)"
            )
        sd = {k: v for k, v in sd.items() if not k.startswith(CTX)}
        sd.update({CTX + k: v for k, v in convnext_state_from_torchvision(Path(params.convnext_weights), ctx_own).items()})
    missing, _ = model.load_state_dict(sd, strict=False)  # strict=False as upstream
    ours = [k for k in missing if k.startswith(("flow_aggregator3d.", "dot_fc2.", CTX))]
    if ours:
        raise ConfigError(f"{ckpt}: {len(ours)} weights of the layers this teacher reads are missing (e.g. {ours[:2]})")
    del sd
    return model.eval().requires_grad_(False).to(device)


class Track4WorldMotionTeacher:
    """The motion teacher of FOCAL-VLA: Track4World's temporally global 3D flow features of
    the anchor frame, given the clip (anchor, then K future frames; built by the stage)."""

    kind = "track4world"
    dim = DIM

    def __init__(self, params: Any, model: Any = None, *, device: str | None = None) -> None:
        from ..engine.models import shared_model, worker_device
        from .gpu import resolve_dtype

        self.params = params
        self.pre = Track4WorldPreprocess()
        self.device = device or worker_device(params.device)
        on_cuda = self.device.startswith("cuda")
        self.precision = ("fp16" if on_cuda else "fp32") if params.dtype == "auto" else resolve_dtype(params.dtype, self.device)
        if model is None:
            key = {"teacher": "track4world", "identity": type(self).describe(params), "device": self.device}
            model = shared_model(key, lambda: load_track4world(params, self.device))
        self.model = model
        self.source = str(params.repo) if params.repo is not None else type(model).__name__

    @classmethod
    def describe(cls, params: Any) -> dict[str, Any]:
        repo, ckpt, da3 = check_paths(params)
        return {
            "model": "TencentARC/Track4World (DA3 variant), flow_aggregator3d",
            "code_sha256": sha256_json([[f.relative_to(repo).as_posix(), sha256_file(f)] for f in _code_files(repo)]),
            "checkpoint_sha256": checkpoint_sha256(ckpt),
            "da3_snapshot_sha256": checkpoint_sha256(da3),
            "preprocessing": {
                **Track4WorldPreprocess().describe(),
                "resize_interpolation": "cv2 INTER_LINEAR on uint8 to 640x640 (the model resizes to 630 itself)",
                "normalize": {"mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD)},
            },
            "layer": LAYER,
            "dim": DIM,
            "clip": "anchor t, then t + round(k*H/K) for k = 1..K; one clip per call",
            "precision": {"dtype": params.dtype, "auto": "fp16 autocast on CUDA (as upstream), fp32 on CPU"},
        }

    def identity(self) -> dict[str, Any]:
        return type(self).describe(self.params)

    @classmethod
    def check_frame_size(cls, params: Any, height: int, width: int) -> GridMap:
        """Plan-time check (no model): every size is resized to 640x640; an empty image is not."""
        if height < 1 or width < 1:
            raise ConfigError(f"Track4World cannot take a {width}x{height} image")
        return Track4WorldPreprocess().grid_map(height, width)

    @classmethod
    def grid_map_for(cls, params: Any, height: int, width: int) -> GridMap:
        """The registry's plan-time grid (``teachers.base.geometry_grid_map``): no model."""
        return cls.check_frame_size(params, height, width)

    def grid_map(self, height: int, width: int) -> GridMap:
        return self.check_frame_size(self.params, height, width)

    def prepare(self, clip: np.ndarray) -> Any:
        """uint8 [T, H, W, 3] -> float32 [T, 3, 640, 640], ImageNet-normalised; pinned with CUDA."""
        import cv2
        import torch

        from .gpu import pin

        clip = np.asarray(clip)
        if clip.ndim != 4 or clip.shape[-1] != 3 or clip.dtype != np.uint8 or clip.shape[0] < 2:
            raise ValueError(f"Track4World prepare expects a uint8 clip [T>=2, H, W, 3], got {clip.dtype} {clip.shape}")
        s = self.pre.resize
        x = torch.from_numpy(np.stack([cv2.resize(f, (s, s), interpolation=cv2.INTER_LINEAR) for f in clip]))
        x = x.permute(0, 3, 1, 2).float()  # one pass: uint8 NHWC -> float NCHW
        mean, std = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
        return pin(x.div_(255.0).sub_(mean).div_(std))  # in place, the same float32 ops as (x/255 - mean)/std

    def forward(self, prepared: Any) -> Any:
        """One clip [T, 3, 640, 640] -> float32 [45*45, 256] at time 0, on the model's device."""
        import torch

        from .gpu import autocast, to_device

        x = to_device(prepared, self.device)
        T = int(x.shape[0])
        captured: list[Any] = []
        handle = self.model.flow_aggregator3d.register_forward_hook(lambda _m, _i, out: captured.append(out[-1]))
        try:
            with torch.inference_mode(), autocast(self.device, self.precision):
                self.model.get_fmaps(x, 1, T, None, False)
        finally:
            handle.remove()
        if len(captured) != 1:
            raise ConfigError(f"Track4World ({self.source}): flow_aggregator3d ran {len(captured)} times in one get_fmaps call, expected once")
        n = self.pre.internal // self.pre.patch
        feats = captured[0]
        if tuple(feats.shape) != (1, T, n * n, DIM):
            raise ConfigError(f"Track4World ({self.source}): flow_aggregator3d's last output is {tuple(feats.shape)}, expected {(1, T, n * n, DIM)}")
        return feats[0, 0].float()
