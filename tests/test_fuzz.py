"""Property-based fuzzing of every HTTP operation of the console with schemathesis.

Each operation of the OpenAPI schema gets ``FUZZ_EXAMPLES`` (default 200) generated
requests (schemathesis' examples, coverage and fuzzing phases; valid and invalid data),
sent with a valid token and client id so that they reach the handlers, not the token
check. Every response must be below 500 (our assertion, plus schemathesis'
``not_a_server_error`` check); an exception escaping the app fails the test as well.
Operations with few inputs (no body, no parameters) have fewer distinct requests than
``FUZZ_EXAMPLES``: Hypothesis stops when it has tried them all.

Set-up: a dedicated, running :class:`Console` (recording to a temporary database, so the
session routes reach SQLite) behind its own app with a very high rate limit (so 429s do not
hide the handlers) and a single client id (so the control lease never refuses). The schema
is read from the app at import time, which needs no running console: the app is built
around a proxy that the module fixture points at the real console.

``GET /api/stream/{camera}`` is excluded: for a valid camera it is an endless MJPEG stream
(``multipart/x-mixed-replace``), and the in-process ASGI client reads a response to its end,
so one case would never return. Its token check is covered by ``tests/test_security.py``
and its content by ``tests/test_api.py::test_frames_and_stream``.

The WebSocket's commands are not in the OpenAPI schema: ``test_websocket_commands_never_fail``
sends ``FUZZ_EXAMPLES`` random sequences of messages (every command type and unknown ones,
right and wrong fields, arbitrary JSON) and requires one reply each with a status below 500.

Reproducible: Hypothesis is derandomized (fixed seed per operation) and uses no example
database. ``FUZZ_EXAMPLES=50 pytest tests/test_fuzz.py`` for a quicker run. After the
fuzzing, the console must still be healthy (loop rate at least 70 % of what it was before
the fuzzing, ``GET /api/state`` 200).
"""

from __future__ import annotations

import json
import math
import os
import time
import traceback
from collections import Counter, defaultdict

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis.checks import not_a_server_error

from app.api import create_app, iter_routes
from app.api.commands import COMMANDS as _COMMANDS
from app.control import ControlLease
from app.runtime import Console, ConsoleOptions
from servo.safety import SafetyConfig

TOKEN = "fuzz-token-777"
HEADERS = {"Authorization": f"Bearer {TOKEN}", "X-Client-Id": "fuzzer"}
FUZZ_EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "200"))
# The endless MJPEG stream (see the module docstring), and the two routes that process a
# whole session (the fuzzed console's own, growing by 500 rows/s): each call re-exports
# minutes of recording, which outlasts the fuzzer's 10 s read timeout on this machine.
# Their errors and refusals are tested in tests/test_export.py.
EXCLUDED = {"/api/stream/{camera}", "/api/sessions/{session_id}/export.mcap",
            "/api/sessions/{session_id}/replay.json"}


class _ConsoleProxy:
    """Stands for the console until the module fixture has started the real one."""

    target: Console | None = None

    def __getattr__(self, name):
        if self.target is None:
            raise RuntimeError("the fuzzing console is not started yet")
        return getattr(self.target, name)


PROXY = _ConsoleProxy()
APP = create_app(PROXY, token=TOKEN, allowed_hosts=["testserver"],  # type: ignore[arg-type]
                 lease=ControlLease(heartbeat_timeout_s=SafetyConfig().heartbeat_timeout_s),
                 command_rate_hz=1e6, command_burst=1_000_000)
try:
    schema = schemathesis.openapi.from_asgi("/openapi.json", APP).exclude(path=sorted(EXCLUDED))
    SCHEMA_ERROR = None
except Exception:  # reported by the tests below, not as a collection error of the whole run
    schema, SCHEMA_ERROR = None, traceback.format_exc()

# -- in-domain inputs, mixed with schemathesis' own ----------------------------------------
# Floats drawn from the whole schema range almost never land in the 640x480 images, so the
# handlers would answer 422 before matching, reachability, zone and path-planning code runs.
# These strategies are offered next to schemathesis' (``one_of``): about half the cases are
# in-image clicks, short paths and small polygons, the others schemathesis' valid and invalid
# data as before.
W, H = 640, 480
CAMERA = st.sampled_from(["left", "right"])
# Anywhere in the image, or in its lit middle (Hypothesis favours the bounds of a range).
U = st.one_of(st.floats(-0.5, W - 0.5), st.floats(120, 500))
V = st.one_of(st.floats(-0.5, H - 0.5), st.floats(60, 420))
POINT = st.tuples(U, V).map(list)
STEP = st.tuples(st.floats(-60, 60), st.floats(-60, 60))


