"""Polyline geometry of roads and lanes (points [N, 2], metres): cut by arc length, end directions,
right offsets, even resampling."""

from __future__ import annotations

import numpy as np


def cut(xy: np.ndarray, start: float, end: float) -> np.ndarray:
    """The part of polyline xy between arc lengths start and end (interpolated end points)."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    inner = xy[(s > start) & (s < end)]
    ends = [np.array([np.interp(v, s, xy[:, 0]), np.interp(v, s, xy[:, 1])]) for v in (start, end)]
    return np.vstack([ends[0], inner, ends[1]])


def offset_right(xy: np.ndarray, offset: float) -> np.ndarray:
    """Polyline shifted `offset` m to its right (mitred vertices, miter length capped at 2x)."""
    d = np.diff(xy, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    right = np.stack([d[:, 1], -d[:, 0]], axis=1)
    vert = np.vstack([right[:1], right[:-1] + right[1:], right[-1:]])
    vert /= np.maximum(np.linalg.norm(vert, axis=1, keepdims=True), 1e-12)
    cos_half = np.vstack([[1.0], (vert[1:-1] * right[1:]).sum(1, keepdims=True), [1.0]])
    return xy + offset * vert / np.maximum(cos_half, 0.5)


def end_direction(xy: np.ndarray, at_end: bool, span: float = 10.0) -> np.ndarray:
    """Unit travel direction over the last (at_end) or first `span` metres of a polyline."""
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    total = float(seg.sum())
    piece = cut(xy, max(total - span, 0.0), total) if at_end else cut(xy, 0.0, min(span, total))
    v = piece[-1] - piece[0]
    return v / max(float(np.linalg.norm(v)), 1e-12)


def resample(xy: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every `step` m along polyline xy (and its end point), with their arc lengths."""
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    xy = xy[keep]
    s = np.concatenate([[0.0], np.cumsum(seg[seg > 1e-6])])
    si = np.arange(0.0, s[-1], step)
    si = np.append(si, s[-1]) if s[-1] - si[-1] > 1e-6 else si
    return np.stack([np.interp(si, s, xy[:, 0]), np.interp(si, s, xy[:, 1])], axis=1), si
