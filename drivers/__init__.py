"""toothscan drivers package."""
