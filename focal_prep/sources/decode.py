"""Batched frame decoding: a whole episode per call (PyAV for video, Pillow for embedded PNG).

Decoding item by item reopens the video for every frame (seconds per episode); one forward
pass over the episode's time range takes milliseconds. A caller that needs a few frames of an
episode (the VLM annotator samples at most 48) passes ``indices``: only those frames are
converted to RGB, and the decoder seeks to the keyframe before each one that lies further
ahead than a short gap (LeRobot encodes a keyframe every 2 frames), so frames in between are
not decoded at all. The frames are the same bytes as those of a whole-episode decode.
PyAV and Pillow are imported by the calls that decode (planning imports this module and needs
neither while hashes are cached).
"""

from __future__ import annotations

import io

import numpy as np

from ..errors import DataError


def decode_video(path: str, start_s: float, length: int, fps: float, tolerance_s: float, *, episode: int | None = None,
                 indices: list[int] | None = None) -> np.ndarray:
    """Frames ``start_s + i/fps`` for i in 0..length-1, uint8 [length, H, W, 3]; with ``indices``
    only those frames, in that order (duplicates allowed): uint8 [len(indices), H, W, 3]."""
    if indices is not None:
        return _decode_video_frames(path, start_s, length, fps, tolerance_s, episode, indices)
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


# seek (to the keyframe before the next wanted frame) only when it lies this many frames ahead
SEEK_GAP_FRAMES = 3


def _decode_video_frames(path: str, start_s: float, length: int, fps: float, tolerance_s: float, episode: int | None, indices: list[int]) -> np.ndarray:
    """``decode_video`` for some frames only, in one pass in time order. Before a wanted frame
    more than ``SEEK_GAP_FRAMES`` ahead it seeks to the keyframe before it; frames before a
    wanted one are decoded but not converted. Where a seek lands behind the last decoded frame
    (keyframes far apart) it stops seeking and decodes on; where one lands past the wanted
    frame (a bad index) it decodes from the episode's start. A frame is matched by its
    timestamp, as in a whole decode, so the bytes are the same."""
    import av

    want = sorted({int(i) for i in indices})
    if not want:
        raise DataError("no frames asked for", file=path, episode=episode)
    if want[0] < 0 or want[-1] >= length:
        bad = want[0] if want[0] < 0 else want[-1]
        raise DataError(f"frame {bad} is outside the episode (0..{length - 1})", file=path, episode=episode, frame=bad)
    got: dict[int, np.ndarray] = {}
    slack = max(tolerance_s, 0.5 / fps)
    k = 0  # the next wanted frame is want[k]
    try:
        with av.open(path) as container:
            stream = container.streams.video[0]
            stream.thread_type = "NONE"  # a few frames per call: throughput comes from units side by side

            def seek(frame_no: int):
                container.seek(max(0, round((start_s + frame_no / fps) / stream.time_base) - 1), backward=True, any_frame=False, stream=stream)
                return container.decode(stream)

            frames, just_seeked, seek_ok, from_start, pos = seek(want[0]), True, True, False, None
            while k < len(want):
                frame = next(frames, None)
                if frame is None:
                    break  # end of the stream
                if frame.pts is None:
                    continue
                t = float(frame.pts * stream.time_base)
                i = round((t - start_s) * fps)
                if just_seeked:
                    just_seeked = False
                    if i > want[k] and not from_start:  # landed past the frame
                        frames, just_seeked, seek_ok, from_start = seek(0), True, False, True
                        continue
                    if pos is not None and i <= pos:
                        seek_ok = False  # the keyframe was behind us: seeking does not pay here
                pos = i
                if i < want[k]:
                    continue
                if i > want[k] or abs(t - (start_s + i / fps)) > slack:
                    break  # the wanted frame is not in the video
                got[i] = frame.to_ndarray(format="rgb24")
                k += 1
                if k < len(want) and seek_ok and want[k] - pos > SEEK_GAP_FRAMES:
                    frames, just_seeked = seek(want[k]), True
    except av.error.FFmpegError as e:
        raise DataError(f"video cannot be decoded: {e}", file=path, episode=episode, frame=want[min(k, len(want) - 1)]) from None
    if k < len(want):
        f = want[k]
        raise DataError(f"frame {f} (t={start_s + f / fps:.3f}s) is missing from the video", file=path, episode=episode, frame=f)
    return np.stack([got[int(i)] for i in indices])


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


def decode_video_torchcodec(path: str, start_s: float, length: int, fps: float, tolerance_s: float, *, episode: int | None = None,
                            indices: list[int] | None = None) -> np.ndarray:
    """The same frames as ``decode_video`` through torchcodec (one batched, seek-accurate call)."""
    if not torchcodec_available():
        raise DataError("video_backend 'torchcodec' was asked for but torchcodec does not load (it needs a system FFmpeg)", file=path, episode=episode)
    if indices is not None:
        bad = [i for i in indices if not 0 <= i < length]
        if bad or not indices:
            raise DataError(f"frame {bad[0]} is outside the episode (0..{length - 1})" if bad else "no frames asked for", file=path, episode=episode)
    ts = [start_s + i / fps for i in (range(length) if indices is None else indices)]
    try:
        dec = _TORCHCODEC(path)  # type: ignore[operator]
        batch = dec.get_frames_played_at(seconds=ts)
    except Exception as e:
        raise DataError(f"video cannot be decoded: {type(e).__name__}: {e}", file=path, episode=episode) from None
    got = batch.pts_seconds.numpy()
    bad = np.nonzero(np.abs(got - np.array(ts)) > max(tolerance_s, 0.5 / fps))[0]
    if bad.size:
        f = int(bad[0]) if indices is None else int(indices[bad[0]])
        raise DataError(f"frame at t={ts[bad[0]]:.3f}s is missing (nearest frame at {got[bad[0]]:.3f}s)", file=path, episode=episode, frame=f)
    return batch.data.permute(0, 2, 3, 1).numpy().copy()


def decode_embedded_images(cells: list, *, file: str, episode: int, field: str, frame_numbers: list[int] | None = None) -> np.ndarray:
    """Images stored in parquet as {bytes, path} structs (HF datasets' Image feature) or raw bytes.
    ``frame_numbers``: the episode frame of each cell (errors name it; default 0, 1, ...)."""
    from PIL import Image

    frames = []
    for i, cell in enumerate(cells):
        f = frame_numbers[i] if frame_numbers is not None else i
        data = cell.get("bytes") if isinstance(cell, dict) else cell
        if not data:
            raise DataError("image bytes are empty", file=file, episode=episode, frame=f, field=field)
        try:
            with Image.open(io.BytesIO(data)) as im:
                frames.append(np.asarray(im.convert("RGB")))
        except Exception as e:
            raise DataError(f"image cannot be decoded: {type(e).__name__}: {e}", file=file, episode=episode, frame=f, field=field) from None
    if not frames:
        raise DataError("episode has zero frames", file=file, episode=episode, field=field)
    shapes = {f.shape for f in frames}
    if len(shapes) != 1:
        raise DataError(f"images change size within the episode: {sorted(shapes)}", file=file, episode=episode, field=field)
    return np.stack(frames)
