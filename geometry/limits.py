"""Limits of plans and runs shared by every package (no imports: the CLI's listing commands
load this without numpy)."""

MAX_LINE_ID = (1 << 32) - 1
"""Line ids are 0 .. 2**32 - 1 (the range both instrument protocols carry)."""
MAX_LINE_TARGETS = 65536
"""Targets per line at most (the serial protocol's limit; the Modbus map takes 2048)."""
MAX_PLAN_TARGETS = 10_000_000
"""Targets per plan at most."""
MAX_TEETH = 1000
"""Teeth of a member at most."""
MAX_PROBE_RADIUS = 100.0
"""mm."""
MAX_COORD_MM = 2000.0
"""Largest |coordinate| of a target, mm (inside the ±2147 mm that int32 nm reach)."""
