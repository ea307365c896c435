"""``vimex annotate``'s web server: the page (``static/``) and the JSON endpoints it calls.

The page (plain HTML, JavaScript and CSS, no build step, no CDN) talks to the endpoints below;
:class:`~vimex_jax.annotate.workspace.Workspace` answers them and writes every edit to disk at
once. Before any route, :class:`~vimex_jax.annotate.guard.RequestGuard` checks the ``Host``
(every request), the per-run token (the page and every ``/api/`` request) and, on POST, the
``Origin``; refusals are 403 with a one-line reason. ``AnnotateServer.url`` is the address to
open: ``http://127.0.0.1:PORT/?token=...``; loading it stores the token as a cookie and
redirects to ``/``.

Why the standard library's ``http.server`` (``ThreadingHTTPServer``): the tool runs on the
user's own machine for one user at a time, so it needs no framework's routing, sessions or
scaling, and a web framework would be one more dependency for every install of a library
whose users mostly embed it in robot stacks. It binds 127.0.0.1 by default.

Endpoints (all answer JSON errors ``{"error": message}`` with a 4xx status on bad input):

    GET  /api/state                                   objects, exemplars, parts, colours
    GET  /api/image?object=O&index=I                  an exemplar photo
    GET  /api/scene?index=I                           a scene photo (--scenes)
    GET  /api/scribble?object=O&part=P&index=I        the saved mask as RGBA PNG (alpha = mask)
    POST /api/scribble  {object, part, index, png}    png: "data:image/png;base64,..."; empty = erase
    POST /api/part      {object, action, name, new_name}   action: add | rename | delete
    GET  /api/negatives?object=O[&refresh=1]          mined negatives (recognition.mining)
    GET  /api/negative_image?object=O&index=I         thumbnail (placeholder if the file is gone)
    POST /api/decision  {object, index, decision}     keep | positive | remove
    GET  /api/check?object=O&source=exemplar|scene&index=I[&part=P]
                                                      part-probability overlay, RGBA PNG

POST bodies must be ``application/json`` (a cross-site form cannot send that without the
browser asking first, and no CORS header is ever granted).
"""

from __future__ import annotations

import http.server
import json
import mimetypes
import os
import re
import socket
import urllib.parse
from pathlib import Path
from typing import Any, Callable

from vimex_jax.annotate.common import MAX_BODY_BYTES, HttpError
from vimex_jax.annotate.guard import RequestGuard
from vimex_jax.annotate.pictures import decode_mask_data_url, part_overlay
from vimex_jax.annotate.workspace import Workspace, open_workspace
from vimex_jax.errors import InputError, VimexError

__all__ = ["MAX_BODY_BYTES", "AnnotateServer", "HttpError", "RequestGuard", "Workspace", "decode_mask_data_url",
           "make_server", "open_workspace", "part_overlay"]

STATIC = Path(__file__).parent / "static"
PAGES = ("/", "/index.html")
_TOKEN_IN_LOG = re.compile(r"token=[^&\s\"]*")


