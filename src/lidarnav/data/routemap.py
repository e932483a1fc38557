"""Heading-up bird's-eye route maps around the GPS fix.

Image convention (used by rendering and by augmentation): uint8 [2, H, W]; channel 0 every road,
channel 1 the route, 255 on black. The car is at the image centre, facing up: row r, column c
shows the point x = (cy - r) * res metres ahead and y = (cx - c) * res metres to the left, with
(cy, cx) = ((H - 1) / 2, (W - 1) / 2) and res metres per pixel.
"""

from __future__ import annotations

import numpy as np

ROAD_CHANNEL, ROUTE_CHANNEL = 0, 1


def pixels_to_metres(
    rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int], resolution: float
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel (row, col) -> sensor-frame (x forward, y left) metres."""
    cy, cx = (shape[0] - 1) / 2, (shape[1] - 1) / 2
    return (cy - np.asarray(rows)) * resolution, (cx - np.asarray(cols)) * resolution


def metres_to_pixels(
    x: np.ndarray, y: np.ndarray, shape: tuple[int, int], resolution: float
) -> tuple[np.ndarray, np.ndarray]:
    """Sensor-frame (x forward, y left) metres -> fractional pixel (row, col)."""
    cy, cx = (shape[0] - 1) / 2, (shape[1] - 1) / 2
    return cy - np.asarray(x) / resolution, cx - np.asarray(y) / resolution
