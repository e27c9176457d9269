"""Depth scan to registered template and regression targets (non-rigid ICP with a 3DMM prior)."""
