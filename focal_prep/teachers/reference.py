"""CPU reference teachers: the real grids, dimensions and preprocessing, simple features.

They are *not* VGGT or Track4World. They exist so that the whole pipeline, its coverage
math and its release format run and are tested end to end on a laptop, with features that
respond to what the mask selects (appearance for geometry, optical flow for motion).
Deterministic: fixed seeded projections, single-threaded OpenCV flow; the engine runs units
with one BLAS thread (`engine.executors.one_blas_thread`), since OpenBLAS's sums depend on
its thread count.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..hashing import sha256_bytes
from ..math.coverage import GridMap
from .preprocess import Track4WorldPreprocess, VGGTPreprocess


def _projection(n_in: int, n_out: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return (rng.standard_normal((n_in, n_out)) / np.sqrt(n_in)).astype(np.float32), rng.standard_normal(n_out).astype(np.float32) * 0.1


class PatchStatsGeometryTeacher:
    """Per 14-px patch of VGGT's input image: 2x2 sub-block mean colour, colour std, gradient
    energy and patch position, plus view 0's mean colour (views are processed jointly and
    view 0 is the reference, as in VGGT); a fixed random projection to 2048-d, then tanh."""

    dim = 2048
    n_stats = 12 + 3 + 1 + 2 + 3

    def __init__(self, params: Any) -> None:
        self.params = params
        self.pre = VGGTPreprocess(mode=params.mode)
        self.seed = params.seed
        self.W, self.b = _projection(self.n_stats, self.dim, self.seed)

    @classmethod
    def describe(cls, params: Any) -> dict[str, Any]:
        W, b = _projection(cls.n_stats, cls.dim, params.seed)
        return {
            "model": "focal-prep/patch-stats-reference (not VGGT)",
            "checkpoint_sha256": sha256_bytes(W.tobytes() + b.tobytes()),
            "preprocessing": VGGTPreprocess(mode=params.mode).describe(),
            "layer": "patch statistics -> seeded projection -> tanh",
            "dim": cls.dim,
            "compute_dtype": "float32",
            "seed": params.seed,
        }

    @classmethod
    def grid_map_for(cls, params: Any, height: int, width: int) -> GridMap:
        return VGGTPreprocess(mode=params.mode).grid_map(height, width)

    def grid_map(self, height: int, width: int) -> GridMap:
        return self.pre.grid_map(height, width)

    def _stats(self, img: np.ndarray) -> np.ndarray:
        p = self.pre.patch
        h, w = img.shape[:2]
        rows, cols = h // p, w // p
        import cv2  # imported where the teacher computes, so that planning (its identity) stays light

        area = cv2.INTER_AREA  # exact block means: the image is a whole number of patches
        sub = cv2.resize(img, (2 * cols, 2 * rows), interpolation=area)  # 7x7 sub-blocks
        sub = sub.reshape(rows, 2, cols, 2, 3).transpose(0, 2, 1, 3, 4).reshape(rows, cols, 12)
        mean = cv2.resize(img, (cols, rows), interpolation=area)
        sq = cv2.resize(img * img, (cols, rows), interpolation=area)
        std = np.sqrt(np.maximum(sq - mean * mean, 0.0))
        gray = img.mean(axis=2)
        gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3) / 8.0
        gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3) / 8.0
        grad = cv2.resize(np.sqrt(gx * gx + gy * gy), (cols, rows), interpolation=area)[..., None] * 4
        rr, cc = np.meshgrid((np.arange(rows) + 0.5) / rows, (np.arange(cols) + 0.5) / cols, indexing="ij")
        return np.concatenate([sub, std, grad, rr[..., None], cc[..., None]], axis=-1, dtype=np.float32).reshape(rows * cols, -1)

    def prepare(self, frames: np.ndarray) -> list[list[np.ndarray]]:
        """uint8 [B, V, H, W, 3] -> VGGT's input images (float [h, w, 3] in [0, 1]) per frame and view."""
        return [[self.pre.apply(frames[b, v]) for v in range(frames.shape[1])] for b in range(frames.shape[0])]

    def forward(self, prepared: list[list[np.ndarray]]) -> np.ndarray:
        B, V = len(prepared), len(prepared[0])
        out: np.ndarray | None = None
        for b in range(B):
            imgs = prepared[b]
            ref = imgs[0].reshape(-1, 3).mean(axis=0)
            for v, img in enumerate(imgs):
                s = self._stats(img)
                s = np.concatenate([s, np.broadcast_to(ref, (s.shape[0], 3))], axis=1).astype(np.float32)
                if out is None:
                    out = np.empty((B, V, s.shape[0], self.dim), np.float32)
                np.matmul(s, self.W, out=out[b, v])
                out[b, v] += self.b
                np.tanh(out[b, v], out=out[b, v])
        assert out is not None
        return out

    def features(self, frames: np.ndarray) -> np.ndarray:
        return self.forward(self.prepare(frames))

    def identity(self) -> dict[str, Any]:
        return self.describe(self.params)


