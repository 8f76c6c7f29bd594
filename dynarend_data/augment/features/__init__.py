"""Semantic feature teachers: dense features of views for the render head's semantic target (protocol in .base)."""

from dynarend_data.augment.features.base import FeatureTeacher

__all__ = ["FeatureTeacher"]
