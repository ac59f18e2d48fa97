"""Models and inputs built for tests and benchmarks (no training data needed)."""