class DISFlowMotionTeacher:
    """Per patch of Track4World's 45x45 grid: dense DIS optical flow from the anchor to each
    future frame (in 630-px input units), anchor colour and position; a fixed random
    projection to 256-d, then tanh. The anchor is time index 0 of the clip."""

    dim = 256

    def __init__(self, params: Any) -> None:
        self.params = params
        self.pre = Track4WorldPreprocess()
        self.flow_size = params.flow_size
        self.seed = params.seed
        self._W: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    @classmethod
    def describe(cls, params: Any) -> dict[str, Any]:
        return {
            "model": "focal-prep/dis-flow-reference (not Track4World)",
            "checkpoint_sha256": sha256_bytes(f"dis-flow-reference:{params.seed}".encode()),
            "preprocessing": {**Track4WorldPreprocess().describe(), "flow_size": params.flow_size},
            "layer": "DIS optical flow anchor->future per patch -> seeded projection -> tanh; time index 0",
            "dim": cls.dim,
            "compute_dtype": "float32",
            "seed": params.seed,
        }

    @classmethod
    def grid_map_for(cls, params: Any, height: int, width: int) -> GridMap:
        return Track4WorldPreprocess().grid_map(height, width)

    def grid_map(self, height: int, width: int) -> GridMap:
        return self.pre.grid_map(height, width)

    def _proj(self, n_in: int) -> tuple[np.ndarray, np.ndarray]:
        if n_in not in self._W:
            self._W[n_in] = _projection(n_in, self.dim, self.seed + n_in)
        return self._W[n_in]

    def prepare(self, clip: np.ndarray) -> list[np.ndarray]:
        """uint8 [K+1, H, W, 3] -> the 630x630 internal frames."""
        return [self.pre.apply(f) for f in clip]

    def forward(self, frames: list[np.ndarray]) -> np.ndarray:
        import cv2

        cv2.setNumThreads(1)  # bit-identical results regardless of the machine's core count
        n = self.pre.internal // self.pre.patch
        small = [cv2.cvtColor(cv2.resize(f, (self.flow_size, self.flow_size), interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY) for f in frames]
        dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_FAST)
        scale = self.pre.internal / self.flow_size
        parts = []
        for fut in small[1:]:
            flow = dis.calc(small[0], fut, None) * scale
            parts.append(cv2.resize(flow, (n, n), interpolation=cv2.INTER_AREA) / 8.0)
        color = cv2.resize(frames[0], (n, n), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        rr, cc = np.meshgrid((np.arange(n) + 0.5) / n, (np.arange(n) + 0.5) / n, indexing="ij")
        feats = np.concatenate([*parts, color, rr[..., None], cc[..., None]], axis=-1).reshape(n * n, -1).astype(np.float32)
        W, b = self._proj(feats.shape[1])
        return np.tanh(feats @ W + b).astype(np.float32)

    def features(self, clip: np.ndarray) -> np.ndarray:
        return self.forward(self.prepare(clip))

    def identity(self) -> dict[str, Any]:
        return self.describe(self.params)
