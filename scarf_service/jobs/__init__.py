"""The job layer: a queue (embedded threads or Redis), the job functions and the map service."""
