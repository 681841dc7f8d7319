"""The real-teacher adapters (VGGT, Track4World) driven end to end on CPU.

Two kinds of model behind the adapters' documented interfaces:
- real library code: ``vggt.models.aggregator.Aggregator`` with a tiny random-weight config,
  when the ``vggt`` package is importable (else skipped, with the reason);
- interface-conformant torch modules written here (``FakeVGGT``, ``FakeTrack4World``), whose
  outputs are known in closed form, so that slicing, reshape, view order, time index, batching
  and dtype handling are checked against independently computed values.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from pydantic import ValidationError

from focal_prep.config import DISFlowTeacherParams, Track4WorldTeacherParams, VGGTTeacherParams
from focal_prep.errors import ConfigError, DataError
from focal_prep.teachers import gpu
from focal_prep.teachers import vggt as vggt_mod
from focal_prep.teachers.preprocess import VGGTPreprocess
from focal_prep.teachers.track4world import IMAGENET_MEAN, IMAGENET_STD, Track4WorldMotionTeacher, check_paths
from focal_prep.teachers.vggt import VGGTGeometryTeacher, load_vggt, read_vggt_checkpoint

HAS_VGGT = importlib.util.find_spec("vggt") is not None


def frames_uint8(B: int, V: int, H: int, W: int, seed: int = 0) -> np.ndarray:
    """Smooth random images (bicubic resampling of noise behaves like real images)."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (B, V, max(2, H // 8), max(2, W // 8), 3), dtype=np.uint8)
    return np.stack([np.stack([cv2.resize(small[b, v], (W, H), interpolation=cv2.INTER_LINEAR) for v in range(V)]) for b in range(B)])


# ----------------------------------------------------------------------------- VGGT fakes


class FakeAggregator(torch.nn.Module):
    """Honours ``model.aggregator(images) -> (layers, patch_start_idx)``.

    Per patch token: frame part = (mean R, G, B of the 14-px patch, reference flag: 1 for view
    0 as VGGT's first camera token, 0 otherwise); global part = the frame part averaged over
    all views and patches of the same batch element (attention never crosses frames). The 5
    special tokens are 1000, and an earlier layer holds -1: a wrong slice or layer shows.
    """

    patch_start_idx = 5

    def __init__(self, out_dtype: torch.dtype = torch.float32, oom_above: int | None = None) -> None:
        super().__init__()
        self.out_dtype, self.oom_above, self.calls = out_dtype, oom_above, []

    def forward(self, images: torch.Tensor):
        B, V, _, h, w = images.shape
        self.calls.append(B)
        if self.oom_above is not None and B > self.oom_above:
            raise torch.cuda.OutOfMemoryError("CUDA out of memory (fake)")
        mean = F.avg_pool2d(images.reshape(B * V, 3, h, w), 14).reshape(B, V, 3, -1).permute(0, 1, 3, 2)  # [B,V,P,3] row-major
        flag = torch.zeros(B, V, mean.shape[2], 1)
        flag[:, 0] = 1.0
        frame = torch.cat([mean, flag], dim=-1)
        glob = frame.mean(dim=(1, 2), keepdim=True).expand_as(frame)
        patches = torch.cat([frame, glob], dim=-1)
        special = torch.full((B, V, 5, 8), 1000.0)
        last = torch.cat([special, patches], dim=2).to(self.out_dtype)
        return [torch.full_like(last, -1.0), last], self.patch_start_idx


def geo_params(**kw) -> VGGTTeacherParams:
    return VGGTTeacherParams(checkpoint=Path("unused-model.pt"), **kw)


def fake_vggt_teacher(**kw) -> VGGTGeometryTeacher:
    agg = FakeAggregator(**{k: kw.pop(k) for k in ("out_dtype", "oom_above") if k in kw})
    return VGGTGeometryTeacher(geo_params(**kw), model=SimpleNamespace(aggregator=agg), dim=8, device="cpu")


