"""Generated hostile input (schemathesis) against a live uvicorn server on loopback: every operation of the
OpenAPI document, with positive and negative data, with generated path ids and with the ids of a real map and
keyframe. No answer may be a 5xx (other than a documented 503 with Retry-After), and every 4xx is
problem+json. The multipart ``meta`` part of a keyframe upload is described as KeyframeMeta's JSON schema, so
it is generated (and broken) as JSON.

``SCARF_FUZZ_SCALE`` multiplies the number of cases (default 1: about 1 200 cases)."""

from __future__ import annotations

import contextlib
import json
import os
from collections import Counter
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
import requests
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode

from tests.conftest import LiveServer
from tests.reliability.support import PROBLEM
from tests.service.api_support import jpeg, meta, upload

pytestmark = [pytest.mark.fuzz, pytest.mark.slow]  # about 1 200 generated requests

SCALE = float(os.environ.get("SCARF_FUZZ_SCALE", "1"))
# cases per operation: (positive, negative) with generated ids, and the same with the ids of a real map
PER_OPERATION = {"generated": (30, 25), "real": (25, 20)}
MIN_CASES = 1000


def unresolved_refs(doc: dict[str, Any]) -> set[str]:
    """The local ``$ref``s of an OpenAPI document that point at nothing."""
    refs: set[str] = set()

    def walk(node: Any) -> None:
        if isinstance(node, dict):
            ref = node.get("$ref")
            if isinstance(ref, str) and ref.startswith("#/"):
                target: Any = doc
                for part in ref[2:].split("/"):
                    part = part.replace("~1", "/").replace("~0", "~")
                    target = target.get(part) if isinstance(target, dict) else None
                if target is None:
                    refs.add(ref)
            for v in node.values():
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(doc)
    return refs


@pytest.fixture(scope="module")
def target(idle_server: LiveServer) -> Iterator[tuple[LiveServer, str, str]]:
    """The idle server with one real map holding one keyframe."""
    with httpx.Client(base_url=idle_server.url, timeout=30) as c:
        m = c.post("/v1/maps", json={"name": "fuzz", "config": {"processing_resolution": 252,
                                                                 "keyframe_selection": "all", "batch_size": 64}})
        map_id = m.json()["map_id"]
        assert upload(c, map_id, "kf-0", meta(0), jpeg()).status_code == 201
    yield idle_server, map_id, "kf-0"


def test_published_contract_has_no_dangling_references() -> None:
    from pathlib import Path

    doc = json.loads((Path(__file__).resolve().parents[2] / "api" / "openapi.json").read_text())
    assert not unresolved_refs(doc)


def test_generated_requests_get_no_server_error(target: tuple[LiveServer, str, str]) -> None:
    srv, map_id, kf = target
    doc = httpx.get(srv.url + "/openapi.json").json()
    assert not unresolved_refs(doc)
    schema = schemathesis.openapi.from_dict(doc)
    session = requests.Session()
    counts: Counter[str] = Counter()
    statuses: Counter[int] = Counter()
    failures: list[str] = []

    def check(case: schemathesis.Case) -> None:
        counts[case.operation.label] += 1
        try:
            # an event stream never ends: read it for a moment only
            r = case.call(base_url=srv.url, session=session, timeout=0.5 if case.path.endswith("/events") else 10)
        except requests.RequestException as e:
            failures.append(f"{case.method} {case.formatted_path}: no answer ({type(e).__name__}: {e})")
            return
        statuses[r.status_code] += 1
        ctype = r.headers.get("content-type", [""])[0]
        what = f"{case.method} {case.formatted_path} -> {r.status_code}"
        if r.status_code >= 500 and not (r.status_code == 503 and r.headers.get("retry-after")):
            failures.append(f"{what}: {r.content[:300]!r}\n  {case.as_curl_command()[:600]}")
        elif 400 <= r.status_code < 500 and not ctype.startswith(PROBLEM):
            failures.append(f"{what} as {ctype!r}, not problem+json: {r.content[:200]!r}")

    def run(strategy: st.SearchStrategy, n: int) -> None:
        if n <= 0:
            return

        @settings(max_examples=n, deadline=None, database=None, derandomize=True, phases=[Phase.generate],
                  suppress_health_check=list(HealthCheck))
        @given(strategy)
        def one(case: schemathesis.Case) -> None:
            check(case)

        with contextlib.suppress(Unsatisfiable):  # negative data for an operation with nothing to break (ids fixed)
            one()

    ops = [r.ok() for r in schema.get_all_operations()]
    # DELETE of the real map last: every other operation needs it
    ops.sort(key=lambda op: op.method.upper() == "DELETE")
    for op in ops:
        names = {p.name for p in op.path_parameters}
        real = {k: v for k, v in (("map_id", map_id), ("keyframe_id", kf), ("submap_id", "sm-000000"))
                if k in names}
        for which, (n_pos, n_neg) in PER_OPERATION.items():
            if which == "real" and not real:
                continue
            if which == "real" and op.path.endswith("/events"):  # each case waits for the stream's timeout
                n_pos, n_neg = 4, 4
            fixed = real if which == "real" else None
            for mode, n in ((GenerationMode.POSITIVE, n_pos), (GenerationMode.NEGATIVE, n_neg)):
                run(op.as_strategy(generation_mode=mode, path_parameters=fixed), round(n * SCALE))
    total = sum(counts.values())
    print(f"\nfuzz: {total} cases over {len(counts)} operations; answers {dict(sorted(statuses.items()))}")
    if os.environ.get("SCARF_FUZZ_FAILURES"):
        with open(os.environ["SCARF_FUZZ_FAILURES"], "w") as f:
            f.write("\n".join(failures) + "\n")
    assert not failures, f"{len(failures)} of {total} cases failed:\n" + "\n".join(failures[:20])
    assert total >= MIN_CASES * min(SCALE, 1)
    assert len(counts) == len(ops)
