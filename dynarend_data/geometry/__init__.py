"""Shared geometry: rigid transforms and quaternions (``se3``), camera intrinsics and distortion (``cameras``).

Conventions: ``T_a_b`` maps frame-b coordinates into frame a; cameras are OpenCV (x right, y down, z forward);
quaternions are stored ``xyzw``; pixel centres are at integer coordinates; depth is z-depth in metres.
Submodules are imported explicitly (``from dynarend_data.geometry.se3 import invert``); nothing heavy is
imported here.
"""
