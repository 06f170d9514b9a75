"""scarf: dense, scale-consistent 3-D mapping from posed keyframes (ScaRF)."""

__version__ = "0.1.0"