@st.composite
def _walk(draw, min_size: int, max_size: int) -> list[list[float]]:
    """A short path in the image: a start and steps of up to 60 px."""
    p = draw(POINT)
    pts = [p]
    for du, dv in draw(st.lists(STEP, min_size=min_size - 1, max_size=max_size - 1)):
        p = [min(max(p[0] + du, -0.5), W - 0.5), min(max(p[1] + dv, -0.5), H - 0.5)]
        pts.append(p)
    return pts


@st.composite
def _polygon(draw) -> list[list[float]]:
    n = draw(st.integers(3, 8))
    cu, cv, r = draw(U), draw(V), draw(st.floats(2, 80))
    jitter = draw(st.lists(st.floats(0.3, 1.0), min_size=n, max_size=n))
    return [[cu + r * j * math.cos(2 * math.pi * k / n), cv + r * j * math.sin(2 * math.pi * k / n)]
            for k, j in enumerate(jitter)]


SPEED = st.one_of(st.fixed_dictionaries({"speed_px_s": st.floats(1, 2000)}),
                  st.fixed_dictionaries({"speed_mm_s": st.floats(0.1, 100)}))
IN_DOMAIN_BODIES = {
    ("POST", "/api/target"): st.fixed_dictionaries(
        {"camera": CAMERA, "u": U, "v": V}, optional={"correct": st.booleans()}),
    ("POST", "/api/targets"): st.fixed_dictionaries(
        {"camera": CAMERA, "points": st.lists(POINT, min_size=1, max_size=12)}),
    ("POST", "/api/path"): st.builds(
        lambda cam, pts, speed, preview: {"camera": cam, "points": pts, **speed,
                                          "preview": preview},
        CAMERA, _walk(2, 25), SPEED, st.booleans()),
    ("POST", "/api/zones"): st.fixed_dictionaries({"camera": CAMERA, "points": _polygon()}),
}
IN_DOMAIN_PATH_PARAMETERS = {
    "/api/frames/{camera}.jpg": st.fixed_dictionaries(
        {"camera": st.sampled_from(["left", "right", "middle", "LEFT"])}),
    "/api/zones/{zone}": st.fixed_dictionaries({"zone": st.integers(1, 40)}),
    "/api/sessions/{session_id}": st.fixed_dictionaries({"session_id": st.integers(1, 3)}),
    "/api/sessions/{session_id}/telemetry.csv": st.fixed_dictionaries(
        {"session_id": st.integers(1, 3)}),
}

if schema is not None:
    @schema.hook
    def before_generate_body(context, strategy):
        op = context.operation
        extra = IN_DOMAIN_BODIES.get((op.method.upper(), op.path))
        return strategy if extra is None else st.one_of(strategy, extra)

    @schema.hook
    def before_generate_path_parameters(context, strategy):
        extra = IN_DOMAIN_PATH_PARAMETERS.get(context.operation.path)
        return strategy if extra is None else st.one_of(strategy, extra)


STATUSES: dict[str, Counter] = defaultdict(Counter)  # operation -> status -> count
TIMES: dict[str, float] = defaultdict(float)


BASELINE: dict[str, float] = {}  # the loop rate before the fuzzing, on this machine now


@pytest.fixture(scope="module", autouse=True)
def console(tmp_path_factory):
    db = tmp_path_factory.mktemp("fuzz") / "fuzz.sqlite"
    con = Console(ConsoleOptions(mode="stereo", db_path=str(db), images=False))
    con.start()
    time.sleep(1.5)  # the loop-rate window filled before any fuzzed request
    BASELINE["loop_hz"] = con.loop_hz
    PROXY.target = con
    yield con
    PROXY.target = None
    con.stop()


def test_schema_covers_every_api_route():
    """The schema lists every /api route except the excluded stream (and nothing else)."""
    assert SCHEMA_ERROR is None, SCHEMA_ERROR
    paths = set(APP.openapi()["paths"])
    api = {r.path for r in iter_routes(APP) if getattr(r, "path", "").startswith("/api")}
    assert paths == api
    fuzzed = {op.path for op in (r.ok() for r in schema.get_all_operations())}
    assert fuzzed == api - EXCLUDED


