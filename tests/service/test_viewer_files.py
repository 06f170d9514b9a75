"""The viewer's files: every file the page loads is served with its content type, nothing else is, and all of
them are package data."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import httpx

from scarf_service.http.routes.viewer import ASSETS, STATIC

REFERENCE = re.compile(r'(?:src|href)="/viewer/([\w.-]+)"|from "/viewer/([\w.-]+)"')


def referenced(text: str) -> set[str]:
    return {a or b for a, b in REFERENCE.findall(text)}


def test_the_page_and_every_file_it_loads_are_served(live_server) -> None:  # type: ignore[no-untyped-def]
    page = httpx.get(f"{live_server.url}/viewer")
    assert page.status_code == 200
    assert page.headers["content-type"].startswith("text/html")
    todo, seen = referenced(page.text), set()
    while todo:  # the page's files, then the modules they import
        name = todo.pop()
        seen.add(name)
        r = httpx.get(f"{live_server.url}/viewer/{name}")
        assert r.status_code == 200, name
        want = "text/css" if name.endswith(".css") else "text/javascript"
        assert r.headers["content-type"].split(";")[0] == want, name
        todo |= referenced(r.text) - seen
    assert seen == set(ASSETS)  # the allow-list is exactly what the page needs
    for name in ("viewer.html", "../routes/viewer.py", "nothing.js"):
        assert httpx.get(f"{live_server.url}/viewer/{name}").status_code == 404, name


def test_the_viewer_files_are_package_data() -> None:
    pyproject = tomllib.loads((Path(__file__).parents[2] / "pyproject.toml").read_text())
    patterns = pyproject["tool"]["setuptools"]["package-data"]["scarf_service"]
    package = STATIC.parents[1]
    shipped = {p.relative_to(package).as_posix() for pat in patterns for p in package.glob(pat)}
    for name in ["viewer.html", *ASSETS]:
        assert (STATIC / name).is_file(), name
        assert f"http/static/{name}" in shipped, name
