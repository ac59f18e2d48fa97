"""Scoring: DESIGN.md's metrics, evaluation of a model on a dataset, pictures."""
