"""Simulators: GFM depth errors (``gfm``) and SLAM pose drift (``drift``)."""
