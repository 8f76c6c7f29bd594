"""Keyframe discovery (PerAct's heuristic, a dwell-aware rule for real recordings, manual markers) and timelines.

``heuristics`` holds the config and the pure functions on state arrays (``detect_keyframes``); ``stage`` runs them
over a dataset (``run_keyframes`` writes ``episodes/<id>/keyframes.json`` and the stage record); ``plot`` draws the
timeline PNG that shows why each keyframe was chosen. See ``docs/keyframes.md``.
"""
