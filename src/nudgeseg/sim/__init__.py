"""NudgeSeg sim package."""
