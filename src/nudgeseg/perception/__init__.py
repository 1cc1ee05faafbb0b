"""NudgeSeg perception package."""
