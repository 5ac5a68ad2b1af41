"""Scoring against ground truth: metrics, the inverse/forward evaluation and `diffren eval`."""
