"""Nominal gear geometry: design files, flanks, gear-pair kinematics, contact lines, scan plans."""

from toothscan.geometry.errors import BadInput

__all__ = ["BadInput"]
