"""Teacher-stage throughput against the pure forward pass of the same model, same batches, same run.

Whole path = the geometry stage's own loop (``focal_prep.stages.teacher_pass``): the exact
coverage of every atom of every frame and view (``episode_atoms``' math), then ``run_teacher``:
VGGT preprocessing on prefetch threads ahead of the model (``focal_prep.teachers.prefetch``),
pinned host tensors and a non-blocking copy, the adapter's forward
(``VGGTGeometryTeacher.forward``: autocast, token slicing, float32), the coverage-weighted
reduction per atom on the model's device (``focal_prep.math.pooling.atom_sums``), only the
small sums back to the host. Not included: video decoding and writing ``atoms.npz``.
Baseline: ``model.aggregator(images)`` alone on the same batches, already preprocessed and on
the device.

    python benchmarks/teacher_throughput.py                     # CPU, small module
    python benchmarks/teacher_throughput.py --device cuda       # GPU (tiny real VGGT if installed)

The ratio (whole / pure forward frames/s) is the overhead of everything but the model; the
goal on a GPU is >= 0.85. With ``--model auto`` the tiny real ``vggt`` Aggregator runs when the
package is installed, else ``SmallAggregator`` below (same interface, a few transformer layers).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


# --------------------------------------------------------------- models


def small_aggregator(dim: int = 64, layers: int = 2) -> Any:
    """An interface-conformant stand-in for VGGT's aggregator: 14-px conv patch embedding,
    5 special tokens, ``layers`` transformer layers within each view (frame attention) and
    across views (global attention); returns ([B,V,5+P,2*dim] per layer, 5)."""
    import torch

    class SmallAggregator(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.embed = torch.nn.Conv2d(3, dim, 14, 14)
            self.special = torch.nn.Parameter(torch.randn(1, 2, 5, dim))
            mk = lambda: torch.nn.TransformerEncoderLayer(dim, 4, 2 * dim, dropout=0.0, batch_first=True)  # noqa: E731
            self.frame = torch.nn.ModuleList(mk() for _ in range(layers))
            self.glob = torch.nn.ModuleList(mk() for _ in range(layers))

        def forward(self, images):
            B, V, _, h, w = images.shape
            x = self.embed(images.reshape(B * V, 3, h, w)).flatten(2).transpose(1, 2)  # [BV, P, C] row-major
            sp = torch.cat([self.special[:, :1], self.special[:, 1:].expand(1, V - 1, 5, dim)], 1) if V > 1 else self.special[:, :1]
            x = torch.cat([sp.expand(B, V, 5, dim).reshape(B * V, 5, dim), x], 1)
            T = x.shape[1]
            outs = []
            for f, g in zip(self.frame, self.glob):
                x = f(x)
                fo = x.reshape(B, V, T, dim)
                x = g(x.reshape(B, V * T, dim)).reshape(B * V, T, dim)
                outs.append(torch.cat([fo, x.reshape(B, V, T, dim)], -1))
            return outs, 5

    return SmallAggregator().eval()


def build_model(kind: str) -> tuple[Any, int, str]:
    import importlib.util

    import torch

    torch.manual_seed(0)
    if kind == "vggt-1b":  # the published VGGT-1B aggregator: Aggregator()'s defaults, random weights (no download)
        from vggt.models.aggregator import Aggregator

        agg = Aggregator().eval().requires_grad_(False)
        n = sum(p.numel() for p in agg.parameters())
        return agg, 2048, f"vggt Aggregator() = VGGT-1B's published config ({n / 1e6:.0f}M parameters, random weights) [real library]"
    if kind == "vggt-tiny" or (kind == "auto" and importlib.util.find_spec("vggt") is not None):
        from vggt.models.aggregator import Aggregator

        return Aggregator(img_size=70, embed_dim=64, depth=2, num_heads=4, patch_embed="conv").eval(), 128, "vggt Aggregator(img_size=70, embed_dim=64, depth=2, num_heads=4, conv) [real library]"
    return small_aggregator(), 128, "SmallAggregator (interface-conformant, 2+2 transformer layers, dim 64)"


# --------------------------------------------------------------- benchmark


def make_episode(n_frames: int, views: int, size: int, atoms: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Smooth random frames uint8 [T,V,H,W,3] and an atom label map per frame and view [T,V,H,W]."""
    import cv2

    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (n_frames, views, size // 8, size // 8, 3), dtype=np.uint8)
    frames = np.stack([np.stack([cv2.resize(small[t, v], (size, size)) for v in range(views)]) for t in range(n_frames)])
    yy, xx = np.mgrid[:size, :size]
    labels = np.stack([np.stack([((xx + 3 * t + 7 * v) // max(1, size // atoms)) % atoms for v in range(views)]) for t in range(n_frames)]).astype(np.int32)
    del yy
    return frames, labels


def run(args: argparse.Namespace) -> dict[str, float]:
    import torch

    from focal_prep.config import VGGTTeacherParams
    from focal_prep.math.atoms import frame_atom_coverage
    from focal_prep.stages.teacher_pass import run_teacher
    from focal_prep.teachers.gpu import autocast
    from focal_prep.teachers.vggt import VGGTGeometryTeacher

    if args.threads:
        torch.set_num_threads(args.threads)
    agg, dim, model_name = args.built if getattr(args, "built", None) else build_model(args.model)
    params = VGGTTeacherParams(checkpoint=Path("unused"), batch_frames=args.batch, dtype=args.dtype, device=args.device)
    teacher = VGGTGeometryTeacher(params, model=SimpleNamespace(aggregator=agg), dim=dim)
    dev = teacher.device
    agg.to(dev)
    if dev.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    frames, labels = make_episode(args.frames, args.views, args.size, args.atoms)
    gm = teacher.grid_map(args.size, args.size)
    mats = gm.matrices()
    batches = [np.arange(b, min(args.frames, b + args.batch)) for b in range(0, args.frames, args.batch)]
    sync = torch.cuda.synchronize if dev.startswith("cuda") else (lambda: None)

    def prepare(idx: np.ndarray) -> Any:
        return teacher.prepare(frames[idx])

    def episode_atoms() -> list[dict[int, tuple[np.ndarray, np.ndarray]]]:
        return [{t: frame_atom_coverage(labels[t, v], gm, mats) for t in range(args.frames)} for v in range(args.views)]

    atom_time: list[float] = []

    def whole() -> int:
        t0 = time.perf_counter()
        atoms = episode_atoms()
        atom_time.append(time.perf_counter() - t0)
        P = gm.grid[0] * gm.grid[1]
        res = run_teacher(batches, prepare, teacher.forward, atoms, P, [f"e{a}" for a in range(args.atoms)], 0, "features")
        assert len(res.code) == args.frames * args.views * args.atoms
        sync()
        return args.frames

    prepared = [prepare(idx).to(dev) for idx in batches]

    def pure() -> int:
        n = 0
        with torch.inference_mode(), autocast(dev, teacher.precision):
            for x in prepared:
                agg(x)
                n += x.shape[0]
        sync()
        return n

    def timed(fn: Callable[[], int]) -> float:
        t0 = time.perf_counter()
        n = fn()
        return n / (time.perf_counter() - t0)

    def prepare_only() -> int:
        return sum(prepare(idx).shape[0] for idx in batches)

    pure(), whole()  # warm-up (allocator, kernels, thread pool)
    fps_pure, fps_whole, fps_prep = [], [], []
    for r in range(args.repeats):  # interleaved, order alternating, so drift on a shared machine hits both
        if r % 2 == 0:
            fps_pure.append(timed(pure))
            fps_whole.append(timed(whole))
        else:
            fps_whole.append(timed(whole))
            fps_pure.append(timed(pure))
        fps_prep.append(timed(prepare_only))
    med = lambda v: float(np.median(v))  # noqa: E731
    res = {"pure_forward_fps": med(fps_pure), "teacher_stage_fps": med(fps_whole), "prepare_only_fps": med(fps_prep), "atoms_fps": args.frames / med(atom_time),
           "batch": args.batch, "frames": args.frames, "views": args.views, "size": args.size, "model": model_name, "device": dev, "precision": teacher.precision,
           "peak_gpu_memory_gib": round(torch.cuda.max_memory_allocated() / 2**30, 3) if dev.startswith("cuda") else None}
    res["ratio"] = res["teacher_stage_fps"] / res["pure_forward_fps"]
    dev_name = torch.cuda.get_device_name(0) if dev.startswith("cuda") else f"CPU ({os.cpu_count()} cores, torch threads {torch.get_num_threads()})"
    print(f"device: {dev} = {dev_name}; precision {teacher.precision}")
    print(f"model: {model_name}")
    print(f"episode: {args.frames} frames x {args.views} views at {args.size}x{args.size} -> grid {gm.grid}, {args.atoms} atoms; batch {args.batch}, prefetch depth 2 (run_teacher's), {args.repeats} repeats (median)")
    print(f"pure forward   : {res['pure_forward_fps']:8.2f} frames/s")
    print(f"teacher stage  : {res['teacher_stage_fps']:8.2f} frames/s (atom coverage, then run_teacher: prefetched prepare, forward, on-device atom sums)")
    print(f"atom coverage  : {res['atoms_fps']:8.2f} frames/s (serial, before run_teacher, as in the stage)")
    print(f"prepare alone  : {res['prepare_only_fps']:8.2f} frames/s (one thread, not overlapped)")
    if res["peak_gpu_memory_gib"] is not None:
        print(f"peak GPU memory: {res['peak_gpu_memory_gib']:.2f} GiB (batch {args.batch})")
    print(f"ratio          : {res['ratio']:.3f}  (teacher stage / pure forward; per repeat: "
          + ", ".join(f"{w / p:.3f}" for w, p in zip(fps_whole, fps_pure)) + ")")
    return res


def track4world_clip(args: argparse.Namespace) -> dict:
    """Track4World at its released size (DA3-GIANT backbone built from its config, random
    weights, from the checkout ``--track4world``): one clip of K+1 frames per call, as the
    adapter runs it; seconds per clip, the backbone's share, peak GPU memory."""
    import torch

    from focal_prep.config import Track4WorldTeacherParams
    from focal_prep.teachers.track4world import Track4WorldMotionTeacher, build_track4world, import_track4world

    repo = Path(args.track4world)
    t4w = import_track4world(repo)
    torch.manual_seed(0)
    model = build_track4world(t4w, repo, lambda _name: t4w.DepthAnything3(model_name=args.da3_model))
    n = sum(p.numel() for p in model.parameters())
    params = Track4WorldTeacherParams(repo=repo, checkpoint=Path("unused.pth"), da3_snapshot=Path("unused"), device=args.device)
    teacher = Track4WorldMotionTeacher(params, model=model)
    model.to(teacher.device).eval().requires_grad_(False)
    cuda = teacher.device.startswith("cuda")
    side = 640 if cuda else args.t4w_cpu_size  # the CPU proves the path at a reduced side (the grid check is skipped there)
    x = torch.randn(args.clip_frames + 1, 3, side, side)
    bb: list[float] = []
    inner = model.backbone.inference_v2

    def timed(*a, **k):
        t = time.perf_counter()
        r = inner(*a, **k)
        if cuda:
            torch.cuda.synchronize()
        bb.append(time.perf_counter() - t)
        return r

    model.backbone.inference_v2 = timed
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    runs = []
    for _ in range(args.repeats if cuda else 1):
        t0 = time.perf_counter()
        if side == 640:
            teacher.forward(x)
        else:
            with torch.inference_mode():
                model.get_fmaps(x.to(teacher.device), 1, x.shape[0], None, False)
        if cuda:
            torch.cuda.synchronize()
        runs.append(time.perf_counter() - t0)
    s_clip = float(np.median(runs))
    res = {"model": f"Track4World DA3 ({args.da3_model}, {n / 1e6:.0f}M parameters, random weights) [real upstream code]",
           "device": teacher.device, "precision": teacher.precision, "clip": list(x.shape), "seconds_per_clip": round(s_clip, 3),
           "clips_per_s": round(1 / s_clip, 3), "backbone_share": round(float(np.median(bb[-len(runs):])) / s_clip, 3),
           "peak_gpu_memory_gib": round(torch.cuda.max_memory_allocated() / 2**30, 3) if cuda else None}
    print(f"track4world: {res['model']} on {res['device']} ({res['precision']}): clip {res['clip']}, {res['seconds_per_clip']} s/clip, "
          f"backbone {res['backbone_share']:.0%}, peak GPU memory {res['peak_gpu_memory_gib']} GiB")
    return res


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--views", type=int, default=2)
    ap.add_argument("--size", type=int, default=128, help="square source frames (VGGT crop: -> 518x518, 37x37 patches)")
    ap.add_argument("--atoms", type=int, default=4)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--model", choices=["auto", "vggt-1b", "vggt-tiny", "small", "none"], default="auto", help="vggt-1b: the published VGGT-1B aggregator, random weights (needs the vggt package)")
    ap.add_argument("--batches", default="", help="comma-separated batch sizes to sweep (e.g. 1,2,3,4,5,6,7,8); default: --batch only")
    ap.add_argument("--track4world", default="", metavar="CHECKOUT", help="also time Track4World at its released size from this checkout (random weights)")
    ap.add_argument("--da3-model", default="da3-giant", help="DA3 config of the Track4World backbone (released: da3-giant)")
    ap.add_argument("--clip-frames", type=int, default=10, help="K: a clip is K+1 frames")
    ap.add_argument("--t4w-cpu-size", type=int, default=224, help="on the CPU: the clip's side (640 on a GPU)")
    ap.add_argument("--json", default="", help="write every result to this JSON file")
    ap.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    ap.add_argument("--dtype", choices=["auto", "bf16", "fp16", "fp32"], default="auto")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    args = ap.parse_args(argv)
    out: dict = {"vggt": [], "track4world": None}
    sizes = [int(b) for b in args.batches.split(",") if b] or [args.batch]
    if args.model != "none":
        args.built = build_model(args.model)
        for b in sizes:
            args.batch = b
            args.frames = max(args.frames, b)
            out["vggt"].append(run(args))
    if args.track4world:
        out["track4world"] = track4world_clip(args)
    if args.json:
        import json

        Path(args.json).write_text(json.dumps(out, indent=2))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
