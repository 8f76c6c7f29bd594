"""dynarend-data: robot recordings to 3D-aware pretraining data for DynaRend-style policies.

Importing this package is cheap: heavy dependencies (torch, open3d, cv2, rosbags) are imported inside the
functions that need them.
"""

__version__ = "0.1.0"
