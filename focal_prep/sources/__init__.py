"""Where frames come from. Later stages use only ``DatasetSource``, never dataset internals."""

from .lerobot_dataset import CameraInfo, DatasetSource, EpisodeInfo, open_source, source_for

__all__ = ["CameraInfo", "DatasetSource", "EpisodeInfo", "open_source", "source_for"]
