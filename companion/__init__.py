"""companion: GNSS-resilient UAV navigation on a companion computer."""

__version__ = "0.1.0"