def patch_means(img: np.ndarray) -> np.ndarray:
    """[h, w, 3] -> [rows*cols, 3] mean colour per 14-px patch, row-major (numpy, independent)."""
    h, w = img.shape[:2]
    return img.reshape(h // 14, 14, w // 14, 14, 3).mean(axis=(1, 3)).reshape(-1, 3)


def test_vggt_prepare_is_vggts_preprocessing_unnormalised():
    t = fake_vggt_teacher()
    frames = frames_uint8(2, 2, 48, 64)
    x = t.prepare(frames)
    assert x.dtype == torch.float32 and tuple(x.shape) == (2, 2, 3, 392, 518)  # 64x48 -> 518x392 (28x37)
    ref = VGGTPreprocess("crop").apply(frames[1, 1])
    np.testing.assert_array_equal(x[1, 1].permute(1, 2, 0).numpy(), ref)
    assert 0.0 <= float(x.min()) and float(x.max()) <= 1.0  # in [0, 1]: the model normalises itself
    assert x.is_pinned() == torch.cuda.is_available()


def test_vggt_forward_slices_tokens_reshapes_row_major_and_keeps_view_order():
    t = fake_vggt_teacher()
    frames = frames_uint8(2, 2, 48, 64, seed=1)
    out = t.forward(t.prepare(frames))
    assert out.dtype == torch.float32 and tuple(out.shape) == (2, 2, 28 * 37, 8) and out.device.type == "cpu"
    for b in range(2):
        for v in range(2):
            img = VGGTPreprocess("crop").apply(frames[b, v])
            np.testing.assert_allclose(out[b, v, :, :3].numpy(), patch_means(img), atol=1e-5)
    assert (out[:, 0, :, 3] == 1).all() and (out[:, 1, :, 3] == 0).all()  # view 0 is the reference
    swapped = t.forward(t.prepare(frames[:, ::-1].copy()))
    torch.testing.assert_close(swapped[:, 0, :, :3], out[:, 1, :, :3])  # content follows its view ...
    assert (swapped[:, 0, :, 3] == 1).all()  # ... and the reference role stays at position 0
    assert not torch.equal(swapped[:, 0], out[:, 1])  # so the same image gets other features there


def test_vggt_batching_is_exact():
    t = fake_vggt_teacher()
    frames = frames_uint8(3, 2, 40, 40, seed=2)
    together = t.forward(t.prepare(frames))
    for b in range(3):
        torch.testing.assert_close(t.forward(t.prepare(frames[b : b + 1]))[0], together[b], rtol=0, atol=0)


def test_vggt_low_precision_output_comes_back_float32():
    t = fake_vggt_teacher(out_dtype=torch.bfloat16)
    out = t.forward(t.prepare(frames_uint8(1, 1, 28, 28)))
    assert out.dtype == torch.float32 and out.shape[-1] == 8


def test_vggt_forward_halves_the_batch_on_out_of_memory():
    t = fake_vggt_teacher(oom_above=2, batch_frames=8)
    frames = frames_uint8(5, 1, 28, 28, seed=3)
    out = t.forward(t.prepare(frames))
    assert out.shape[0] == 5 and t._batch == 2
    assert t.model.aggregator.calls[:2] == [5, 2]  # 5 frames failed, then chunks of 2, 2, 1
    ref = fake_vggt_teacher().forward(t.prepare(frames))
    torch.testing.assert_close(out, ref)


def test_vggt_wrong_token_count_is_a_named_error():
    class Short(FakeAggregator):
        patch_start_idx = 4  # claims 4 special tokens but emits 5

    t = VGGTGeometryTeacher(geo_params(), model=SimpleNamespace(aggregator=Short()), dim=8, device="cpu")
    with pytest.raises(ConfigError, match="patch_start_idx"):
        t.forward(t.prepare(frames_uint8(1, 1, 28, 28)))


def test_vggt_grid_and_bad_image_sizes():
    t = fake_vggt_teacher()
    assert t.grid_map(480, 640).grid == (28, 37)
    with pytest.raises(ConfigError, match="empty patch grid"):
        t.grid_map(5, 4000)  # 518 wide -> 0.6 px tall: no patch row
    with pytest.raises(ConfigError, match="empty patch grid"):  # the same at plan time, without a model
        VGGTGeometryTeacher.check_frame_size(geo_params(), 5, 4000)
    with pytest.raises(ConfigError, match="empty patch grid"):  # pad: a 37x37 grid, but the image would be 0 px tall
        VGGTGeometryTeacher.check_frame_size(geo_params(mode="pad"), 5, 4000)
    assert Track4WorldMotionTeacher.check_frame_size(motion_params(), 480, 640).grid == (45, 45)
    with pytest.raises(ValueError, match="uint8"):
        t.prepare(np.zeros((1, 1, 28, 28, 3), np.float32))


# ----------------------------------------------------------------------------- VGGT loading


def test_vggt_checkpoint_errors(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        read_vggt_checkpoint(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="cannot be read"):
        read_vggt_checkpoint(junk)
    other = tmp_path / "other.pt"
    torch.save({"encoder.weight": torch.zeros(2)}, other)
    with pytest.raises(ConfigError, match="not a VGGT checkpoint"):
        read_vggt_checkpoint(other)
    small = tmp_path / "small.pt"
    torch.save({"aggregator.camera_token": torch.zeros(1, 2, 1, 64), "aggregator.frame_blocks.0.attn.qkv.weight": torch.zeros(1)}, small)
    with pytest.raises(ConfigError, match="2048"):
        read_vggt_checkpoint(small)
    (tmp_path / "folder").mkdir()
    with pytest.raises(ConfigError, match="neither model.safetensors nor model.pt"):
        read_vggt_checkpoint(tmp_path / "folder")


def test_vggt_missing_package_says_how_to_install(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "vggt.models.vggt", None)  # import fails even where vggt is installed
    with pytest.raises(ConfigError, match="git source"):
        load_vggt(tmp_path / "model.pt", "cpu")
    monkeypatch.setattr(vggt_mod.importlib.util, "find_spec", lambda name: None)
    (tmp_path / "model.pt").write_bytes(b"w")
    with pytest.raises(ConfigError, match="pip install"):  # at plan time: describe() finds no vggt
        VGGTGeometryTeacher.describe(VGGTTeacherParams(checkpoint=tmp_path / "model.pt"))


def test_vggt_describe_hashes_without_loading(monkeypatch, tmp_path):
    pkg = tmp_path / "site" / "vggt"
    (pkg / "models").mkdir(parents=True)
    (pkg / "layers").mkdir()
    for f in (pkg / "__init__.py", pkg / "models" / "__init__.py"):
        f.write_text("raise RuntimeError('describe must not import vggt')\n")
    (pkg / "models" / "aggregator.py").write_text("# aggregator v1\n")
    (pkg / "layers" / "block.py").write_text("# block\n")
    monkeypatch.delitem(sys.modules, "vggt", raising=False)
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(b"weights")
    params = VGGTTeacherParams(checkpoint=ckpt)
    d = VGGTGeometryTeacher.describe(params)
    assert d["dim"] == 2048 and d["preprocessing"]["name"] == "vggt.load_and_preprocess_images" and "[-1]" in d["layer"]
    import hashlib

    assert d["checkpoint_sha256"] == hashlib.sha256(b"weights").hexdigest()
    (pkg / "models" / "aggregator.py").write_text("# aggregator v2\n")
    assert VGGTGeometryTeacher.describe(params)["code_sha256"] != d["code_sha256"]  # the code is part of the identity


def test_vggt_config_needs_a_checkpoint():
    with pytest.raises(ValidationError, match="checkpoint\n  Field required"):
        VGGTTeacherParams()


# ----------------------------------------------------------------------------- real vggt Aggregator


@pytest.mark.skipif(not HAS_VGGT, reason="vggt is not installed (on no package index; README 'Real teachers' says how)")
def test_real_vggt_aggregator_tiny_config():
    from vggt.models.aggregator import Aggregator

    torch.manual_seed(0)
    agg = Aggregator(img_size=70, embed_dim=64, depth=2, num_heads=4, patch_embed="conv").eval()
    with torch.no_grad():  # random weights; special tokens and layer scales at unit scale so view 0's role is visible
        agg.camera_token.normal_()
        agg.register_token.normal_()
        for name, prm in agg.named_parameters():
            if name.endswith("gamma"):
                prm.fill_(1.0)
    t = VGGTGeometryTeacher(geo_params(), model=SimpleNamespace(aggregator=agg), dim=128, device="cpu")
    frames = frames_uint8(2, 2, 30, 300, seed=4)  # 300x30 -> 518x56: a 4 x 37 grid keeps the test fast
    x = t.prepare(frames)
    out = t.forward(x)
    assert tuple(out.shape) == (2, 2, 4 * 37, 128) and out.dtype == torch.float32
    assert torch.isfinite(out).all()
    with torch.inference_mode():
        layers, start = agg(x)
    assert start == 5 and len(layers) == 2
    torch.testing.assert_close(out, layers[-1][:, :, 5:].float())
    torch.testing.assert_close(t.forward(x[1:]), out[1:], rtol=1e-5, atol=1e-5)  # batching along B is exact
    swapped = t.forward(x[:, [1, 0]])
    assert (swapped[:, 1] - out[:, 0]).abs().max() > 1e-3  # the same image as a non-reference view differs


@pytest.mark.skipif(not HAS_VGGT, reason="vggt is not installed (on no package index; README 'Real teachers' says how)")
def test_real_vggt_checkpoint_loads_through_the_vggt_class(monkeypatch, tmp_path):
    """load_vggt on a model.pt and a from_pretrained-style folder written by the real VGGT class
    (VGGT-1B's width 1024, but a 1-layer conv-embed aggregator so that it fits in a test)."""
    import functools

    import vggt.models.vggt as vv
    from safetensors.torch import save_file

    monkeypatch.setattr(vv, "Aggregator", functools.partial(vv.Aggregator, depth=1, patch_embed="conv"))
    torch.manual_seed(0)
    src = vv.VGGT(enable_camera=False, enable_point=False, enable_depth=False, enable_track=False)
    sd = {**src.state_dict(), "camera_head.trunk.0.norm1.weight": torch.ones(2048)}  # a head's weight: ignored
    torch.save(sd, tmp_path / "model.pt")
    (tmp_path / "hf").mkdir()
    save_file({k: v.contiguous() for k, v in sd.items()}, str(tmp_path / "hf" / "model.safetensors"))
    (tmp_path / "hf" / "config.json").write_text('{"img_size": 518, "patch_size": 14, "embed_dim": 1024}')
    for ckpt in (tmp_path / "model.pt", tmp_path / "hf"):
        m = load_vggt(ckpt, "cpu")
        assert not m.training and m.camera_head is None and m.depth_head is None  # only the aggregator runs
        torch.testing.assert_close(m.aggregator.camera_token, src.aggregator.camera_token)
        t = VGGTGeometryTeacher(geo_params(), model=m, device="cpu")
        out = t.forward(t.prepare(frames_uint8(1, 2, 20, 280, seed=5)))
        assert tuple(out.shape) == (1, 2, 3 * 37, 2048)  # 280x20 -> 518x42
    del sd["aggregator.frame_blocks.0.attn.proj.weight"]
    torch.save(sd, tmp_path / "broken.pt")
    with pytest.raises(ConfigError, match="aggregator weights missing"):
        load_vggt(tmp_path / "broken.pt", "cpu")


# ----------------------------------------------------------------------------- Track4World fakes


class FakeFlowAggregator3D(torch.nn.Module):
    """4 'global attention' blocks: each adds the mean over time and patches; the output is the
    list of block outputs [1, T, P, 256] (upstream's shape)."""

    def __init__(self) -> None:
        super().__init__()
        self.calls = 0

    def forward(self, x: torch.Tensor):
        self.calls += 1
        outs = []
        for k in range(4):
            x = x + 0.5 * x.mean(dim=(1, 2), keepdim=True) + k
            outs.append(x)
        return outs


class FakeTrack4World(torch.nn.Module):
    """Honours ``get_fmaps(x, 1, T, None, False)`` running ``flow_aggregator3d`` once: the 640
    input resized to 630 (bilinear, antialias, as upstream), 14-px patch means -> a fixed
    3 -> 256 projection (plus 100*t, so the time index shows) -> flow_aggregator3d."""

    def __init__(self, runs: int = 1) -> None:
        super().__init__()
        self.flow_aggregator3d = FakeFlowAggregator3D()
        g = torch.Generator().manual_seed(0)
        self.register_buffer("proj", torch.randn(3, 256, generator=g))
        self.runs = runs

    def tokens(self, x: torch.Tensor) -> torch.Tensor:
        T = x.shape[0]
        x = F.interpolate(x, (630, 630), mode="bilinear", align_corners=False, antialias=True)
        p = F.avg_pool2d(x, 14).reshape(T, 3, -1).permute(0, 2, 1)  # [T, 2025, 3] row-major
        return (p @ self.proj + 100.0 * torch.arange(T, device=x.device).view(T, 1, 1))[None]

    def get_fmaps(self, images_, B, T, sw, is_training):
        assert (B, T, sw, is_training) == (1, images_.shape[0], None, False)
        for _ in range(self.runs):
            self.flow_aggregator3d(self.tokens(images_))
        return ("fmaps", "ctxfeats", "...")  # ignored by the teacher

    def infer(self, *a, **k):
        raise AssertionError("the teacher must never call infer()")


def motion_params(**kw) -> Track4WorldTeacherParams:
    return Track4WorldTeacherParams(repo=Path("t4w"), checkpoint=Path("t4w.pth"), da3_snapshot=Path("da3"), **kw)


def test_track4world_prepare_resizes_to_640_and_normalises_once():
    t = Track4WorldMotionTeacher(motion_params(), model=FakeTrack4World(), device="cpu")
    clip = frames_uint8(1, 11, 64, 80, seed=5)[0]
    x = t.prepare(clip)
    assert tuple(x.shape) == (11, 3, 640, 640) and x.dtype == torch.float32
    ref = (cv2.resize(clip[3], (640, 640), interpolation=cv2.INTER_LINEAR) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
    np.testing.assert_allclose(x[3].permute(1, 2, 0).numpy(), ref, atol=1e-5)
    with pytest.raises(ValueError, match="clip"):
        t.prepare(clip[:1])


def test_track4world_reads_the_last_block_at_batch0_time0_through_a_hook():
    model = FakeTrack4World()
    t = Track4WorldMotionTeacher(motion_params(), model=model, device="cpu")
    clip = frames_uint8(1, 11, 64, 80, seed=6)[0]
    x = t.prepare(clip)
    out = t.forward(x)
    assert tuple(out.shape) == (2025, 256) and out.dtype == torch.float32
    ref = model.flow_aggregator3d(model.tokens(x))
    torch.testing.assert_close(out, ref[-1][0, 0])  # last block, time 0
    assert not torch.allclose(out, ref[-2][0, 0]) and not torch.allclose(out, ref[-1][0, 1])
    assert not model.flow_aggregator3d._forward_hooks  # the hook is removed
    changed = clip.copy()
    changed[-1] = 255 - changed[-1]
    assert not torch.allclose(t.forward(t.prepare(changed)), out)  # the anchor's features see the future frames


def test_track4world_contract_violations_are_named_errors():
    twice = Track4WorldMotionTeacher(motion_params(), model=FakeTrack4World(runs=2), device="cpu")
    x = twice.prepare(frames_uint8(1, 3, 32, 32)[0])
    with pytest.raises(ConfigError, match="ran 2 times"):
        twice.forward(x)
    assert not twice.model.flow_aggregator3d._forward_hooks

    class Wide(FakeTrack4World):
        def tokens(self, x):
            return super().tokens(x)[:, :, :100]

    wide = Track4WorldMotionTeacher(motion_params(), model=Wide(), device="cpu")
    with pytest.raises(ConfigError, match="expected"):
        wide.forward(x)


def test_track4world_paths_checked_at_plan_time(tmp_path):
    with pytest.raises(ValidationError, match="repo\n  Field required"):
        Track4WorldTeacherParams(checkpoint=Path("x"), da3_snapshot=Path("y"))
    repo = tmp_path / "Track4World"
    p = Track4WorldTeacherParams(repo=repo, checkpoint=tmp_path / "t.pth", da3_snapshot=tmp_path / "da3")
    with pytest.raises(ConfigError, match="not a Track4World checkout"):
        check_paths(p)
    (repo / "track4world" / "nets").mkdir(parents=True)
    (repo / "track4world" / "nets" / "model.py").write_text("")
    (repo / "track4world" / "config" / "eval").mkdir(parents=True)
    (repo / "track4world" / "config" / "eval" / "v1.json").write_text("{}")
    with pytest.raises(ConfigError, match="checkpoint not found"):
        check_paths(p)
    (tmp_path / "t.pth").write_bytes(b"w")
    with pytest.raises(ConfigError, match="DA3 snapshot"):
        check_paths(p)
    (tmp_path / "da3").mkdir()
    (tmp_path / "da3" / "config.json").write_text("{}")
    d = Track4WorldMotionTeacher.describe(p)
    assert d["dim"] == 256 and "flow_aggregator3d output [-1]" in d["layer"] and "[batch 0, time 0]" in d["layer"]
    assert d["preprocessing"]["normalize"]["mean"] == list(IMAGENET_MEAN)


# ----------------------------------------------------------------------------- gpu helpers


def test_resolve_dtype():
    assert gpu.resolve_dtype("auto", "cpu") == "fp32"
    assert gpu.resolve_dtype("auto", "cuda:0", (8, 0)) == "bf16"
    assert gpu.resolve_dtype("auto", "cuda:0", (7, 5)) == "fp16"
    assert gpu.resolve_dtype("fp16", "cuda:0", (9, 0)) == "fp16"
    with pytest.raises(ConfigError, match="needs a CUDA device"):
        gpu.resolve_dtype("bf16", "cpu")


def test_oom_fallback_halves_down_to_one_then_names_the_frame():
    seen = []

    def fwd(chunk):
        seen.append(int(chunk.shape[0]))
        if chunk.shape[0] > 3:
            raise torch.cuda.OutOfMemoryError("fake")
        return chunk * 2

    x = torch.arange(10.0)
    out, size = gpu.forward_with_oom_fallback(fwd, x, 16)
    torch.testing.assert_close(out, x * 2)
    assert size == 2 and seen[:3] == [10, 5, 2]

    def never(chunk):
        raise torch.cuda.OutOfMemoryError("fake")

    with pytest.raises(gpu.TeacherOutOfMemoryError, match="frame 40"):
        gpu.forward_with_oom_fallback(never, x, 4, what="VGGT", frames=list(range(40, 50)))

    def other(chunk):
        raise RuntimeError("not an OOM")

    with pytest.raises(RuntimeError, match="not an OOM"):
        gpu.forward_with_oom_fallback(other, x, 4)


def test_non_finite_features_name_the_frame():
    f = torch.zeros(4, 2, 6, 3)
    gpu.check_finite_features(f, "geometry teacher features", episode=3, frames=[10, 11, 12, 13])
    f[2, 1, 0, 0] = float("nan")
    with pytest.raises(DataError, match="episode 3, frame 12"):
        gpu.check_finite_features(f, "geometry teacher features", episode=3, frames=[10, 11, 12, 13])
    f[2, 1, 0, 0] = 0
    f[1, 0, 0, 0] = float("inf")
    with pytest.raises(DataError, match="frame 11"):
        gpu.check_finite_features(f, "geometry teacher features", episode=3, frames=[10, 11, 12, 13])


def test_factory_builds_the_real_kinds_and_checks_the_checkpoint(tmp_path):
    from focal_prep.teachers import make_geometry_teacher, make_motion_teacher

    with pytest.raises(ConfigError, match="not found"):
        make_geometry_teacher(VGGTTeacherParams(checkpoint=tmp_path / "none.pt", device="cpu"))
    with pytest.raises(ConfigError, match="not a Track4World checkout"):
        make_motion_teacher(Track4WorldTeacherParams(repo=tmp_path, checkpoint=tmp_path / "t.pth", da3_snapshot=tmp_path, device="cpu"))


# ----------------------------------------------------------------------------- on a GPU (scripts/gpu_check.sh)

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device (run scripts/gpu_check.sh on a GPU machine)")


@needs_cuda
def test_gpu_vggt_path_pinned_async_autocast_and_float32_on_device():
    agg = FakeAggregator()
    t = VGGTGeometryTeacher(geo_params(), model=SimpleNamespace(aggregator=agg), dim=8)  # worker_device(): cuda:0
    assert t.device == "cuda:0" and t.precision in ("bf16", "fp16")
    frames = frames_uint8(3, 2, 48, 64, seed=7)
    x = t.prepare(frames)
    assert x.is_pinned()
    out = t.forward(x)
    assert out.device.type == "cuda" and out.dtype == torch.float32
    ref = fake_vggt_teacher().forward(x.cpu())
    torch.testing.assert_close(out.cpu(), ref, rtol=2e-2, atol=2e-2)  # autocast precision


@needs_cuda
def test_gpu_real_out_of_memory_halves_to_one_frame_then_names_it():
    total = torch.cuda.get_device_properties(0).total_memory

    class Greedy(FakeAggregator):
        def forward(self, images):  # needs 0.6 of the GPU per frame: only a batch of 1 fits
            self.calls.append(images.shape[0])
            block = torch.empty(int(0.6 * total) * images.shape[0], dtype=torch.uint8, device=images.device)
            del block
            return super().forward(images.cpu())

    t = VGGTGeometryTeacher(geo_params(batch_frames=4), model=SimpleNamespace(aggregator=Greedy()), dim=8)
    out = t.forward(t.prepare(frames_uint8(3, 1, 28, 28)))
    assert out.shape[0] == 3 and t._batch == 1 and t.model.aggregator.calls[:3] == [3, 1, 1]

    class Hopeless(FakeAggregator):
        def forward(self, images):
            torch.empty(2 * total, dtype=torch.uint8, device=images.device)

    h = VGGTGeometryTeacher(geo_params(), model=SimpleNamespace(aggregator=Hopeless()), dim=8)
    with pytest.raises(gpu.TeacherOutOfMemoryError, match="batch of 1"):
        h.forward(h.prepare(frames_uint8(2, 1, 28, 28)))


@needs_cuda
def test_gpu_track4world_fp16_autocast_on_device():
    model = FakeTrack4World().cuda()
    t = Track4WorldMotionTeacher(motion_params(), model=model)
    assert t.precision == "fp16"
    x = t.prepare(frames_uint8(1, 11, 64, 80, seed=8)[0])
    out = t.forward(x)
    assert out.device.type == "cuda" and out.dtype == torch.float32 and tuple(out.shape) == (2025, 256)
    cpu_model = FakeTrack4World()
    ref = Track4WorldMotionTeacher(motion_params(), model=cpu_model, device="cpu").forward(x.cpu())
    torch.testing.assert_close(out.cpu(), ref, rtol=1e-2, atol=0.5)  # fp16 of values ~1e2-1e3


@needs_cuda
@pytest.mark.skipif(not HAS_VGGT, reason="vggt is not installed (on no package index; README 'Real teachers' says how)")
def test_gpu_real_vggt_aggregator_bf16_matches_fp32():
    from vggt.models.aggregator import Aggregator

    torch.manual_seed(0)
    agg = Aggregator(img_size=70, embed_dim=64, depth=2, num_heads=4, patch_embed="conv").eval().cuda()
    t16 = VGGTGeometryTeacher(geo_params(), model=SimpleNamespace(aggregator=agg), dim=128)
    t32 = VGGTGeometryTeacher(geo_params(dtype="fp32"), model=SimpleNamespace(aggregator=agg), dim=128)
    x = t16.prepare(frames_uint8(4, 2, 96, 128, seed=9))
    a, b = t16.forward(x), t32.forward(x)
    assert a.device.type == "cuda" and a.dtype == torch.float32
    rel = float((a - b).norm() / b.norm())
    assert rel < 0.05, rel
    torch.testing.assert_close(t32.forward(x[2:]), b[2:], rtol=1e-4, atol=1e-4)  # batching along B is exact on the GPU too


def test_teacher_paths_resolve_against_the_config_folder():
    from focal_prep.teachers.base import with_resolved_paths

    cfg = SimpleNamespace(path=lambda p: p if p.is_absolute() else Path("/runs/a") / p)
    p = with_resolved_paths(motion_params(), cfg)
    assert (p.repo, p.checkpoint, p.da3_snapshot) == (Path("/runs/a/t4w"), Path("/runs/a/t4w.pth"), Path("/runs/a/da3"))
    ref = DISFlowTeacherParams()
    assert with_resolved_paths(ref, cfg) is ref  # nothing to resolve
