"""Stand-ins for the two real teachers' upstream code, written by the tests into a tmp folder.

Neither upstream is on a package index (nor may its code be committed here), so the
end-to-end tests import small packages of the same *layout and interface* that these
functions write from scratch:

- ``write_vggt_package(root)``: an importable ``vggt`` package with VGGT's module layout
  (``vggt/models/vggt.py`` class ``VGGT``, ``vggt/models/aggregator.py`` class ``Aggregator``,
  ``vggt/layers/*.py``, ``vggt/heads/*.py``), VGGT's constructor keywords (``img_size``,
  ``patch_size``, ``embed_dim``, ``enable_camera/point/depth/track``), VGGT's state-dict
  keys (``aggregator.camera_token`` [1, 2, 1, embed_dim], ``aggregator.register_token``,
  ``aggregator.patch_embed.proj.*``, ``aggregator.frame_blocks.N.attn.qkv.weight`` ...) and
  its aggregator return value (``[B, S, 5 + P, 2 * embed_dim]`` per layer, ``patch_start_idx``
  = 5). It differs in size and depth of computation: 1 frame + 1 global block (VGGT-1B: 24 +
  24), each a linear-time token mixing (mean over the sequence, gated) through a 16-d
  bottleneck with layer scale (no norm, no MLP), and a
  patch embedding through 8 channels, so that 93 frames x 2 views at 518x518 fit in a CI test
  on a CPU; tokens stay 1024-d so the features are VGGT-1B's 2048-d.
- ``write_track4world_checkout(root)``: a checkout with Track4World's layout
  (``track4world/nets/model.py`` class ``Track4World`` taking ``**v1.json["model"]``,
  ``seqlen``, ``use_3d``, ``use_model``; ``DepthAnything3.from_pretrained`` in that module's
  namespace; ``get_fmaps(images, B, T, sw, is_training)``; ``flow_aggregator3d`` returning
  one [B, T, P, 256] tensor per block, 4 blocks; ``track4world/config/eval/v1.json``), a DA3
  snapshot folder (``config.json`` + ``model.safetensors``) and a checkpoint. Like upstream,
  its ConvNeXt context encoder (``ctx_encoder``) asks torchvision for ``convnext_tiny``'s
  pretrained weights when built with ``init_weights=True``, and ``DepthAnything3`` given a hub
  name asks the Hub: a loader that reaches for the network fails the socket-blocking test.
  Sizes are small (a 32-d backbone with a frame-local MLP block and a cross-frame mixing block,
  a 3-stage 4/8/16-channel ConvNeXt); the output width is Track4World's 256.
"""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

# ----------------------------------------------------------------------------- vggt

