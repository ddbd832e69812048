"""Inference: the run engine, pose back-ends, refinement, scale, backends."""
