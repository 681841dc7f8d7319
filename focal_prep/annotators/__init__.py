"""Annotators assign each manual subtask description a start frame and its entities.

Interface (fits a VLM annotator too): episode in; an ``AnnotationRecord`` out, carrying the
raw response, the validation outcome and any repair applied.
"""

from .base import Annotator, AnnotationRecord, make_annotator, validate_record

__all__ = ["AnnotationRecord", "Annotator", "make_annotator", "validate_record"]
