"""The HTTP layer: FastAPI app, one router per resource, auth, problem+json errors."""
