"""Contact sheets: sampled frames tiled into a few images, frame number burned into each tile.

A VLM reads one sheet of 12 tiles for far fewer vision tokens than 12 separate frames, and the
burned-in number lets it answer in the episode's own frame numbers. The same tiles, with the
subtask boundaries drawn, make the review PNG a person checks.

Pure index math (``sample_frame_indices``) is separate from drawing. Drawing is thread-safe
(the VLM annotator renders several episodes at once in one process): fonts are per thread.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from PIL import Image

BOUNDARY_COLOURS = [(230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180), (70, 240, 240), (240, 50, 230), (210, 245, 60)]


def sample_frame_indices(length: int, fps: float, sample_fps: float, max_frames: int) -> list[int]:
    """Frames at ``sample_fps`` (always frame 0 and the last frame), thinned evenly to at most
    ``max_frames``. Depends only on the episode's length and fps, so it is a per-episode input."""
    if length <= 0:
        return []
    step = max(1.0, fps / sample_fps)
    idx = sorted({int(round(t)) for t in np.arange(0, length, step)} | {length - 1})
    if len(idx) > max_frames:
        pick = np.linspace(0, len(idx) - 1, max_frames).round().astype(int)
        idx = sorted({idx[i] for i in pick})
    return idx


_FONTS = threading.local()  # a FreeType face must not be drawn with from two threads at once


def _font(size: int):
    from PIL import ImageFont

    fonts = _FONTS.__dict__.setdefault("by_size", {})
    if size not in fonts:
        try:
            fonts[size] = ImageFont.load_default(size=size)
        except TypeError:  # Pillow without FreeType: the fixed bitmap font
            fonts[size] = ImageFont.load_default()
    return fonts[size]


def make_tiles(views: dict[str, np.ndarray], indices: list[int], tile_size: int, sampled: bool = False) -> list["Image.Image"]:
    """One tile per sampled frame: the views side by side, each scaled to ``tile_size`` high,
    the frame number in the top-left corner on a black box. ``views``: uint8 [T, H, W, 3] per
    view (whole episodes), or with ``sampled`` uint8 [len(indices), H, W, 3] (only the sampled
    frames, in the order of ``indices``: ``DatasetSource.frames(..., indices=)``)."""
    from PIL import Image, ImageDraw

    font = _font(max(10, tile_size // 8))
    tiles = []
    for row, f in enumerate(indices):
        parts = []
        for arr in views.values():
            im = Image.fromarray(np.ascontiguousarray(arr[row if sampled else f]))
            w = max(1, round(im.width * tile_size / im.height))
            parts.append(im.resize((w, tile_size), Image.Resampling.BILINEAR))
        tile = Image.new("RGB", (sum(p.width for p in parts), tile_size))
        x = 0
        for p in parts:
            tile.paste(p, (x, 0))
            x += p.width
        d = ImageDraw.Draw(tile)
        text = str(f)
        box = d.textbbox((3, 2), text, font=font)
        d.rectangle((0, 0, box[2] + 3, box[3] + 3), fill=(0, 0, 0))
        d.text((3, 2), text, fill=(255, 255, 255), font=font)
        tiles.append(tile)
    return tiles


def pack_sheets(tiles: list["Image.Image"], per_sheet: int, columns: int, gap: int = 6) -> list["Image.Image"]:
    """Tiles in time order, row by row, ``per_sheet`` per image."""
    from PIL import Image

    sheets = []
    for k in range(0, len(tiles), per_sheet):
        chunk = tiles[k : k + per_sheet]
        cols = min(columns, len(chunk))
        rows = -(-len(chunk) // cols)
        tw, th = chunk[0].width, chunk[0].height
        sheet = Image.new("RGB", (cols * tw + (cols - 1) * gap, rows * th + (rows - 1) * gap), (255, 255, 255))
        for j, t in enumerate(chunk):
            sheet.paste(t, ((j % cols) * (tw + gap), (j // cols) * (th + gap)))
        sheets.append(sheet)
    return sheets


def review_sheet(tiles: list["Image.Image"], indices: list[int], starts: list[int], columns: int, labels: list[str] | None = None) -> "Image.Image":
    """All tiles on one image; each tile framed in the colour of the subtask its frame belongs
    to, and the first tile of each subtask marked with ``s<i>@<start>`` (the boundary lies
    between that tile and the one before)."""
    from PIL import ImageDraw

    sheet = pack_sheets(tiles, len(tiles), columns, gap=4)[0]
    d = ImageDraw.Draw(sheet)
    tw, th = tiles[0].width, tiles[0].height
    font = _font(max(10, th // 9))
    marked: set[int] = set()
    for j, f in enumerate(indices):
        sub = max([i for i, s in enumerate(starts) if s <= f], default=0)
        col = BOUNDARY_COLOURS[sub % len(BOUNDARY_COLOURS)]
        x0, y0 = (j % columns) * (tw + 4), (j // columns) * (th + 4)
        d.rectangle((x0, y0, x0 + tw - 1, y0 + th - 1), outline=col, width=3)
        if sub not in marked:
            marked.add(sub)
            text = f"s{sub}@{starts[sub]}" + (f" {labels[sub]}" if labels else "")
            box = d.textbbox((x0 + 4, y0 + th - th // 5), text, font=font)
            d.rectangle(box, fill=col)
            d.text((x0 + 4, y0 + th - th // 5), text, fill=(255, 255, 255), font=font)
    return sheet


def png_bytes(image: "Image.Image") -> bytes:
    """PNG without metadata or timestamps: same pixels, same bytes (review sheets on disk)."""
    import io

    buf = io.BytesIO()
    image.save(buf, format="PNG", optimize=False, compress_level=6)
    return buf.getvalue()


def request_png_bytes(image: "Image.Image") -> bytes:
    """PNG for a request (lossless: the server decodes the same pixels). OpenCV's encoder with
    the "up" filter at zlib level 1: a fifth of the CPU of Pillow's level 6 (adaptive filters)
    for a ~30 % larger payload, and it releases the GIL, so episodes rendered side by side in
    threads encode in parallel."""
    import cv2

    opts = [cv2.IMWRITE_PNG_COMPRESSION, 1]
    if hasattr(cv2, "IMWRITE_PNG_FILTER"):  # OpenCV >= 4.10
        opts += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]
    rgb = np.asarray(image if image.mode == "RGB" else image.convert("RGB"))
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]), opts)
    if not ok:  # pragma: no cover - OpenCV fails only on an empty image
        raise ValueError(f"cannot encode a {image.size} image as PNG")
    return buf.tobytes()


def write_review_png(path: Path, tiles: list["Image.Image"], indices: list[int], starts: list[int], columns: int, labels: list[str] | None = None) -> Path:
    from ..atomic import write_bytes_atomic

    write_bytes_atomic(path, png_bytes(review_sheet(tiles, indices, starts, columns, labels)))
    return path
