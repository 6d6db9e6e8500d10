"""toothscan reconstruct package."""
