"""`vimex annotate`'s request guard: Host allow-list, per-run token, Origin check (DNS rebinding
and cross-site requests from other pages in the user's browser)."""

import http.client
import json
import threading
import urllib.parse
from pathlib import Path

import pytest

from test_annotate_api import Client, build_workspace, canvas_png, cli_server, files_under, start
from vimex_jax.annotate import TOKEN_HEADER, RequestGuard, make_server
from vimex_jax.annotate.guard import parse_host


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    root = tmp_path_factory.mktemp("guard")
    ws, truth, _ = build_workspace(root)
    server = start(ws)
    yield root, server, truth
    server.shutdown()
    server.server_close()


def raw_request(server, method, path, headers, body=None, host=...):
    """One request to ``server`` (a server, or the port of one on 127.0.0.1) with exactly
    ``headers`` (``host``: the Host header, by default 127.0.0.1:PORT; None sends none)."""
    port = server if isinstance(server, int) else server.server_address[1]
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
    conn.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
    if host is ...:
        host = f"127.0.0.1:{port}"
    if host is not None:
        conn.putheader("Host", host)
    for k, v in headers.items():
        conn.putheader(k, v)
    data = json.dumps(body).encode() if body is not None else b""
    if body is not None:
        conn.putheader("Content-Type", "application/json")
    if method == "POST":
        conn.putheader("Content-Length", str(len(data)))
    conn.endheaders(data or None)
    res = conn.getresponse()
    payload = res.read()
    conn.close()
    return res, payload


def part_dir(root, name):
    return root / "photos/mug/scribbles/mug" / name


API_GETS = ["/api/state", "/api/image?object=mug&index=0", "/api/scene?index=0", "/api/negatives?object=mug",
            "/api/negative_image?object=mug&index=0", "/api/scribble?object=mug&part=handle&index=0",
            "/api/check?object=mug&source=exemplar&index=0"]


@pytest.mark.parametrize("host", ["evil.example:{port}", "evil.example", "127.0.0.1:{other}", "127.0.0.1",
                                  "localhost.:{port}", "127.0.0.1.evil.example:{port}", "[::1]", "::1:{port}",
                                  "[::2]:{port}", "0.0.0.0:{port}", "", None])
def test_a_foreign_or_missing_host_is_refused_everywhere(served, host):
    root, server, truth = served
    port = server.server_address[1]
    host = host if host is None else host.format(port=port, other=port + 1)
    before = files_under(root)
    auth = {TOKEN_HEADER: server.token}
    for path in ["/", f"/?token={server.token}", "/static/app.js", *API_GETS]:
        res, payload = raw_request(server, "GET", path, auth, host=host)
        assert res.status == 403, (host, path, res.status)
        assert b"Host" in payload and b"mug" not in payload and str(root).encode() not in payload
        assert res.getheader("Set-Cookie") is None
    res, payload = raw_request(server, "POST", "/api/part", auth, {"object": "mug", "action": "add", "name": "rebound"},
                               host=host)
    assert res.status == 403 and "Host" in json.loads(payload)["error"]
    assert files_under(root) == before and not part_dir(root, "rebound").exists()


def test_the_loopback_names_are_allowed(served):
    root, server, truth = served
    port = server.server_address[1]
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", f"LOCALHOST:{port}", f"[::1]:{port}"):
        res, payload = raw_request(server, "GET", "/api/state", {TOKEN_HEADER: server.token}, host=host)
        assert res.status == 200, (host, payload)
        assert json.loads(payload)["objects"][0]["name"] == "mug"


def test_two_host_headers_are_refused(served):
    root, server, truth = served
    port = server.server_address[1]
    conn = http.client.HTTPConnection(*server.server_address[:2], timeout=60)
    conn.putrequest("GET", "/api/state", skip_host=True)
    conn.putheader("Host", f"127.0.0.1:{port}")
    conn.putheader("Host", f"evil.example:{port}")
    conn.putheader(TOKEN_HEADER, server.token)
    conn.endheaders()
    res = conn.getresponse()
    assert res.status == 403 and "Host" in json.loads(res.read())["error"]


@pytest.mark.parametrize("path", API_GETS)
def test_every_api_read_needs_the_token(served, path):
    root, server, truth = served
    for headers in ({}, {TOKEN_HEADER: ""}, {TOKEN_HEADER: "x" + server.token[1:]}, {TOKEN_HEADER: server.token[:-1]},
                    {"Cookie": f"{server.guard.cookie_name}=wrong"},
                    {"Cookie": f"vimex_token_{server.server_address[1] + 1}={server.token}"},  # another port's cookie
                    {TOKEN_HEADER: "é" * 43}):  # not ASCII: refused, not a 500
        res, payload = raw_request(server, "GET", path, headers)
        assert res.status == 403, (path, headers, res.status)
        error = json.loads(payload)["error"]
        assert "token" in error and server.token not in error
    # A token as a query parameter is not a credential for the API (it would end up in logs).
    res, _ = raw_request(server, "GET", path + ("&" if "?" in path else "?") + f"token={server.token}", {})
    assert res.status == 403


