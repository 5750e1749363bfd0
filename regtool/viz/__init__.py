"""Figures: contour overlays, correspondence lines, attention and similarity maps."""
