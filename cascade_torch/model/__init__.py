"""The method (Algorithm 1-2): initial pose, pose-indexed features, objectives, the cascade."""