def test_every_api_edit_needs_the_token(served):
    root, server, truth = served
    before = files_under(root)
    task_before = (root / "photos/mug/task/manifest.json").read_bytes()
    edits = [("/api/part", {"object": "mug", "action": "add", "name": "stolen"}),
             ("/api/scribble", {"object": "mug", "part": "handle", "index": 0, "png": canvas_png(truth["mug_0"][1])}),
             ("/api/decision", {"object": "mug", "index": 0, "decision": "remove"})]
    for path, body in edits:
        for headers in ({}, {TOKEN_HEADER: "not-the-token"}, {"Cookie": f"{server.guard.cookie_name}=not-the-token"}):
            res, payload = raw_request(server, "POST", path, headers, body)
            assert res.status == 403 and "token" in json.loads(payload)["error"], (path, headers)
    assert files_under(root) == before
    assert (root / "photos/mug/task/manifest.json").read_bytes() == task_before


def test_the_cookie_or_the_header_is_enough(served):
    root, server, truth = served
    cookie = f"other=1; broken; {server.guard.cookie_name}={server.token}; later=2"
    for headers in ({TOKEN_HEADER: server.token}, {"Cookie": cookie}):
        res, payload = raw_request(server, "GET", "/api/state", headers)
        assert res.status == 200 and json.loads(payload)["objects"][0]["name"] == "mug"


def test_first_page_load_sets_the_cookie_and_drops_the_token(served):
    root, server, truth = served
    url = urllib.parse.urlsplit(server.url)
    assert url.netloc == f"127.0.0.1:{server.server_address[1]}"
    assert urllib.parse.parse_qs(url.query) == {"token": [server.token]}
    res, _ = raw_request(server, "GET", f"{url.path}?{url.query}", {})
    assert res.status == 303 and res.getheader("Location") == "/"
    cookie = res.getheader("Set-Cookie")
    attrs = [a.strip() for a in cookie.split(";")]
    assert attrs[0] == f"{server.guard.cookie_name}={server.token}"
    assert {"HttpOnly", "SameSite=Strict", "Path=/"} <= set(attrs)
    # The browser now sends the cookie: the page and the API answer.
    sent = {"Cookie": attrs[0]}
    res, html = raw_request(server, "GET", "/", sent)
    assert res.status == 200 and b"/static/app.js" in html and res.getheader("Referrer-Policy") == "no-referrer"
    assert raw_request(server, "GET", "/api/state", sent)[0].status == 200


def test_the_page_without_the_token_explains_itself(served):
    root, server, truth = served
    for path in ("/", "/index.html", "/?token=" + "x" * len(server.token), "/?token="):
        res, text = raw_request(server, "GET", path, {})
        assert res.status == 403 and res.getheader("Set-Cookie") is None, path
        assert b"token" in text and b"mug" not in text and text.count(b"\n") == 1
    # The page's scripts and styles are the package's own files: the Host check is enough.
    res, js = raw_request(server, "GET", "/static/app.js", {})
    assert res.status == 200 and js == (Path(__file__).parents[1] / "vimex_jax/annotate/static/app.js").read_bytes()


@pytest.mark.parametrize("origin", ["http://evil.example", "http://evil.example:{port}", "null",
                                    "https://127.0.0.1:{port}", "http://127.0.0.1:{other}", "http://localhost:{port}",
                                    "http://127.0.0.1:{port}/x", "file://"])
def test_a_post_from_another_origin_is_refused(served, origin):
    root, server, truth = served
    port = server.server_address[1]
    origin = origin.format(port=port, other=port + 1)
    headers = {TOKEN_HEADER: server.token, "Origin": origin}
    res, payload = raw_request(server, "POST", "/api/part", headers, {"object": "mug", "action": "add", "name": "forged"})
    assert res.status == 403 and "Origin" in json.loads(payload)["error"], origin
    assert not part_dir(root, "forged").exists()


def test_a_post_from_its_own_page_is_accepted(served):
    root, server, truth = served
    port = server.server_address[1]
    headers = {TOKEN_HEADER: server.token, "Origin": f"http://127.0.0.1:{port}"}
    res, payload = raw_request(server, "POST", "/api/part", headers, {"object": "mug", "action": "add", "name": "own"})
    assert res.status == 200 and "own" in json.loads(payload)["parts"]
    assert part_dir(root, "own").is_dir()
    res, _ = raw_request(server, "POST", "/api/part", {**headers, "Origin": f"http://localhost:{port}"},
                         {"object": "mug", "action": "delete", "name": "own"}, host=f"localhost:{port}")
    assert res.status == 200 and not part_dir(root, "own").exists()


