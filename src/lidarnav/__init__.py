"""lidarnav: efficient and robust LiDAR-based end-to-end navigation.

A reference implementation of Liu, Amini et al., "Efficient and Robust LiDAR-Based End-to-End
Navigation" (ICRA 2021): a sparse-convolution policy (Fast-LiDARNet) with evidential
uncertainty, Hybrid Evidential Fusion at deployment, and an offline LiDAR driving simulator
built from OpenStreetMap.
"""

__version__ = "0.1.0"
