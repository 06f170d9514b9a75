"""Geometry: rigid and similarity transforms, cameras, projection, alignment (numpy, batched)."""
