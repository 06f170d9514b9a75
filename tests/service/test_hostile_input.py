"""Black-box input attacks that got past the upload checks: each was a 201/202 (or a 500) that broke the map later.
Real uvicorn servers on loopback, real files; each test sends the hostile request, then checks that it is a 422
problem that names the field, that nothing was stored, and that the map still takes good input."""

from __future__ import annotations

import json
import time

import httpx
import numpy as np

from scarf_service.io.images import encode_png
from tests.service.api_support import SMALL_MAP, assert_problem, depth_png, healthz_probe, jpeg, meta, upload


def _map(c: httpx.Client, config: dict | None = None) -> str:
    return str(c.post("/v1/maps", json={"config": config or SMALL_MAP}).json()["map_id"])


def _received(c: httpx.Client, m: str) -> int:
    return int(c.get(f"/v1/maps/{m}").json()["keyframes"]["received"])


def test_infinite_depth_scale_is_refused(live_server) -> None:  # type: ignore[no-untyped-def]
    """JSON ``1e400`` parses as inf; a keyframe with ``depth_scale`` inf was stored (as null) and then GET keyframe,
    GET trajectory (of the whole map) and its submap failed with a 500 / a validation error."""
    c = httpx.Client(base_url=live_server.url)
    m = _map(c)
    body = json.dumps(meta(0, depth_scale=12345.0)).replace("12345.0", "1e400")
    r = upload(c, m, "kf-inf", body, jpeg(), depth=("d.png", depth_png(), "image/png"))
    assert_problem(r, 422, "depth_scale")
    assert c.get(f"/v1/maps/{m}/keyframes/kf-inf").status_code == 404
    assert _received(c, m) == 0
    assert upload(c, m, "kf-0", meta(0), jpeg()).status_code == 201
    assert c.get(f"/v1/maps/{m}/trajectory").status_code == 200


def test_non_finite_map_config_is_refused(live_server) -> None:  # type: ignore[no-untyped-def]
    """``{"config": {"alpha": 1e400}}`` made a map (201) whose stored config held null: every keyframe upload and
    flush of that map then answered 500."""
    c = httpx.Client(base_url=live_server.url)
    n_maps = len(c.get("/v1/maps").json())
    for key in ("alpha", "huber_k", "tau_d"):
        body = json.dumps({"config": {key: 12345.0}}).replace("12345.0", "1e400")
        r = c.post("/v1/maps", content=body, headers={"content-type": "application/json"})
        assert_problem(r, 422, key)
    assert len(c.get("/v1/maps").json()) == n_maps
    m = _map(c, {**SMALL_MAP, "alpha": 25.0})
    assert upload(c, m, "kf-0", meta(0), jpeg()).status_code == 201


def test_absurd_distortion_is_refused(live_server) -> None:  # type: ignore[no-untyped-def]
    """Distortion coefficients of 1e308 (finite) were accepted; the submap with that keyframe and its good
    neighbours then failed for good (LinAlgError: infs or NaNs)."""
    c = httpx.Client(base_url=live_server.url)
    m = _map(c)
    cam = {**meta(0)["camera"], "model": "opencv", "distortion": [1e308, 1e308, 0.0, 0.0, 0.0]}
    assert_problem(upload(c, m, "kf-x", meta(0, camera=cam), jpeg()), 422, "distortion")
    assert _received(c, m) == 0
    real = {**cam, "distortion": [-0.28, 0.07, 0.0002, 0.00002, 0.0]}  # a real wide-angle calibration
    assert upload(c, m, "kf-0", meta(0, camera=real), jpeg()).status_code == 201


def test_trajectory_with_a_bad_keyframe_id_says_so(live_server) -> None:  # type: ignore[no-untyped-def]
    """A pose for keyframe ``../x`` was answered with the internal storage key ('bad storage key
    tenants/default/maps/...'), not with what is wrong."""
    c = httpx.Client(base_url=live_server.url)
    m = _map(c)
    assert upload(c, m, "kf-0", meta(0), jpeg()).status_code == 201
    bad = {"poses": [{"keyframe_id": "../x", "position": [0, 0, 0], "orientation_xyzw": [0, 0, 0, 1]}]}
    body = assert_problem(c.put(f"/v1/maps/{m}/trajectory", json=bad), 422, "keyframe_id")
    assert "tenants/" not in body["detail"] and "storage" not in body["detail"]
    loop = {"loop_closures": [{"a": "kf-0", "b": "../../etc"}]}
    assert "tenants/" not in assert_problem(c.put(f"/v1/maps/{m}/trajectory", json=loop), 422, "keyframe_id")["detail"]
    assert c.get(f"/v1/maps/{m}").json()["trajectory_version"] == 0


