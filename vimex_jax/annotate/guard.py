"""Who may talk to the annotation server: the Host allow-list, the per-run token, the Origin check.

The server runs on the user's machine, but the user's browser also runs pages from every site
they visit. Three checks keep those pages out (the handler applies them before any route):

* **Host allow-list**, on every request: ``127.0.0.1:PORT``, ``localhost:PORT``, ``[::1]:PORT``
  and the bound address. A page on ``evil.example`` whose name is made to resolve to 127.0.0.1
  (DNS rebinding) becomes same-origin with the server but still sends ``Host:
  evil.example:PORT``, so it is refused. When bound to every interface (``0.0.0.0`` or ``::``)
  any IP-address literal and this machine's own name are allowed as well: an address literal
  cannot be rebound to another machine, and the token below still guards the data.
* **Token**, on every ``/api/`` request and on the page itself: a random value per run
  (:func:`secrets.token_urlsafe`), printed in the address ``http://HOST:PORT/?token=...``.
  Opening that address sets it as an ``HttpOnly; SameSite=Strict`` cookie and redirects to
  ``/``, so the token leaves the address bar and the history; the page's own fetches then
  carry the cookie by themselves. Scripts may send the ``X-Vimex-Token`` header instead.
  Compared in constant time (:func:`hmac.compare_digest`). The cookie's name carries the port
  because browsers share cookies between the ports of one host. The page's JavaScript and CSS
  (``/static/``) are the package's own files, hold nothing of the user's and are served on the
  Host check alone.
* **Origin**, on every POST: when the browser sends an ``Origin`` it must be the server's own
  (``http://`` + the allowed Host of the request); ``null`` or any other site is refused.

Every refusal is :class:`~vimex_jax.annotate.common.HttpError` 403 with a one-line reason.
"""

from __future__ import annotations

import hmac
import ipaddress
import secrets
import socket
import urllib.parse
from email.message import Message

from vimex_jax.annotate.common import HttpError

TOKEN_HEADER = "X-Vimex-Token"
LOCAL_NAMES = ("127.0.0.1", "localhost", "::1")
WILDCARD_HOSTS = ("0.0.0.0", "::", "")


def parse_host(value: str) -> tuple[str, int] | None:
    """A ``Host`` header (``name``, ``name:port``, ``[v6]`` or ``[v6]:port``) → (lowercase name,
    port; 80 when absent), or None when it is not of that form."""
    value = value.strip()
    if value.startswith("["):
        end = value.find("]")
        if end < 0:
            return None
        name, rest = value[1:end], value[end + 1:]
        if rest and not rest.startswith(":"):
            return None
        port = rest[1:] if rest else None
    else:
        if value.count(":") > 1:
            return None  # an IPv6 address must be in brackets
        name, sep, port = value.partition(":")
        port = port if sep else None
    if not name or port == "" or (port is not None and not (port.isascii() and port.isdigit() and len(port) <= 5)):
        return None
    return name.lower(), int(port) if port is not None else 80


def _is_ip_literal(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


def _cookies(headers: Message) -> dict[str, str]:
    """``Cookie`` headers → {name: value}; tolerant of other apps' malformed cookies on the host
    (``http.cookies`` drops every cookie after the first one it cannot parse)."""
    out: dict[str, str] = {}
    for header in headers.get_all("Cookie") or []:
        for item in header.split(";"):
            name, sep, value = item.strip().partition("=")
            if sep:
                out.setdefault(name.strip(), value.strip().strip('"'))
    return out


class RequestGuard:
    """The three checks for a server bound to ``host``:``port`` (the real port, after binding).

    ``token``: the per-run secret, made with :func:`secrets.token_urlsafe` unless given.
    """

    def __init__(self, host: str, port: int, token: str | None = None):
        self.port = int(port)
        self.token = token if token is not None else secrets.token_urlsafe(32)
        self.cookie_name = f"vimex_token_{self.port}"
        bound = host.strip("[]").lower()
        self.wildcard = bound in WILDCARD_HOSTS
        names = set(LOCAL_NAMES)
        if self.wildcard:
            names.add(socket.gethostname().lower())
        else:
            names.add(bound)
        self.names = frozenset(names)

    @property
    def allowed_hosts(self) -> list[str]:
        """The Host values accepted, as a browser writes them (for messages and the warning)."""
        return [f"[{n}]:{self.port}" if ":" in n else f"{n}:{self.port}" for n in sorted(self.names)]

    # -- the checks ------------------------------------------------------------------------------
    def check_host(self, headers: Message) -> tuple[str, int]:
        """The request's (name, port) if its single ``Host`` header is allowed, else HttpError 403."""
        values = headers.get_all("Host") or []
        if len(values) != 1:
            raise HttpError(403, "request refused: it needs exactly one Host header" if values else
                            "request refused: no Host header")
        host = parse_host(values[0])
        ok = host is not None and host[1] == self.port and (
            host[0] in self.names or (self.wildcard and _is_ip_literal(host[0])))
        if not ok:
            raise HttpError(403, f"request refused: Host {values[0][:100]!r} is not this server's "
                                 f"(allowed: {', '.join(self.allowed_hosts)}{', any IP address' if self.wildcard else ''})")
        return host

    def token_matches(self, value: str | None) -> bool:
        """Whether ``value`` is this run's token (constant-time comparison)."""
        if not value:
            return False
        return hmac.compare_digest(value.encode("utf-8", "surrogateescape"), self.token.encode())

    def has_token(self, headers: Message) -> bool:
        """Whether the request carries the token in the ``X-Vimex-Token`` header or the cookie."""
        return self.token_matches(headers.get(TOKEN_HEADER)) or self.token_matches(_cookies(headers).get(self.cookie_name))

    def check_token(self, headers: Message) -> None:
        """HttpError 403 unless the request carries the token (header or cookie)."""
        if self.has_token(headers):
            return
        given = headers.get(TOKEN_HEADER) is not None or self.cookie_name in _cookies(headers)
        raise HttpError(403, "request refused: " + ("the token is not this run's" if given else "no token") +
                        " (open the address `vimex annotate` printed, http://...:PORT/?token=..., "
                        f"or send the {TOKEN_HEADER} header)")

    def check_origin(self, headers: Message, host: tuple[str, int]) -> None:
        """HttpError 403 when an ``Origin`` header is present and is not ``http://`` + ``host``."""
        origin = headers.get("Origin")
        if origin is None:
            return
        parts = urllib.parse.urlsplit(origin.strip())
        own = parts.scheme == "http" and not parts.path and parse_host(parts.netloc) == host
        if not own:
            raise HttpError(403, f"request refused: Origin {origin[:100]!r} is not this server's own")

    # -- the first page load ---------------------------------------------------------------------
    def cookie(self) -> str:
        """The ``Set-Cookie`` value that stores the token for the page's later requests."""
        return f"{self.cookie_name}={self.token}; Path=/; HttpOnly; SameSite=Strict"

    def url(self, host: str) -> str:
        """The address to open, token included; a wildcard bind is shown as its loopback address."""
        host = host.strip("[]")
        name = ("::1" if ":" in host else "127.0.0.1") if self.wildcard else host
        name = f"[{name}]" if ":" in name else name
        return f"http://{name}:{self.port}/?token={self.token}"
