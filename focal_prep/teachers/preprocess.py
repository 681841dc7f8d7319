"""Image preprocessing of each teacher, paired with the coverage map of the same transform."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..math.coverage import GridMap, track4world_grid_map, vggt_grid_map


@dataclass(frozen=True)
class VGGTPreprocess:
    """VGGT ``load_and_preprocess_images``: PIL bicubic resize on uint8, then crop or pad."""

    mode: str = "crop"
    target: int = 518
    patch: int = 14

    def grid_map(self, height: int, width: int) -> GridMap:
        return vggt_grid_map(height, width, self.mode, self.target, self.patch)

    def apply(self, image: np.ndarray) -> np.ndarray:
        """uint8 [H, W, 3] -> float32 [h, w, 3] in [0, 1], exactly the teacher's input image."""
        g = self.grid_map(*image.shape[:2])
        new_h = round(image.shape[0] * g.rows.scale)
        new_w = round(image.shape[1] * g.cols.scale)
        from PIL import Image  # here, not at import: planning reads grids and identities only

        img = np.asarray(Image.fromarray(image).resize((new_w, new_h), Image.Resampling.BICUBIC), dtype=np.float32) / 255.0
        if self.mode == "crop":
            top = int(-g.rows.offset)
            return img[top : top + g.rows.n_cells * self.patch]
        out = np.ones((self.target, self.target, 3), np.float32)  # VGGT pads with 1.0 (white)
        top, left = int(g.rows.offset), int(g.cols.offset)
        out[top : top + new_h, left : left + new_w] = img
        return out

    def apply_torch(self, images: Any) -> Any:
        """uint8 [N, H, W, 3] tensor (any device) -> float32 [N, h, w, 3] in [0, 1]: ``apply``
        with PIL's bicubic done by ``resize_bicubic_pil`` where the tensor lives (bit-equal)."""
        import torch

        from .resize import resize_bicubic_pil

        g = self.grid_map(*images.shape[1:3])
        new_h = round(images.shape[1] * g.rows.scale)
        new_w = round(images.shape[2] * g.cols.scale)
        img = resize_bicubic_pil(images, new_h, new_w).float() / 255.0
        if self.mode == "crop":
            top = int(-g.rows.offset)
            return img[:, top : top + g.rows.n_cells * self.patch]
        out = torch.ones((images.shape[0], self.target, self.target, 3), dtype=torch.float32, device=images.device)
        top, left = int(g.rows.offset), int(g.cols.offset)
        out[:, top : top + new_h, left : left + new_w] = img
        return out

    def describe(self) -> dict:
        return {"name": "vggt.load_and_preprocess_images", "mode": self.mode, "target": self.target, "patch": self.patch}


@dataclass(frozen=True)
class Track4WorldPreprocess:
    """Track4World (DA3): resize to 640x640, ImageNet normalisation, internally 630x630."""

    resize: int = 640
    internal: int = 630
    patch: int = 14

    def grid_map(self, height: int, width: int) -> GridMap:
        return track4world_grid_map(height, width, self.resize, self.internal, self.patch)

    def apply(self, image: np.ndarray) -> np.ndarray:
        """uint8 [H, W, 3] -> uint8 [630, 630, 3] (the internal input, before normalisation)."""
        import cv2

        img = cv2.resize(image, (self.resize, self.resize), interpolation=cv2.INTER_LINEAR)
        return cv2.resize(img, (self.internal, self.internal), interpolation=cv2.INTER_LINEAR)

    def describe(self) -> dict:
        return {"name": "track4world.da3", "resize": self.resize, "internal": self.internal, "patch": self.patch}