def test_trajectory_with_two_poses_for_one_keyframe_is_refused(live_server) -> None:  # type: ignore[no-untyped-def]
    """Two different poses for one keyframe (JSON, or two TUM lines of one timestamp) were accepted as a new
    version, silently keeping one of them."""
    c = httpx.Client(base_url=live_server.url)
    m = _map(c)
    for i in range(2):
        assert upload(c, m, f"kf-{i}", meta(i), jpeg(seed=i)).status_code == 201
    pose = {"keyframe_id": "kf-0", "orientation_xyzw": [0, 0, 0, 1]}
    two = {"poses": [{**pose, "position": [0, 0, 0]}, {**pose, "position": [1, 0, 0]}]}
    assert_problem(c.put(f"/v1/maps/{m}/trajectory", json=two), 422, "kf-0")
    tum = "0.0 0 0 0 0 0 0 1\n0.0 1 0 0 0 0 0 1\n"
    r = c.put(f"/v1/maps/{m}/trajectory", content=tum, headers={"content-type": "text/plain"})
    assert_problem(r, 422, "kf-0")
    assert c.get(f"/v1/maps/{m}").json()["trajectory_version"] == 0
    same = {"poses": [{**pose, "position": [0.5, 0, 0]}, {**pose, "position": [0.5, 0, 0]}]}  # a repeat: fine
    assert c.put(f"/v1/maps/{m}/trajectory", json=same).status_code == 202
    t_end = time.monotonic() + 5
    while c.get(f"/v1/maps/{m}").json()["trajectory_version"] != 1 and time.monotonic() < t_end:
        time.sleep(0.05)
    assert c.get(f"/v1/maps/{m}/trajectory").json()["poses"][0]["position"] == [0.5, 0.0, 0.0]


