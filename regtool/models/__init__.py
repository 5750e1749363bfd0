"""Torch modules: image backbone, CVSI, geometric transformer, heads, matcher, model."""
