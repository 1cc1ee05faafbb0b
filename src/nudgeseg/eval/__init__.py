"""NudgeSeg eval package."""
