"""Camera calibration of a converted recording (issue 29): each view's ``CameraInfo`` (as
``mcap_messages.camera_info`` decodes it: width, height, K, D, distortion model) plus the
static pose the conversion config gives (``cameras.<view>.extrinsics``: base_from_camera, the
optical frame), written per episode into the output's ``meta/camera_info.json``; the qc stage
turns it into the release's calibration (``focal_prep.qc.cameras``).
"""

from __future__ import annotations

from typing import Any


def episode_calibration(infos: dict[str, dict[str, Any]], cameras: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """view -> its CameraInfo record, with ``topic`` and, when configured, ``extrinsics``
    ({frame, translation, rotation_xyzw}); views without a CameraInfo keep only a configured pose."""
    out: dict[str, dict[str, Any]] = {}
    for view, cam in cameras.items():
        rec = dict(infos.get(view) or {})
        if rec:
            rec["topic"] = cam.info_topic
        if cam.extrinsics is not None:
            rec["extrinsics"] = cam.extrinsics.model_dump(mode="json")
        if rec:
            out[view] = rec
    return out
