"""toothscan acquisition package."""
