"""Batched frame decoding: a whole episode per call (PyAV for video, Pillow for embedded PNG).

Decoding item by item reopens the video for every frame (seconds per episode); one forward
pass over the episode's time range takes milliseconds. PyAV and Pillow are imported by the
calls that decode (planning imports this module and needs neither while hashes are cached).
"""

from __future__ import annotations

import io

import numpy as np

from ..errors import DataError


def decode_video(path: str, start_s: float, length: int, fps: float, tolerance_s: float, *, episode: int | None = None) -> np.ndarray:
    """Frames ``start_s + i/fps`` for i in 0..length-1, uint8 [length, H, W, 3]."""
    import av

    out: list[np.ndarray | None] = [None] * length
    end_s = start_s + (length - 1) / fps
    try:
        with av.open(path) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            container.seek(max(0, round(start_s / stream.time_base) - 1), backward=True, any_frame=False, stream=stream)
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                t = float(frame.pts * stream.time_base)
                if t > end_s + tolerance_s:
                    break
                i = round((t - start_s) * fps)
                if 0 <= i < length and abs(t - (start_s + i / fps)) <= max(tolerance_s, 0.5 / fps):
                    out[i] = frame.to_ndarray(format="rgb24")
    except av.error.FFmpegError as e:
        got = next((i for i, f in enumerate(out) if f is None), length)
        raise DataError(f"video cannot be decoded: {e}", file=path, episode=episode, frame=got) from None
    missing = [i for i, f in enumerate(out) if f is None]
    if missing:
        raise DataError(
            f"{len(missing)} of {length} frames are missing from the video (first missing at t={start_s + missing[0] / fps:.3f}s)",
            file=path, episode=episode, frame=missing[0],
        )
    return np.stack(out)  # type: ignore[arg-type]


def packet_digests(path: str, ranges: list[tuple[float, float]]) -> list[str]:
    """SHA-256 per time range ``[from_s, to_s)`` of the compressed packets (bytes and pts) of
    a video's first stream, in one demux pass and without decoding.

    LeRobot v3.0 packs many episodes into one video file: hashing the file would make every
    episode's fingerprint change when one is appended or re-encoded; this covers only the
    episode's own frames."""
    import hashlib

    hs = [hashlib.sha256() for _ in ranges]
    order = sorted(range(len(ranges)), key=lambda i: ranges[i][0])
    starts = [ranges[i][0] for i in order]
    import bisect

    import av

    try:
        with av.open(path) as container:
            stream = container.streams.video[0]
            for pkt in container.demux(stream):
                if pkt.pts is None or pkt.size == 0:
                    continue
                t = float(pkt.pts * stream.time_base)
                k = bisect.bisect_right(starts, t + 1e-9) - 1
                if k < 0:
                    continue
                i = order[k]
                if t < ranges[i][1] - 1e-9:
                    hs[i].update(int(pkt.pts).to_bytes(8, "little", signed=True))
                    hs[i].update(bytes(pkt))
    except av.error.FFmpegError as e:
        raise DataError(f"video cannot be read: {e}", file=path) from None
    return [h.hexdigest() for h in hs]


_TORCHCODEC: object | None = None


def torchcodec_available() -> bool:
    """torchcodec needs a system FFmpeg; without one its import fails (then PyAV is used)."""
    global _TORCHCODEC
    if _TORCHCODEC is None:
        try:
            from torchcodec.decoders import VideoDecoder

            _TORCHCODEC = VideoDecoder
        except Exception:
            _TORCHCODEC = False
    return bool(_TORCHCODEC)


def decode_video_torchcodec(path: str, start_s: float, length: int, fps: float, tolerance_s: float, *, episode: int | None = None) -> np.ndarray:
    """The same frames as ``decode_video`` through torchcodec (one batched, seek-accurate call)."""
    if not torchcodec_available():
        raise DataError("video_backend 'torchcodec' was asked for but torchcodec does not load (it needs a system FFmpeg)", file=path, episode=episode)
    ts = [start_s + i / fps for i in range(length)]
    try:
        dec = _TORCHCODEC(path)  # type: ignore[operator]
        batch = dec.get_frames_played_at(seconds=ts)
    except Exception as e:
        raise DataError(f"video cannot be decoded: {type(e).__name__}: {e}", file=path, episode=episode) from None
    got = batch.pts_seconds.numpy()
    bad = np.nonzero(np.abs(got - np.array(ts)) > max(tolerance_s, 0.5 / fps))[0]
    if bad.size:
        raise DataError(f"frame at t={ts[bad[0]]:.3f}s is missing (nearest frame at {got[bad[0]]:.3f}s)", file=path, episode=episode, frame=int(bad[0]))
    return batch.data.permute(0, 2, 3, 1).numpy().copy()


def decode_embedded_images(cells: list, *, file: str, episode: int, field: str) -> np.ndarray:
    """Images stored in parquet as {bytes, path} structs (HF datasets' Image feature) or raw bytes."""
    from PIL import Image

    frames = []
    for i, cell in enumerate(cells):
        data = cell.get("bytes") if isinstance(cell, dict) else cell
        if not data:
            raise DataError("image bytes are empty", file=file, episode=episode, frame=i, field=field)
        try:
            with Image.open(io.BytesIO(data)) as im:
                frames.append(np.asarray(im.convert("RGB")))
        except Exception as e:
            raise DataError(f"image cannot be decoded: {type(e).__name__}: {e}", file=file, episode=episode, frame=i, field=field) from None
    if not frames:
        raise DataError("episode has zero frames", file=file, episode=episode, field=field)
    shapes = {f.shape for f in frames}
    if len(shapes) != 1:
        raise DataError(f"images change size within the episode: {sorted(shapes)}", file=file, episode=episode, field=field)
    return np.stack(frames)
