"""File formats at the edges: images, depth, PLY point clouds, trajectories."""
