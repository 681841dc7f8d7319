"""Decode ROS 1, ROS 2 and Foxglove protobuf messages into plain values (pure, no file access).

The same decoded objects come from the mcap readers (ROS 2 CDR, protobuf) and from rosbags
(ROS 1 bags, rosbag2 sqlite); rosbags names ROS 1 types the ROS 2 way (``pkg/msg/Type``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np


IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/CompressedImage", "foxglove.CompressedImage",
               "sensor_msgs/msg/Image", "sensor_msgs/Image", "foxglove.RawImage")
CAMERA_INFO_TYPES = ("sensor_msgs/msg/CameraInfo", "sensor_msgs/CameraInfo", "foxglove.CameraCalibration")
JOINT_STATE_TYPES = ("sensor_msgs/msg/JointState", "sensor_msgs/JointState")


@dataclass
class Sample:
    log_time: float  # seconds
    stamp: float | None  # header / message timestamp in seconds, None when absent or zero
    value: Any  # what the alignment needs of the message (None for an image: its pixels are read on a second pass)
    seq: int = -1  # the message's position among its topic's messages in read order (finds it again on that pass)


@dataclass(frozen=True)
class JointValues:
    """A JointState without its header: what ``joint_vector`` reads (names shared between messages)."""

    name: tuple[str, ...]
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray


_NAMES: dict[tuple[str, ...], tuple[str, ...]] = {}


def joint_values(msg: Any) -> JointValues:
    names = tuple(str(n) for n in msg.name)
    names = _NAMES.setdefault(names, names)
    return JointValues(names, *(np.asarray(list(getattr(msg, f, [])), np.float64) for f in ("position", "velocity", "effort")))


@dataclass
class Streams:
    """What a reader hands to the alignment: decoded samples and the message type per topic."""

    samples: dict[str, list[Sample]] = field(default_factory=dict)
    schemas: dict[str, str] = field(default_factory=dict)
    out_of_order: int = 0
    truncated: str | None = None
    seeking: list[bool] = field(default_factory=list)  # per MCAP file: read through its summary (else streamed from the start)


def header_stamp(msg: Any) -> float | None:
    """ROS 2 ``header.stamp`` (sec, nanosec) or Foxglove ``timestamp`` (seconds, nanos)."""
    h = getattr(msg, "header", None)
    if h is not None and hasattr(h, "stamp"):
        s, n = h.stamp.sec, h.stamp.nanosec
    elif hasattr(msg, "timestamp") and hasattr(msg.timestamp, "seconds"):
        s, n = msg.timestamp.seconds, msg.timestamp.nanos
    else:
        return None
    return None if (s == 0 and n == 0) else s + n * 1e-9


def decode_image(schema_name: str, msg: Any) -> np.ndarray:
    """RGB uint8 [H, W, 3]. Raises ValueError on undecodable data or an unsupported encoding."""
    if schema_name in ("sensor_msgs/msg/CompressedImage", "sensor_msgs/CompressedImage", "foxglove.CompressedImage"):
        buf = np.frombuffer(bytes(msg.data), np.uint8)
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
        if img is None:
            raise ValueError(f"{msg.format or 'compressed'} image cannot be decoded ({buf.size} bytes)")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if schema_name in ("sensor_msgs/msg/Image", "sensor_msgs/Image", "foxglove.RawImage"):
        h, w, step, enc = int(msg.height), int(msg.width), int(msg.step), str(msg.encoding).lower()
        ch = {"rgb8": 3, "bgr8": 3, "mono8": 1}.get(enc)
        if ch is None:
            raise ValueError(f"unsupported raw image encoding {msg.encoding!r} (rgb8, bgr8, mono8)")
        data = np.frombuffer(bytes(msg.data), np.uint8)
        if step < w * ch or data.size < h * step:
            raise ValueError(f"raw image has {data.size} bytes, expected {h}x{step}")
        img = data[: h * step].reshape(h, step)[:, : w * ch].reshape(h, w, ch)
        if enc == "mono8":
            return np.repeat(img, 3, axis=2)
        return img[..., ::-1].copy() if enc == "bgr8" else img.copy()
    raise ValueError(f"message type {schema_name!r} is not an image type")


def image_payload(schema_name: str, msg: Any) -> tuple[int, tuple[int, int], bytes]:
    """(kind, (H, W), bytes) to store for a picked frame: a compressed image's bytes as recorded
    (checked to decode), or a raw image's RGB pixels. Raises ValueError like ``decode_image``."""
    from .frames import COMPRESSED, RGB

    img = decode_image(schema_name, msg)
    if schema_name in ("sensor_msgs/msg/CompressedImage", "sensor_msgs/CompressedImage", "foxglove.CompressedImage"):
        return COMPRESSED, img.shape[:2], bytes(msg.data)
    return RGB, img.shape[:2], np.ascontiguousarray(img).tobytes()


def joint_vector(msg: Any, joints: list[str], field: str) -> np.ndarray | None:
    """The named joints' values in the given order, or None when a joint is missing."""
    names = list(msg.name)
    vals = list(getattr(msg, field))
    try:
        return np.array([vals[names.index(j)] for j in joints], np.float64)
    except (ValueError, IndexError):
        return None


def camera_info(schema_name: str, msg: Any) -> dict[str, Any]:
    k = _field(msg, "k", "K")
    d = _field(msg, "d", "D")
    return {
        "width": int(msg.width), "height": int(msg.height), "K": [float(x) for x in k], "D": [float(x) for x in d],
        "distortion_model": str(getattr(msg, "distortion_model", "")), "source_type": schema_name,
    }


def _field(msg: Any, *names: str) -> list:
    """The first present field of these names as a list (ROS 2 and Foxglove say ``k``, ROS 1 ``K``;
    rosbags gives numpy arrays, so no truthiness test)."""
    for n in names:
        v = getattr(msg, n, None)
        if v is not None and len(v):
            return list(v)
    return []
