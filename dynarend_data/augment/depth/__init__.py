"""Depth estimators: metric depth of completed views (protocol in :mod:`.base`, built-ins beside it)."""

from dynarend_data.augment.depth.base import DepthEstimate, DepthEstimator

__all__ = ["DepthEstimate", "DepthEstimator"]