_VGGT_FILES = {
    "vggt/__init__.py": '"""Stand-in of facebookresearch/vggt (test-only; see tests/teacher_standins.py)."""\n',
    "vggt/models/__init__.py": "",
    "vggt/heads/__init__.py": "",
    "vggt/layers/__init__.py": """
        from .patch_embed import PatchEmbed
        from .block import Block
        from .layer_scale import LayerScale
        from .attention import Attention
    """,
    "vggt/layers/patch_embed.py": """
        import torch.nn as nn


        class PatchEmbed(nn.Module):
            '''[N, 3, H, W] -> [N, (H/p)*(W/p), embed_dim], row-major: a p x p conv to a few
            channels, then a linear map to embed_dim (VGGT-1B: one conv straight to 1024).'''

            def __init__(self, img_size=518, patch_size=14, in_chans=3, embed_dim=1024, inner=8):
                super().__init__()
                self.patch_size = patch_size
                self.proj = nn.Conv2d(in_chans, inner, patch_size, patch_size)
                self.expand = nn.Linear(inner, embed_dim)

            def forward(self, x):
                return self.expand(self.proj(x).flatten(2).transpose(1, 2))
    """,
    "vggt/layers/layer_scale.py": """
        import torch
        import torch.nn as nn


        class LayerScale(nn.Module):
            def __init__(self, dim, init_values=1e-5):
                super().__init__()
                self.gamma = nn.Parameter(init_values * torch.ones(dim))

            def forward(self, x):
                return x * self.gamma
    """,
    "vggt/layers/attention.py": """
        import torch.nn as nn


        class Attention(nn.Module):
            '''Token mixing with VGGT's attention parameter names (qkv, proj): each token's value
            plus the values averaged over the sequence, gated by its query against the mean key,
            through an inner width of num_heads * head_dim; linear in the sequence length.'''

            def __init__(self, dim, num_heads=2, head_dim=8, qkv_bias=True, proj_bias=True, qk_norm=True):
                super().__init__()
                inner = num_heads * head_dim
                self.qkv = nn.Linear(dim, 3 * inner, bias=qkv_bias)
                self.proj = nn.Linear(inner, dim, bias=proj_bias)

            def forward(self, x, pos=None):
                q, k, v = self.qkv(x).chunk(3, dim=-1)
                gate = (q * k.mean(dim=1, keepdim=True)).sigmoid()
                return self.proj(v + gate * v.mean(dim=1, keepdim=True))
    """,
    "vggt/layers/block.py": """
        import torch
        import torch.nn as nn

        from .attention import Attention
        from .layer_scale import LayerScale


        class Block(nn.Module):
            '''x + ls1 * attn(x): one attention with layer scale (VGGT's blocks also pre-normalise
            and add an MLP; left out so that 1024-wide tokens stay cheap on a CPU).'''

            def __init__(self, dim, num_heads=2, mlp_ratio=4.0, qkv_bias=True, proj_bias=True, ffn_bias=True,
                         init_values=0.01, qk_norm=True, rope=None, head_dim=8):
                super().__init__()
                self.attn = Attention(dim, num_heads, head_dim, qkv_bias, proj_bias, qk_norm)
                self.ls1 = LayerScale(dim, init_values)

            def forward(self, x, pos=None):
                return torch.addcmul(x, self.ls1.gamma, self.attn(x, pos=pos))
    """,
    "vggt/models/aggregator.py": """
        import torch
        import torch.nn as nn

        from vggt.layers import PatchEmbed
        from vggt.layers.block import Block

        _RESNET_MEAN = [0.485, 0.456, 0.406]
        _RESNET_STD = [0.229, 0.224, 0.225]


        class Aggregator(nn.Module):
            '''Alternating frame / global attention over [B, S, 3, H, W] images in [0, 1].'''

            def __init__(self, img_size=518, patch_size=14, embed_dim=1024, depth=1, num_heads=2, mlp_ratio=4.0,
                         num_register_tokens=4, block_fn=Block, qkv_bias=True, proj_bias=True, ffn_bias=True,
                         patch_embed="conv", aa_order=["frame", "global"], aa_block_size=1, qk_norm=True,
                         rope_freq=-1, init_values=0.01):
                super().__init__()
                self.patch_embed = PatchEmbed(img_size=img_size, patch_size=patch_size, in_chans=3, embed_dim=embed_dim)
                mk = lambda: block_fn(dim=embed_dim, num_heads=num_heads, mlp_ratio=mlp_ratio, qkv_bias=qkv_bias,  # noqa: E731
                                      proj_bias=proj_bias, ffn_bias=ffn_bias, init_values=init_values, qk_norm=qk_norm)
                self.frame_blocks = nn.ModuleList([mk() for _ in range(depth)])
                self.global_blocks = nn.ModuleList([mk() for _ in range(depth)])
                self.depth, self.aa_order, self.patch_size = depth, aa_order, patch_size
                self.camera_token = nn.Parameter(torch.randn(1, 2, 1, embed_dim))
                self.register_token = nn.Parameter(torch.randn(1, 2, num_register_tokens, embed_dim))
                self.patch_start_idx = 1 + num_register_tokens
                for name, value in (("_resnet_mean", _RESNET_MEAN), ("_resnet_std", _RESNET_STD)):
                    self.register_buffer(name, torch.FloatTensor(value).view(1, 1, 3, 1, 1), persistent=False)

            def forward(self, images):
                B, S, C_in, H, W = images.shape
                images = ((images - self._resnet_mean) / self._resnet_std).view(B * S, C_in, H, W)
                patches = self.patch_embed(images)
                _, P, C = patches.shape
                tokens = torch.cat([first_and_others(self.camera_token, B, S), first_and_others(self.register_token, B, S), patches], dim=1)
                P = tokens.shape[1]
                out = []
                for i in range(self.depth):
                    inter = {}
                    for kind in self.aa_order:
                        if kind == "frame":
                            tokens = self.frame_blocks[i](tokens.reshape(B * S, P, C))
                        else:
                            tokens = self.global_blocks[i](tokens.reshape(B, S * P, C))
                        inter[kind] = tokens.reshape(B, S, P, C)
                    out.append(torch.cat([inter["frame"], inter["global"]], dim=-1))
                return out, self.patch_start_idx


        def first_and_others(token, B, S):
            '''[1, 2, X, C] -> [B*S, X, C]: index 0 for the first frame, index 1 for the others.'''
            t = torch.cat([token[:, :1].expand(B, 1, *token.shape[2:]), token[:, 1:].expand(B, S - 1, *token.shape[2:])], dim=1)
            return t.reshape(B * S, *token.shape[2:])
    """,
    "vggt/heads/camera_head.py": """
        import torch.nn as nn


        class CameraHead(nn.Module):
            def __init__(self, dim_in=2048):
                super().__init__()
                self.trunk = nn.Sequential(nn.LayerNorm(dim_in), nn.Linear(dim_in, 9))
    """,
    "vggt/heads/dpt_head.py": """
        import torch.nn as nn


        class DPTHead(nn.Module):
            def __init__(self, dim_in=2048, output_dim=4, activation="inv_log", conf_activation="expp1"):
                super().__init__()
                self.norm = nn.LayerNorm(dim_in)
                self.out = nn.Linear(dim_in, output_dim)
    """,
    "vggt/heads/track_head.py": """
        import torch.nn as nn


        class TrackHead(nn.Module):
            def __init__(self, dim_in=2048, patch_size=14):
                super().__init__()
                self.feature_extractor = nn.Linear(dim_in, 8)
    """,
    "vggt/models/vggt.py": """
        import torch.nn as nn

        from vggt.heads.camera_head import CameraHead
        from vggt.heads.dpt_head import DPTHead
        from vggt.heads.track_head import TrackHead
        from vggt.models.aggregator import Aggregator


        class VGGT(nn.Module):
            def __init__(self, img_size=518, patch_size=14, embed_dim=1024,
                         enable_camera=True, enable_point=True, enable_depth=True, enable_track=True):
                super().__init__()
                self.aggregator = Aggregator(img_size=img_size, patch_size=patch_size, embed_dim=embed_dim)
                self.camera_head = CameraHead(dim_in=2 * embed_dim) if enable_camera else None
                self.point_head = DPTHead(dim_in=2 * embed_dim, output_dim=4) if enable_point else None
                self.depth_head = DPTHead(dim_in=2 * embed_dim, output_dim=2) if enable_depth else None
                self.track_head = TrackHead(dim_in=2 * embed_dim, patch_size=patch_size) if enable_track else None

            def forward(self, images, query_points=None):
                tokens, start = self.aggregator(images if images.dim() == 5 else images[None])
                return {"tokens": tokens[-1], "patch_start_idx": start}
    """,
}


