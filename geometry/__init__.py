"""Nominal gear geometry: design files, flanks, gear-pair kinematics, contact lines, scan plans."""

from geometry.errors import BadInput

__all__ = ["BadInput"]
