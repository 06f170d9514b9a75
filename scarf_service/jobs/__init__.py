"""The job layer: a queue (embedded threads or Redis), the job functions and the map service."""

# The model the map service validates a map's ``config`` with, named here for the HTTP contract (the HTTP layer
# imports the job layer, not the engine).
from scarf_service.engine.config import MapConfig as MapConfig
