"""Depth backends behind one protocol: ``uploaded``, ``mvs`` (classical), ``da3`` (Depth Anything 3)."""
