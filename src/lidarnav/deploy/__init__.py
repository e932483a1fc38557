"""Deployment: odometry, Hybrid Evidential Fusion and the runtime that turns sensor frames into curvature."""

from .fusion import EvidentialFusion, Fused
from .odometry import OdometryEKF, OdometryEstimate
from .runtime import GpsFix, Odometry, Runtime, StepInfo

__all__ = ["EvidentialFusion", "Fused", "OdometryEKF", "OdometryEstimate", "GpsFix", "Odometry",
           "Runtime", "StepInfo"]
