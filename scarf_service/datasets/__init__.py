"""Dataset sources: analytic and synthetic worlds, 7-Scenes, TUM RGB-D."""
