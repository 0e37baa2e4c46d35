"""Bearing-only formation control for PX4 vehicles."""
__version__ = "0.1.0"
