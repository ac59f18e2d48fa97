"""The command lines: one argument layer and the `python -m cascade_torch.<command>` entry points."""
