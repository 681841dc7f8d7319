"""Entity masks: a mask-source interface, the ``sim`` source, and lossless bit-packed storage."""

from .base import MaskSource, make_mask_source
from .storage import EpisodeMasks

__all__ = ["EpisodeMasks", "MaskSource", "make_mask_source"]