def write_files(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        f = root / rel
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(textwrap.dedent(text).lstrip("\n"))


def write_vggt_package(root: Path) -> Path:
    """Write the ``vggt`` stand-in under ``root`` (put ``root`` on sys.path / PYTHONPATH)."""
    write_files(root, _VGGT_FILES)
    return root


def save_vggt_checkpoint(site: Path, path: Path, seed: int = 0) -> Path:
    """A ``model.pt`` of the stand-in's full VGGT (heads included, as a released checkpoint
    is), random weights with unit-scale special tokens and layer scales (so that the
    reference view's role shows in the features); built by importing the stand-in from
    ``site`` in a fresh namespace."""
    import importlib
    import sys

    import torch

    sys.path.insert(0, str(site))
    try:
        for m in [m for m in sys.modules if m == "vggt" or m.startswith("vggt.")]:
            del sys.modules[m]
        VGGT = importlib.import_module("vggt.models.vggt").VGGT
        torch.manual_seed(seed)
        model = VGGT()
        with torch.no_grad():
            model.aggregator.camera_token.normal_()
            model.aggregator.register_token.normal_()
            for name, p in model.named_parameters():
                if name.endswith("gamma"):
                    p.fill_(1.0)
        torch.save(model.state_dict(), path)
    finally:
        sys.path.remove(str(site))
        for m in [m for m in sys.modules if m == "vggt" or m.startswith("vggt.")]:
            del sys.modules[m]
    return path


# ----------------------------------------------------------------------------- track4world

_T4W_FILES = {
    "track4world/__init__.py": '"""Stand-in of TencentARC/Track4World (test-only; see tests/teacher_standins.py)."""\n',
    "track4world/config/eval/v1.json": json.dumps({"model": {
        "encoder": "dinov2_vitl14", "remap_output": "exp", "intermediate_layers": 4, "dim_upsample": [256, 128, 64],
        "dim_times_res_block_hidden": 2, "num_res_blocks": 2, "num_tokens_range": [1200, 1200],
        "last_conv_channels": 32, "last_conv_size": 1}}, indent=4) + "\n",
    "track4world/nets/blocks.py": """
        '''ConvNeXt context encoder: like upstream's, built with init_weights=True it copies
        torchvision's pretrained convnext_tiny weights (a download through torch.hub).'''
        from typing import List, NamedTuple, Optional

        import torch
        import torch.nn as nn
        import torch.nn.functional as F


        class CNBlockConfig(NamedTuple):
            input_channels: int
            out_channels: Optional[int]
            num_layers: int
            downsample: bool


        class LayerNorm2d(nn.LayerNorm):
            def forward(self, x):
                return super().forward(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


        class CNBlock(nn.Module):
            def __init__(self, dim, layer_scale=1e-6):
                super().__init__()
                self.block = nn.Sequential(nn.Conv2d(dim, dim, 7, padding=3, groups=dim), LayerNorm2d(dim, eps=1e-6),
                                           nn.Conv2d(dim, 2 * dim, 1), nn.GELU(), nn.Conv2d(2 * dim, dim, 1))
                self.layer_scale = nn.Parameter(torch.ones(dim, 1, 1) * layer_scale)

            def forward(self, x):
                return x + self.layer_scale * self.block(x)


        class ConvNeXt(nn.Module):
            def __init__(self, block_setting: List[CNBlockConfig], stochastic_depth_prob=0.0, layer_scale=1e-6, init_weights=True):
                super().__init__()
                c0 = block_setting[0].input_channels
                layers = [nn.Sequential(nn.Conv2d(3, c0, 8, 8), LayerNorm2d(c0, eps=1e-6))]  # upstream: 4x4, stride 4
                for cnf in block_setting:
                    layers.append(nn.Sequential(*[CNBlock(cnf.input_channels, layer_scale) for _ in range(cnf.num_layers)]))
                    if cnf.out_channels is not None:
                        conv = (nn.Conv2d(cnf.input_channels, cnf.out_channels, 2, 2) if cnf.downsample
                                else nn.Conv2d(cnf.input_channels, cnf.out_channels, 3, padding=2, dilation=2))
                        layers.append(nn.Sequential(LayerNorm2d(cnf.input_channels, eps=1e-6), conv))
                self.features = nn.Sequential(*layers)
                if init_weights:
                    from torchvision.models import ConvNeXt_Tiny_Weights, convnext_tiny

                    pretrained = convnext_tiny(weights=ConvNeXt_Tiny_Weights.DEFAULT).state_dict()
                    own = self.state_dict()
                    for k, v in pretrained.items():
                        if k == "features.4.1.weight":
                            v = F.interpolate(v, (3, 3), mode="bicubic", align_corners=True) * (4 / 9.0)
                        if k in own and own[k].shape == v.shape:  # the stand-in is smaller than convnext_tiny
                            own[k] = v
                    self.load_state_dict(own)

            def forward(self, x):
                return self.features(x)
    """,
    "track4world/nets/da3.py": """
        '''Depth-Anything-3-like backbone: 14-px patches, one frame-local block, then one block
        attending across all frames of the clip; inference_v2 returns depth, cameras and feats.'''
        import json
        from pathlib import Path

        import torch
        import torch.nn as nn
        import torch.nn.functional as F


        class DepthAnything3(nn.Module):
            def __init__(self, model_name="da3-giant", dim=32, **kwargs):
                super().__init__()
                self.model_name, self.dim = model_name, dim
                self.patch = nn.Conv2d(3, dim, 14, 14)
                self.local = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, dim))
                self.cross = nn.Linear(dim, dim)
                self.depth = nn.Conv2d(dim, 2, 1)

            @classmethod
            def from_pretrained(cls, repo_or_dir, **kwargs):
                folder = Path(repo_or_dir)
                if not folder.is_dir():  # a hub name: ask the Hub, as PyTorchModelHubMixin does
                    from huggingface_hub import snapshot_download

                    folder = Path(snapshot_download(str(repo_or_dir)))
                model = cls(**json.loads((folder / "config.json").read_text()))
                from safetensors.torch import load_file

                model.load_state_dict(load_file(str(folder / "model.safetensors")))
                return model.eval()

            def inference_v2(self, imgs, **kwargs):
                B, S, _, H, W = imgs.shape
                x = self.patch(imgs.reshape(B * S, 3, H, W))
                h, w = x.shape[-2:]
                tok = x.flatten(2).transpose(1, 2)
                tok = (tok + self.local(tok)).reshape(B, S, h * w, self.dim)  # per frame
                mixed = tok + self.cross(tok.mean(dim=1, keepdim=True))  # each patch sees that patch in every frame
                feats = torch.cat([tok, mixed], dim=-1)
                d = self.depth(mixed.reshape(B * S, h, w, self.dim).permute(0, 3, 1, 2)).reshape(B, S, 2, h, w)  # at patch resolution
                eye = torch.eye(3, 4, device=imgs.device).expand(B, S, 3, 4)
                K = torch.tensor([[w, 0, w / 2], [0, w, h / 2], [0, 0, 1.0]], device=imgs.device).expand(B, S, 3, 3)
                return {"depth": d[:, :, 0].exp(), "depth_conf": 1 + d[:, :, 1].exp(), "extrinsics": eye, "intrinsics": K, "feats": feats}
    """,
    "track4world/nets/model.py": """
        '''Track4World-like model: DA3 backbone -> dot_fc2 -> flow_aggregator3d (4 blocks over
        frames x patches), plus the ConvNeXt context encoder, as get_fmaps runs them.'''
        import warnings

        import torch
        import torch.nn as nn
        import torch.nn.functional as F

        from track4world.nets.blocks import CNBlockConfig, ConvNeXt
        from track4world.nets.da3 import DepthAnything3


        class FlowBlock(nn.Module):
            def __init__(self, dim):
                super().__init__()
                self.mix = nn.Linear(dim, dim)

            def forward(self, x):  # [B, S*P, C]: every token gets the clip's mean, mapped (global mixing)
                return x + self.mix(x.mean(dim=1, keepdim=True))


        class Global_Aggregator(nn.Module):
            def __init__(self, patch_size=14, embed_dim=256, depth=4):
                super().__init__()
                self.global_blocks = nn.ModuleList([FlowBlock(embed_dim) for _ in range(depth)])

            def forward(self, tokens, image, patch_start_idx=0):
                B, S, P, C = tokens.shape
                x, out = tokens.reshape(B, S * P, C), []
                for blk in self.global_blocks:
                    x = blk(x)
                    out.append(x.view(B, S, P, C))
                return out


        class Track4World(nn.Module):
            def __init__(self, encoder="dinov2_vitb14", intermediate_layers=4, dim_proj=512, dim_upsample=[256, 128, 128],
                         dim=128, hdim=128, seqlen=8, dim_times_res_block_hidden=1, num_res_blocks=1, remap_output="linear",
                         num_tokens_range=[1200, 2500], last_conv_channels=32, last_conv_size=1, use_3d=False,
                         use_model="base", **deprecated_kwargs):
                super().__init__()
                if deprecated_kwargs:
                    warnings.warn(f"ignored arguments: {deprecated_kwargs}")
                assert use_model == "depthanythingv3" and use_3d, "the stand-in has only the DA3 3D variant"
                self.use_model, self.seqlen, self.use_3d = use_model, seqlen, use_3d
                self.backbone = DepthAnything3.from_pretrained("depth-anything/DA3-GIANT-1.1")
                self.dim_feature, self.flow3d_dim, self.patch_start_idx = self.backbone.dim, 256, 0
                self.flow_aggregator3d = Global_Aggregator(patch_size=14, embed_dim=self.flow3d_dim, depth=4)
                block_setting = [CNBlockConfig(4, 8, 1, True), CNBlockConfig(8, 16, 1, False), CNBlockConfig(16, None, 1, False)]
                self.ctx_encoder = ConvNeXt(block_setting, stochastic_depth_prob=0.0, init_weights=True)
                self.dot_conv = nn.Conv2d(16, 8, 1)
                self.dot_fc2 = nn.Linear(self.dim_feature, self.flow3d_dim)

            def get_fmaps(self, images_, B, T, sw, is_training):
                _, _, H, W = images_.shape
                image_14 = F.interpolate(images_, (H // 14 * 14, W // 14 * 14), mode="bilinear", align_corners=False, antialias=True)
                with torch.no_grad():
                    results = self.backbone.inference_v2(image_14.reshape(B, T, 3, *image_14.shape[-2:]))
                global_features = results["feats"][..., -self.dim_feature:]
                flow3d = self.flow_aggregator3d(self.dot_fc2(global_features), image_14, patch_start_idx=self.patch_start_idx)
                ctx = self.dot_conv(self.ctx_encoder(images_))
                h, w = image_14.shape[-2] // 14, image_14.shape[-1] // 14
                fmaps3d = flow3d[-1].reshape(B * T, h, w, -1).permute(0, 3, 1, 2)  # upstream: resized to H/8 x W/8
                return fmaps3d, ctx, results["depth"], results["depth_conf"]
    """,
}


def write_track4world_checkout(root: Path, seed: int = 0, ctx_weights: bool = True) -> tuple[Path, Path, Path]:
    """(checkout, checkpoint, DA3 snapshot) under ``root``. The checkpoint holds every weight
    of the model (``ctx_encoder.*`` too, unless ``ctx_weights`` is False: a checkpoint that
    leaves the ConvNeXt to torchvision's pretrained weights)."""
    import importlib
    import sys
    from unittest import mock

    import torch
    from safetensors.torch import save_file

    repo, da3 = root / "Track4World", root / "DA3-GIANT-1.1"
    write_files(repo, _T4W_FILES)
    da3.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(repo))
    try:
        _drop_modules("track4world")
        torch.manual_seed(seed)
        blocks = importlib.import_module("track4world.nets.blocks")
        da3_mod = importlib.import_module("track4world.nets.da3")
        backbone = da3_mod.DepthAnything3(model_name="da3-giant", dim=32)
        (da3 / "config.json").write_text(json.dumps({"model_name": "da3-giant", "dim": 32}))
        save_file({k: v.contiguous() for k, v in backbone.state_dict().items()}, str(da3 / "model.safetensors"))
        model_mod = importlib.import_module("track4world.nets.model")
        plain = lambda bs, stochastic_depth_prob=0.0, init_weights=True: blocks.ConvNeXt(bs, stochastic_depth_prob, init_weights=False)  # noqa: E731
        with mock.patch.object(model_mod.DepthAnything3, "from_pretrained", lambda *_a, **_k: backbone), mock.patch.object(model_mod, "ConvNeXt", plain):
            model = model_mod.Track4World(**json.loads((repo / "track4world/config/eval/v1.json").read_text())["model"],
                                          seqlen=16, use_3d=True, use_model="depthanythingv3")
        sd = model.state_dict()
        if not ctx_weights:
            sd = {k: v for k, v in sd.items() if not k.startswith("ctx_encoder.")}
        ckpt = root / "track4world_da3.pth"
        torch.save(sd, ckpt)
    finally:
        sys.path.remove(str(repo))
        _drop_modules("track4world")
    return repo, ckpt, da3


