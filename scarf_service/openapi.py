"""The published OpenAPI document (api/openapi.json), generated from the app."""

from __future__ import annotations

import json
import tempfile

from scarf_service.config import load_settings


def openapi_json() -> str:
    """The app's OpenAPI document as stable, indented JSON (independent of local settings)."""
    from scarf_service.http.app import create_app

    with tempfile.TemporaryDirectory() as d:
        app = create_app(load_settings(data_dir=d, api_keys=None, api_keys_file=None, redis_url=None))
        doc = app.openapi()
    return json.dumps(doc, indent=2, sort_keys=True) + "\n"
