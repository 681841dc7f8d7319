"""VGGT preparation throughput: images/s per CPU core, PIL path vs on-device resize, and the
largest pixel difference between them.

Both paths produce the geometry teacher's input ([B, V, 3, h, w] float32 in [0, 1]) from
uint8 frames, through the adapter itself (``VGGTGeometryTeacher``):

- ``pil``: ``prepare`` does VGGT's ``load_and_preprocess_images`` (PIL bicubic to 518, crop or
  pad, /255) on the CPU, as the prepare threads do;
- ``torch``: ``prepare`` only copies the uint8 frames; ``forward``'s preprocessing
  (``VGGTPreprocess.apply_torch``: PIL's fixed-point bicubic in int32 torch ops) runs where the
  model runs. Here that is a CPU tensor (no GPU on this machine); on a GPU it runs as kernels.

Each path runs on one torch/OpenCV thread (per core), then with ``--workers`` prefetch threads
(``focal_prep.teachers.prefetch``) for the aggregate rate. The GPU side for scale: VGGT-1B
consumes well over 100 images/s on an H100 when timesteps are batched (issue 23).

    python benchmarks/prepare_throughput.py                    # 128x128 and 480x640 sources
    python benchmarks/prepare_throughput.py --sizes 480x640 --images 64 --workers 2
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def frames(n: int, h: int, w: int, seed: int = 0) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (n, max(2, h // 8), max(2, w // 8), 3), dtype=np.uint8)
    return np.stack([cv2.resize(s, (w, h), interpolation=cv2.INTER_LINEAR) for s in small])


def run(args: argparse.Namespace) -> dict:
    import cv2
    import torch

    from focal_prep.config import VGGTTeacherParams
    from focal_prep.teachers.prefetch import prefetch
    from focal_prep.teachers.vggt import VGGTGeometryTeacher

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    teacher = {r: VGGTGeometryTeacher(VGGTTeacherParams(checkpoint=Path("unused.pt"), mode=args.mode, resize=r),
                                      model=SimpleNamespace(aggregator=None), dim=2048, device="cpu") for r in ("pil", "torch")}

    def prepared(r: str, batch: np.ndarray) -> torch.Tensor:
        x = teacher[r].prepare(batch)
        return teacher[r].preprocess_on_device(x) if r == "torch" else x  # forward's part, on the (here: CPU) device

    out: dict = {"cpu": f"{os.cpu_count()} cores; load average {os.getloadavg()[0]:.1f}", "sizes": {}}
    print(f"machine: {out['cpu']}; torch {torch.__version__}, 1 thread per path; mode {args.mode}; batches of {args.batch} frames x 1 view")
    for size in args.sizes:
        h, w = (int(v) for v in size.split("x"))
        imgs = frames(args.images, h, w)
        batches = [imgs[i : i + args.batch][:, None] for i in range(0, len(imgs), args.batch)]
        ref = [prepared("pil", b) for b in batches[:2]]
        got = [prepared("torch", b) for b in batches[:2]]
        maxdiff = max(float((a - b).abs().max()) for a, b in zip(ref, got))
        res: dict = {"max_pixel_diff_levels": round(maxdiff * 255, 6)}
        for r in ("pil", "torch"):
            prepared(r, batches[0])  # warm-up
            rates = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                for b in batches:
                    prepared(r, b)
                rates.append(len(imgs) / (time.perf_counter() - t0))
            t0 = time.perf_counter()
            for _ in prefetch(lambda b, r=r: prepared(r, b), batches, workers=args.workers):
                pass
            res[r] = {"images_per_s_per_core": round(float(np.median(rates)), 1),
                      f"images_per_s_{args.workers}_workers": round(len(imgs) / (time.perf_counter() - t0), 1)}
        t0 = time.perf_counter()
        for _ in range(args.repeats):
            for b in batches:
                teacher["torch"].prepare(b)
        res["torch"]["host_side_images_per_s_per_core"] = round(args.repeats * len(imgs) / (time.perf_counter() - t0), 1)
        out["sizes"][size] = res
        print(f"{w}x{h} -> VGGT {args.mode} ({tuple(ref[0].shape[-2:])}), {args.images} images, median of {args.repeats}:")
        for r, label in (("pil", "PIL path (prepare threads)"), ("torch", "on-device path on CPU tensors")):
            pr = res[r]
            print(f"  {label:32s}: {pr['images_per_s_per_core']:8.1f} images/s per core; {pr[f'images_per_s_{args.workers}_workers']:8.1f} images/s with {args.workers} prefetch workers")
        print(f"  on-device path, host side only  : {res['torch']['host_side_images_per_s_per_core']:8.1f} images/s per core (prepare: the uint8 copy a GPU run leaves to the CPU)")
        print(f"  max |torch - PIL|               : {res['max_pixel_diff_levels']:.6f} levels of 255 (contract: <= 1)")
        print(f"  cores to feed 100 / 200 images/s: {100 / res['pil']['images_per_s_per_core']:.1f} / {200 / res['pil']['images_per_s_per_core']:.1f} with PIL")
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=["128x128", "480x640"], help="source frame sizes HxW")
    ap.add_argument("--images", type=int, default=32)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--mode", choices=["crop", "pad"], default="crop")
    run(ap.parse_args(argv))


if __name__ == "__main__":
    main()
