"""lidarnav: efficient and robust LiDAR-based end-to-end navigation.

A reference implementation of Liu, Amini et al., "Efficient and Robust LiDAR-Based End-to-End
Navigation" (ICRA 2021): a sparse-convolution policy (Fast-LiDARNet) with evidential
uncertainty, Hybrid Evidential Fusion at deployment, and an offline LiDAR driving simulator
built from OpenStreetMap.

The rooms of the package stand in layers, each importing only from itself and the layers below
it: tests/test_layering.py names them and fails on an import against them.
"""

__version__ = "0.1.0"
