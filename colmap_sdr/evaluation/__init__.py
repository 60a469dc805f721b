"""Errors of a model against ground truth (similarity alignment), the ground-truth readers of the
benchmark datasets, and plots."""
