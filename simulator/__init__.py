"""toothscan simulator package."""
