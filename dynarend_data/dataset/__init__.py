"""The dataset on disk (``DATASET/``): where each file lies, reading episodes, depth units, augment views, hashes.

Every stage reads the dataset through this package; only :mod:`dynarend_data.ingest` writes episodes. Modules:

* :mod:`~dynarend_data.dataset.layout`: every path and file name under ``DATASET/``, format names, constants.
* :mod:`~dynarend_data.dataset.episodes`: :class:`EpisodeReader`, :func:`list_episodes`, :func:`select_episodes`.
* :mod:`~dynarend_data.dataset.frames`: :class:`SyncedFrame`, one synchronised frame in memory.
* :mod:`~dynarend_data.dataset.depth`: the one metres <-> uint16 units quantiser.
* :mod:`~dynarend_data.dataset.augment_views`: the walk over finished augment trajectories.
* :mod:`~dynarend_data.dataset.hashes`: the input hash each stage records and the pipeline compares.

Importing this package is cheap: it imports none of its modules (import them by name).
"""
