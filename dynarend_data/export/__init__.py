"""Hand the data to the tools people already use: PLY (open3d, MeshLab), COLMAP (pycolmap), rerun."""