def convnext_state_file(repo: Path, path: Path, seed: int = 1) -> Path:
    """A local weights file in torchvision's ``convnext_tiny`` state-dict format (``features.*``
    keys; ``features.4.1.weight`` the 2x2 downsampling conv, as torchvision has it) for the
    stand-in's context encoder size."""
    import importlib
    import sys

    import torch

    sys.path.insert(0, str(repo))
    try:
        _drop_modules("track4world")
        blocks = importlib.import_module("track4world.nets.blocks")
        torch.manual_seed(seed)
        bs = [blocks.CNBlockConfig(4, 8, 1, True), blocks.CNBlockConfig(8, 16, 1, False), blocks.CNBlockConfig(16, None, 1, False)]
        sd = blocks.ConvNeXt(bs, init_weights=False).state_dict()
        sd["features.4.1.weight"] = torch.randn(16, 8, 2, 2)
        sd["classifier.2.weight"] = torch.randn(10, 16)  # torchvision's head: not in the encoder, ignored
        torch.save(sd, path)
    finally:
        sys.path.remove(str(repo))
        _drop_modules("track4world")
    return path


def _drop_modules(name: str) -> None:
    import sys

    for m in [m for m in sys.modules if m == name or m.startswith(name + ".")]:
        del sys.modules[m]
