"""Novel-view generators: complete the holes of warped views (protocol in :mod:`.base`, built-ins beside it)."""

from dynarend_data.augment.generators.base import NovelViewGenerator, WarpedTrajectory

__all__ = ["NovelViewGenerator", "WarpedTrajectory"]
