"""NudgeSeg robot package."""
