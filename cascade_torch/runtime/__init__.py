"""Deployment: compile a trained cascade into the fast runtime, export it, run and time it."""
