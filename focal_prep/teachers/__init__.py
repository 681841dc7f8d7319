"""Teachers: frozen models whose features become targets, behind two small interfaces.

``GeometryTeacher`` (VGGT's role) and ``MotionTeacher`` (Track4World's role) each say their
grid for an image size (through the same preprocessing that transforms the image, so the
coverage sees the exact geometry the model sees), return features for a batch, and state
their identity for the manifest.
"""

from .base import GeometryTeacher, MotionTeacher, make_geometry_teacher, make_motion_teacher

__all__ = ["GeometryTeacher", "MotionTeacher", "make_geometry_teacher", "make_motion_teacher"]