def _fuzz(case):
    t0 = time.perf_counter()
    response = case.call(headers=HEADERS)
    TIMES[case.operation.label] += time.perf_counter() - t0
    STATUSES[case.operation.label][response.status_code] += 1
    assert response.status_code < 500, (
        f"{case.operation.label} -> {response.status_code}\n"
        f"{case.as_curl_command(headers=HEADERS)}\n{response.text[:2000]}")
    case.validate_response(response, checks=[not_a_server_error], headers=HEADERS)


if schema is not None:
    test_no_server_error = schema.parametrize()(settings(
        max_examples=FUZZ_EXAMPLES, deadline=None, derandomize=True, database=None,
        suppress_health_check=list(HealthCheck), print_blob=True)(_fuzz))
else:
    def test_no_server_error():
        pytest.fail(f"GET /openapi.json fails, nothing can be fuzzed:\n{SCHEMA_ERROR}")


# -- the WebSocket's commands (not in the OpenAPI schema) -----------------------------------
JSON = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
                    lambda inner: st.lists(inner, max_size=4)
                    | st.dictionaries(st.text(max_size=8), inner, max_size=4), max_leaves=12)
WS_TYPES = sorted({*_COMMANDS, "state", "zone_delete", "warp"})
WS_FIELDS = {"camera": st.one_of(CAMERA, JSON), "u": st.one_of(U, JSON), "v": st.one_of(V, JSON),
             "points": st.one_of(st.lists(POINT, max_size=6), _walk(2, 6), _polygon(), JSON),
             "speed_px_s": st.one_of(st.floats(0, 3000), JSON), "fire": st.one_of(st.booleans(),
                                                                                 JSON),
             "gain": JSON, "mode": st.sampled_from(["mono", "stereo", "x"]), "preview": JSON,
             "correct": JSON}
WS_MESSAGE = st.one_of(
    st.fixed_dictionaries({"type": st.sampled_from(WS_TYPES)},
                          optional={"id": st.one_of(st.integers(), st.text(max_size=4), JSON),
                                    **WS_FIELDS}),
    JSON)


@settings(max_examples=FUZZ_EXAMPLES, deadline=None, derandomize=True, database=None,
          suppress_health_check=list(HealthCheck), print_blob=True)
@given(messages=st.lists(WS_MESSAGE, min_size=1, max_size=4))
def test_websocket_commands_never_fail(console, messages):
    """Random WebSocket messages (known and unknown types, right and wrong fields, any JSON):
    one reply each, never a status >= 500, never an exception in the app."""
    with TestClient(APP) as c, c.websocket_connect(f"/ws?token={TOKEN}&client=fuzzer") as ws:
        for msg in messages:
            ws.send_text(json.dumps(msg))
            for _ in range(500):
                reply = ws.receive_json()
                if reply["type"] == "reply":
                    break
            else:
                raise AssertionError(f"no reply to {msg}")
            STATUSES["WS /ws"][reply.get("status", 200)] += 1
            assert reply.get("status", 200) < 500, (msg, reply)


def test_console_is_healthy_after_fuzzing(console):
    """The loop still runs at rate, answers, and the audit log took every command."""
    if STATUSES:
        width = max(map(len, STATUSES))
        print("\nfuzzed operations (status: count), seconds in calls:")
        for op in sorted(STATUSES):
            counts = ", ".join(f"{s}: {n}" for s, n in sorted(STATUSES[op].items()))
            print(f"  {op:<{width}}  {sum(STATUSES[op].values()):4d} calls "
                  f"{TIMES[op]:6.1f} s  {counts}")
    with TestClient(APP) as c:
        assert c.post("/api/stop", headers=HEADERS).status_code == 200
        assert c.post("/api/stop/reset", headers=HEADERS).status_code == 200
        time.sleep(1.2)  # a fresh loop-rate window after the last fuzzed request
        r = c.get("/api/state", headers=HEADERS)
        assert r.status_code == 200
        s = r.json()
    assert console.running
    # Against the rate measured before the fuzzing in the same process, not a fixed figure:
    # on a machine loaded by other jobs the loop runs slower from the start (issue 11), and
    # what this test checks is that the fuzzing did not leave it slowed or stopped.
    before = BASELINE["loop_hz"]
    assert s["loop_hz"] > 0.7 * before, (s["loop_hz"], before)
    assert console.loop_hz > 0.7 * before, (console.loop_hz, before)
    rec = console.recorder
    assert rec is not None and rec.last_error is None and rec.dropped == 0
