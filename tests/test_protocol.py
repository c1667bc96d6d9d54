"""The page and the server share one command list: ``static/js/protocol.js`` is what
``python -m app.protocol`` generates from the command table, and every command's REST
route exists in the app with that method."""

from __future__ import annotations

from fastapi.routing import APIRoute

from app.api import create_app, iter_routes
from app.api.commands import COMMANDS, READS
from app.protocol import PROTOCOL_JS, render
from app.runtime import Console


def test_committed_protocol_js_is_the_generators_output():
    assert PROTOCOL_JS.read_text() == render(), "run: python -m app.protocol"


def test_every_command_has_its_rest_route():
    app = create_app(Console(), token="t")
    routes = {(m, r.path) for r in iter_routes(app) if isinstance(r, APIRoute)
              for m in r.methods}
    for name, spec in COMMANDS.items():
        assert (spec.method, spec.path) in routes, name
    for name, (method, path) in READS.items():
        assert (method, path) in routes, name


def test_protocol_lists_every_command_sorted():
    text = render()
    names = [line.split('"')[1] for line in text.splitlines() if line.startswith('  "')]
    assert names == sorted({*COMMANDS, *READS})
    assert '"stop": Object.freeze({ method: "POST", path: "/api/stop", lease: false, ' \
           'kind: "safe" })' in text


def test_route_placeholders_are_body_fields():
    """The page fills a route's ``{placeholders}`` from the command's body (the same body
    it would send over the WebSocket): each one must be a field of the body model."""
    import re

    for name, spec in COMMANDS.items():
        for key in re.findall(r"\{(\w+)\}", spec.path):
            assert spec.body is not None and key in spec.body.model_fields, (name, key)