class _Handler(http.server.BaseHTTPRequestHandler):
    server_version = "vimex-annotate"
    protocol_version = "HTTP/1.1"

    @property
    def ws(self) -> Workspace:
        return self.server.workspace  # type: ignore[attr-defined]

    @property
    def guard(self) -> RequestGuard:
        return self.server.guard  # type: ignore[attr-defined]

    def log_message(self, format, *args):  # noqa: A002 - the base class's signature
        if getattr(self.server, "verbose", False):
            super().log_message(format, *(_TOKEN_IN_LOG.sub("token=...", a) if isinstance(a, str) else a for a in args))

    def _send(self, status: int, body: bytes, ctype: str, headers: dict[str, str] | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Referrer-Policy", "no-referrer")
        self.send_header("X-Frame-Options", "DENY")
        if self.close_connection:
            self.send_header("Connection", "close")
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, obj: Any) -> None:
        self._send(status, json.dumps(obj).encode(), "application/json")

    def _query(self) -> dict[str, str]:
        q = urllib.parse.parse_qs(urllib.parse.urlsplit(self.path).query, keep_blank_values=True)
        for k, v in q.items():
            if len(v) != 1:
                raise HttpError(400, f"query parameter {k!r} given {len(v)} times")
        return {k: v[0] for k, v in q.items()}

    def _body(self) -> dict:
        ctype = self.headers.get("Content-Type", "")
        if ctype.split(";")[0].strip().lower() != "application/json":
            raise HttpError(415, f"request body must be application/json, got {ctype or 'no Content-Type'!r}")
        length = self.headers.get("Content-Length")
        if length is None or not length.isdigit():
            raise HttpError(411, "request needs a Content-Length header")
        if int(length) > MAX_BODY_BYTES:
            raise HttpError(413, f"request body of {int(length)} bytes is larger than the limit of {MAX_BODY_BYTES}")
        raw = self.rfile.read(int(length))
        self._body_read = True
        try:
            body = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise HttpError(400, f"request body is not valid JSON ({err})") from None
        if not isinstance(body, dict):
            raise HttpError(400, "request body must be a JSON object")
        return body

    def _check(self, route: str) -> None:
        """The guard's checks for this request (HttpError 403 on the first that fails)."""
        host = self.guard.check_host(self.headers)
        if self.command == "POST":
            self.guard.check_origin(self.headers, host)
        if route.startswith("/api/"):
            self.guard.check_token(self.headers)

    def _page(self) -> None:
        """The page: ``/?token=...`` stores the token as a cookie and redirects to ``/`` (so the
        token leaves the address bar); without a valid token or cookie, 403."""
        given = self._query().get("token")
        if given is not None:
            if not self.guard.token_matches(given):
                raise HttpError(403, "request refused: the token in the address is not this run's "
                                     "(it changes every run: open the address `vimex annotate` printed last)")
            self._send(303, b"", "text/plain", {"Location": "/", "Set-Cookie": self.guard.cookie()})
            return
        self.guard.check_token(self.headers)
        self._send(200, (STATIC / "index.html").read_bytes(), "text/html; charset=utf-8")

    def _dispatch(self, routes: dict[str, Callable[[], None]]) -> None:
        route = urllib.parse.urlsplit(self.path).path
        try:
            self._check(route)
            handler = routes.get(route)
            if handler is None:
                raise HttpError(404, f"no such endpoint {route!r}")
            handler()
        except HttpError as err:
            self._discard_body()
            if route in PAGES:  # what a browser shows when the page itself is refused
                self._send(err.status, f"vimex annotate: {err}\n".encode(), "text/plain; charset=utf-8")
            else:
                self._json(err.status, {"error": str(err)})
        except VimexError as err:
            self._json(400, {"error": str(err)})
        except FileNotFoundError as err:  # a photo or scribble removed while the page was open
            self._json(404, {"error": f"{err.strerror}: {err.filename}"})
        except Exception as err:  # a bug: still answer JSON so the page can show it
            import traceback

            traceback.print_exc()
            self._json(500, {"error": f"internal error: {type(err).__name__}: {err}"})

    def _discard_body(self) -> None:
        # An unread body would be parsed as the next request on this keep-alive connection.
        if self.command == "POST" and not self._body_read:
            self.close_connection = True

    def do_GET(self) -> None:  # noqa: N802 - http.server's naming
        q = self._query
        ws = self.ws

        def static(name: str) -> Callable[[], None]:
            def serve() -> None:
                data = (STATIC / name).read_bytes()
                self._send(200, data, mimetypes.guess_type(name)[0] or "application/octet-stream")
            return serve

        def png_or_404(data: bytes | None, what: str) -> None:
            if data is None:
                raise HttpError(404, f"no saved {what}")
            self._send(200, data, "image/png")

        routes = {p: self._page for p in PAGES}
        routes.update({f"/static/{n}": static(n) for n in os.listdir(STATIC) if not n.startswith(".")})
        routes.update({
            "/api/state": lambda: self._json(200, ws.state()),
            "/api/image": lambda: self._send(200, *ws.image_bytes(q().get("object"), q().get("index"))),
            "/api/scene": lambda: self._send(200, *ws.scene_bytes(q().get("index"))),
            "/api/scribble": lambda: png_or_404(ws.scribble_png(q().get("object"), q().get("part"), q().get("index")), "scribble"),
            "/api/negatives": lambda: self._json(200, ws.negatives(q().get("object"), q().get("refresh") in ("1", "true"))),
            "/api/negative_image": lambda: self._send(200, *ws.negative_image(q().get("object"), q().get("index"))),
            "/api/check": lambda: self._send(200, ws.check_png(q().get("object"), q().get("source"), q().get("index"), q().get("part")), "image/png"),
        })
        self._dispatch(routes)

    do_HEAD = do_GET

    def do_POST(self) -> None:  # noqa: N802
        ws = self.ws
        self._body_read = False

        def post(fn: Callable[[dict], dict]) -> Callable[[], None]:
            def run() -> None:
                self._json(200, fn(self._body()))
            return run

        self._dispatch({"/api/scribble": post(ws.save_scribble), "/api/part": post(ws.part_action),
                        "/api/decision": post(ws.decide)})


class AnnotateServer(http.server.ThreadingHTTPServer):
    """``ThreadingHTTPServer`` holding the :class:`Workspace` its handlers serve and the
    :class:`RequestGuard` (Host allow-list, token, Origin) every request passes first.

    An IPv6 ``host`` (``::1``, ``::``) binds an IPv6 socket. ``token``: this run's secret
    (random unless given).
    """

    daemon_threads = True

    def __init__(self, address: tuple[str, int], workspace: Workspace, verbose: bool = False,
                 token: str | None = None):
        self.address_family = socket.AF_INET6 if ":" in address[0] else socket.AF_INET
        super().__init__(address, _Handler)
        self.workspace = workspace
        self.verbose = verbose
        self.guard = RequestGuard(address[0], self.server_address[1], token)

    @property
    def token(self) -> str:
        """This run's token: in the address, the cookie or the ``X-Vimex-Token`` header."""
        return self.guard.token

    @property
    def url(self) -> str:
        """The address to open, ``http://HOST:PORT/?token=...`` (127.0.0.1 for a wildcard bind)."""
        return self.guard.url(self.server_address[0])


def make_server(workspace: Workspace, host: str = "127.0.0.1", port: int = 8765, verbose: bool = False,
                token: str | None = None) -> AnnotateServer:
    """A server for ``workspace`` bound to ``host:port`` (port 0: a free one); call ``serve_forever``.

    ``host`` may be a name, an IPv4 or an IPv6 address (with or without brackets). Raises
    InputError when the address is taken or cannot be bound.
    """
    host = host.strip("[]")
    try:
        return AnnotateServer((host, int(port)), workspace, verbose, token)
    except (OSError, OverflowError) as err:
        raise InputError(f"cannot listen on {host}:{port}: {getattr(err, 'strerror', None) or err}") from None