def test_a_refused_post_closes_its_connection(served):
    """The unread body of a refused POST must not be parsed as a next request."""
    root, server, truth = served
    conn = http.client.HTTPConnection(*server.server_address[:2], timeout=60)
    conn.request("POST", "/api/part", body=json.dumps({"object": "mug", "action": "add", "name": "x"}),
                 headers={"Content-Type": "application/json"})
    res = conn.getresponse()
    res.read()
    assert res.status == 403 and res.getheader("Connection") == "close"


def test_the_log_does_not_show_the_token(served, capsys):
    root, server, truth = served
    server.verbose = True
    try:
        raw_request(server, "GET", f"/?token={server.token}", {})
    finally:
        server.verbose = False
    err = capsys.readouterr().err
    assert "GET /?token=... " in err and server.token not in err


@pytest.mark.parametrize("value, expect", [
    ("127.0.0.1:8765", ("127.0.0.1", 8765)), ("LocalHost:1", ("localhost", 1)), ("[::1]:8765", ("::1", 8765)),
    ("[::1]", ("::1", 80)), ("example.org", ("example.org", 80)), ("::1", None), ("::1:8765", None), ("[::1", None),
    ("[::1]x", None), ("a:", None), (":80", None), ("a:b", None), ("a:123456", None), ("a:١٢", None), ("", None)])
def test_parse_host(value, expect):
    assert parse_host(value) == expect


def test_tokens_differ_per_run_and_wildcard_binds_allow_addresses():
    a, b = RequestGuard("127.0.0.1", 80), RequestGuard("127.0.0.1", 80)
    assert a.token != b.token and len(a.token) >= 32
    wild = RequestGuard("0.0.0.0", 9000)
    assert wild.url("0.0.0.0") == f"http://127.0.0.1:9000/?token={wild.token}"
    assert RequestGuard("::", 9000).url("::").startswith("http://[::1]:9000/?token=")
    assert RequestGuard("::1", 9000).url("::1").startswith("http://[::1]:9000/?token=")
    for host in ("192.0.2.7:9000", "[2001:db8::1]:9000", "localhost:9000"):
        assert wild.check_host(_Headers(Host=host)) == parse_host(host)
    from vimex_jax.annotate.common import HttpError

    for host in ("evil.example:9000", "192.0.2.7:9001"):
        with pytest.raises(HttpError, match="Host"):
            wild.check_host(_Headers(Host=host))
    with pytest.raises(HttpError, match="Host"):
        RequestGuard("127.0.0.1", 9000).check_host(_Headers(Host="192.0.2.7:9000"))


class _Headers(dict):
    """The part of http.server's header object the guard reads."""

    def get_all(self, name, default=None):
        return [self[name]] if name in self else default


def test_cli_on_every_interface_warns_and_still_needs_the_token(served):
    """`vimex annotate --host 0.0.0.0`: a warning on stderr, the token still required."""
    with cli_server(served[0] / "photos/mug", "--host", "0.0.0.0") as (proc, url, token):
        state = "/api/state"
        assert raw_request(url.port, "GET", state, {})[0].status == 403
        assert raw_request(url.port, "GET", state, {TOKEN_HEADER: token})[0].status == 200
        # This machine by one of its addresses, as another machine would reach it.
        assert raw_request(url.port, "GET", state, {TOKEN_HEADER: token}, host=f"192.0.2.7:{url.port}")[0].status == 200
        assert raw_request(url.port, "GET", state, {TOKEN_HEADER: token}, host=f"evil.example:{url.port}")[0].status == 403
    assert "warning: --host 0.0.0.0 serves beyond this machine" in proc.stderr_text
    assert token not in proc.stderr_text


def test_make_server_binds_ipv6_loopback(served):
    root, server, truth = served
    try:
        v6 = make_server(server.workspace, "::1", 0)
    except Exception as err:  # noqa: BLE001 - a machine without IPv6 refuses the bind itself
        pytest.fail(f"binding [::1] failed: {err}")
    try:
        threading.Thread(target=v6.serve_forever, daemon=True).start()
        assert v6.url.startswith(f"http://[::1]:{v6.server_address[1]}/?token=")
        c = Client(v6)
        assert c.get("/api/state")[0] == 200 and Client(v6, token=None).get("/api/state")[0] == 403
    finally:
        v6.shutdown()
        v6.server_close()