def test_map_creation_body_is_bounded_and_hostile_json_is_422(live_server) -> None:  # type: ignore[no-untyped-def]
    """POST /v1/maps read its body whole into memory, unbounded: a 300 MB body grew the API process to 1.1 GB
    and took 21 s before its 422; JSON nested 5000 deep or with a 5000-digit number was a 400 that the contract
    does not list (README: 422)."""
    from scarf_service.http.routes.maps import MAX_CREATE_BYTES

    c = httpx.Client(base_url=live_server.url, timeout=30)
    n_maps = len(c.get("/v1/maps").json())
    huge = b'{"name": "' + b"a" * (MAX_CREATE_BYTES + 1) + b'"}'
    assert_problem(c.post("/v1/maps", content=huge, headers={"content-type": "application/json"}), 413, "exceeds")

    def chunks():  # type: ignore[no-untyped-def]  # no Content-Length: counted while it streams
        yield b'{"name": "'
        for _ in range(MAX_CREATE_BYTES // 65536 + 2):
            yield b"a" * 65536
        yield b'"}'

    assert_problem(c.post("/v1/maps", content=chunks(), headers={"content-type": "application/json"}), 413)
    deep = "[" * 5000 + "]" * 5000
    assert_problem(c.post("/v1/maps", content=deep, headers={"content-type": "application/json"}), 422, "nested")
    digits = '{"config": {"batch_size": 1' + "0" * 5000 + "}}"
    assert_problem(c.post("/v1/maps", content=digits, headers={"content-type": "application/json"}), 422)
    assert_problem(c.post("/v1/maps", content="{", headers={"content-type": "application/json"}), 422, "JSON")
    assert_problem(c.post("/v1/maps", json={"config": {"nope": 1}}), 422, "nope")
    assert_problem(c.post("/v1/maps", json={"name": "n" * 300}), 422, "name")
    assert len(c.get("/v1/maps").json()) == n_maps
    r = c.post("/v1/maps", json={"name": "lab", "config": {"batch_size": 4}})
    assert r.status_code == 201 and r.headers["location"] == f"/v1/maps/{r.json()['map_id']}"
    assert r.json()["name"] == "lab" and r.json()["config"]["batch_size"] == 4
    assert c.post("/v1/maps", content=b'{"name": "x"}').status_code == 201  # no content type: JSON, as before


def test_a_big_json_trajectory_does_not_stall_the_server(live_server) -> None:  # type: ignore[no-untyped-def]
    """A JSON trajectory body was parsed and validated on the event loop: a 10 MB PUT held every other request
    (GET /healthz, keyframe uploads) for its whole 2.9 s (60 MB: 30 s). The TUM body already went to a thread."""
    c = httpx.Client(base_url=live_server.url, timeout=60)
    m = _map(c)
    one = '{"keyframe_id": "kf-nope", "position": [0, 0, 0], "orientation_xyzw": [0, 0, 0, 1]}'
    body = '{"poses": [' + ",".join([one] * ((6 << 20) // len(one))) + "]}"
    with healthz_probe(live_server.url) as latencies:
        t0 = time.monotonic()
        r = c.put(f"/v1/maps/{m}/trajectory", content=body, headers={"content-type": "application/json"})
        took = time.monotonic() - t0
    assert_problem(r, 422, "kf-nope")
    assert latencies.answered_within(t0, t0 + took) >= 5, (sorted(latencies)[-3:], took)  # the loop answered


def test_an_8_bit_depth_png_is_refused(live_server) -> None:  # type: ignore[no-untyped-def]
    """An 8-bit depth PNG holds at most 255 units (0.255 m at the default scale): a wrong export, refused with a
    422 that says 16-bit, nothing stored; the same frame with 16-bit depth is taken."""
    c = httpx.Client(base_url=live_server.url)
    m = _map(c)
    gray8 = encode_png(np.full((48, 64), 200, np.uint8))
    r = upload(c, m, "kf-8", meta(0), jpeg(), depth=("d.png", gray8, "image/png"))
    assert_problem(r, 422, "16-bit")
    assert c.get(f"/v1/maps/{m}/keyframes/kf-8").status_code == 404 and _received(c, m) == 0
    assert upload(c, m, "kf-8", meta(0), jpeg(), depth=("d.png", depth_png(), "image/png")).status_code == 201


def test_big_trajectory_bodies_are_parsed_one_at_a_time(live_server) -> None:  # type: ignore[no-untyped-def]
    """A 64 MiB JSON trajectory takes 1-2.5 GB while it becomes pose models: concurrent big updates wait for the
    app's one parse slot (peaks do not add up), and every one still gets its own answer."""
    import threading

    c = httpx.Client(base_url=live_server.url, timeout=120)
    m = _map(c)
    assert upload(c, m, "kf-0", meta(0), jpeg()).status_code == 201
    one = '{"keyframe_id": "kf-nope", "position": [0, 0, 0], "orientation_xyzw": [0, 0, 0, 1]}'
    body = '{"poses": [' + ",".join([one] * ((4 << 20) // len(one))) + "]}"
    answers: list[httpx.Response] = []
    seen = {"borrowed": 0, "waiting": 0}
    done = threading.Event()

    def put() -> None:
        with httpx.Client(base_url=live_server.url, timeout=120) as p:
            answers.append(p.put(f"/v1/maps/{m}/trajectory", content=body,
                                 headers={"content-type": "application/json"}))

    def watch() -> None:
        while not done.is_set():
            slots = getattr(live_server.app.state, "trajectory_parse_slots", None)
            if slots is not None:
                stats = slots.statistics()
                seen["borrowed"] = max(seen["borrowed"], stats.borrowed_tokens)
                seen["waiting"] = max(seen["waiting"], stats.tasks_waiting)
            time.sleep(0.005)

    watcher = threading.Thread(target=watch)
    watcher.start()
    threads = [threading.Thread(target=put) for _ in range(3)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    done.set()
    watcher.join()
    assert len(answers) == 3
    for r in answers:
        assert_problem(r, 422, "kf-nope")
    assert seen["borrowed"] == 1 and seen["waiting"] >= 1, seen
    good = {"poses": [{"keyframe_id": "kf-0", "position": [0, 0, 0.01], "orientation_xyzw": [0, 0, 0, 1]}]}
    assert c.put(f"/v1/maps/{m}/trajectory", json=good).status_code == 202
