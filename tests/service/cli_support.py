"""What the CLI tests share: a tiny synthetic source, a fast mapping config, and running `scarf` in-process."""

from __future__ import annotations

import json

import pytest

from scarf_service.cli import main

SOURCE = "synthetic:room?frames=10&seed=1&width=160&height=120"
CONFIG = json.dumps({"processing_resolution": 126, "keyframe_selection": "all", "batch_size": 4})


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    """`scarf ARGV...` in this process: (exit code, stdout, stderr)."""
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err
