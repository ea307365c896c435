"""`vimex annotate`'s JSON endpoints, against a server running in a thread on a free port."""

import atexit
import base64
import contextlib
import functools
import http.client
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import urllib.parse
from pathlib import Path

import cv2
import numpy as np
import pytest

from vimex_jax import scribbles
from vimex_jax.annotate import MAX_BODY_BYTES, TOKEN_HEADER, make_server, open_workspace
from vimex_jax.annotate.server import part_overlay
from vimex_jax.fields import PartSet, part_probability_2d
from vimex_jax.recognition.mining import mine_negatives
from vimex_jax.recognition.source import ArraySource
from vimex_jax.recognition.distance import SinkhornConfig
from vimex_jax.recognition.store import NegativeStore
from vimex_jax.recognition.topk import SearchConfig
from vimex_jax.task import TaskDescription

H, W = 96, 80
# Few Sinkhorn iterations and small chunks keep mining fast; the reference mines with the same.
SEARCH = SearchConfig(sinkhorn=SinkhornConfig(iterations=20), chunk=4, block=8)


def mug(rng, h=H, w=W):
    """A red body and a blue-striped handle on black; returns (rgb, handle mask, body mask)."""
    img = np.zeros((h, w, 3), np.uint8)
    y0, x0 = rng.integers(8, 14, size=2)
    body = np.zeros((h, w), bool)
    body[y0:y0 + 50, x0:x0 + 36] = True
    handle = np.zeros((h, w), bool)
    handle[y0 + 12:y0 + 38, x0 + 36:x0 + 50] = True
    img[body] = (200, 40, 30) + rng.integers(0, 20, size=3)
    img[handle] = (30, 60, 210)
    img[handle & (np.arange(h)[:, None] % 4 < 2)] = (240, 240, 250)
    return img, handle, body


def write_rgb(path, rgb):
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


@functools.cache
def _base() -> tuple[Path, dict]:
    """Photos of a mug, a negative store with two more mugs (mined) among noise, one scene,
    and the task `vimex annotate PHOTOS` creates; built once per test process."""
    from vimex_jax import datasets
    from vimex_jax.features.registry import make_featurizer
    from vimex_jax.recognition.build import BuildConfig, build_store

    root = Path(tempfile.mkdtemp(prefix="vimex-annotate-"))
    atexit.register(shutil.rmtree, root, ignore_errors=True)
    rng = np.random.default_rng(0)
    for d in ("photos/mug", "negs", "scenes"):
        (root / d).mkdir(parents=True)
    truth = {}
    for i in range(3):
        truth[f"mug_{i}"] = mug(rng)
        write_rgb(root / "photos/mug" / f"mug_{i}.png", truth[f"mug_{i}"][0])
    for i in range(2):
        write_rgb(root / "negs" / f"a_mug_{i}.png", mug(rng)[0])
    for i in range(4):
        noise = rng.integers(0, 255, size=(H, W, 3), dtype=np.uint8)
        write_rgb(root / "negs" / f"noise_{i}.png", cv2.GaussianBlur(noise, (0, 0), 1 + i))
    write_rgb(root / "scenes" / "scene_0.png", mug(rng)[0])
    build_store(datasets.ImageFolder(root / "negs"), make_featurizer("classical"), root / "negs.store",
                BuildConfig(chunk=4, batch=4, workers=1), progress=False)
    (root / "negs" / "noise_3.png").unlink()
    open_workspace(root / "photos/mug", negatives=root / "negs.store", log=lambda m: None)
    return root, truth


def build_workspace(root: Path):
    """A fresh copy of the shared photos and task in ``root`` (the store is shared, read-only).

    Returns (workspace, {stem: (rgb, handle, body)}, store path). The source file of one store
    entry is gone, so its thumbnail must be the placeholder.
    """
    base, truth = _base()
    for d in ("photos", "negs", "scenes"):
        shutil.copytree(base / d, root / d)
    ws = open_workspace(root / "photos/mug", scenes=root / "scenes", search=SEARCH, log=lambda m: None)
    return ws, truth, base / "negs.store"


def start(ws):
    server = make_server(ws, "127.0.0.1", 0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


class Client:
    """Requests to a server as a script would make them: with the run's token in X-Vimex-Token
    unless ``token`` is None (or another value)."""

    def __init__(self, server, token=...):
        self.host, self.port = server.server_address[:2]
        self.token = server.token if token is ... else token

    def request(self, method, path, body=None, headers=None, raw=None):
        conn = http.client.HTTPConnection(self.host, self.port, timeout=60)
        data = raw if raw is not None else (json.dumps(body).encode() if body is not None else None)
        hdrs = {"Content-Type": "application/json"} if data is not None else {}
        if self.token is not None:
            hdrs[TOKEN_HEADER] = self.token
        hdrs.update(headers or {})
        conn.request(method, path, body=data, headers=hdrs)
        res = conn.getresponse()
        payload = res.read()
        conn.close()
        ctype = res.getheader("Content-Type", "")
        return res.status, (json.loads(payload) if "json" in ctype else payload), ctype

    def get(self, path, **params):
        return self.request("GET", path + ("?" + urllib.parse.urlencode(params) if params else ""))

    def post(self, path, body, **kw):
        return self.request("POST", path, body, **kw)


def data_url(mask_or_rgba):
    ok, buf = cv2.imencode(".png", mask_or_rgba)
    assert ok
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode()


def canvas_png(mask):
    """What the page posts: white where drawn, alpha 255 there (BGRA for cv2)."""
    rgba = np.zeros(mask.shape + (4,), np.uint8)
    rgba[mask] = 255
    return data_url(rgba)


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    root = tmp_path_factory.mktemp("annotate")
    ws, truth, store_path = build_workspace(root)
    server = start(ws)
    yield root, ws, truth, store_path, Client(server)
    server.shutdown()
    server.server_close()


def files_under(root):
    return {p for p in Path(root).rglob("*")}


def load_task(root):
    return TaskDescription.load(root / "photos/mug/task")


def test_state_lists_the_created_task(env):
    root, ws, truth, store_path, c = env
    status, state, _ = c.get("/api/state")
    assert status == 200
    (obj,) = state["objects"]
    assert obj["name"] == "mug"
    assert [im["name"] for im in obj["images"]] == ["mug_0.png", "mug_1.png", "mug_2.png"]
    assert all((im["width"], im["height"]) == (W, H) for im in obj["images"])
    assert obj["negatives"]["count"] == 6
    assert state["scenes"] == [{"index": 0, "name": "scene_0.png"}]
    task = load_task(root)
    assert task.objects["mug"].image_names == ["mug_0.png", "mug_1.png", "mug_2.png"]
    assert task.c_mean == pytest.approx(NegativeStore.open(store_path).c_mean)


def test_page_and_static_files_are_served(env):
    c = env[4]
    status, html, ctype = c.get("/")
    assert status == 200 and "text/html" in ctype and b"/static/app.js" in html
    for name in ("app.js", "style.css"):
        status, body, _ = c.get(f"/static/{name}")
        assert status == 200 and body == (Path(__file__).parents[1] / "vimex_jax/annotate/static" / name).read_bytes()


def test_scribble_saves_mask_and_rebuilds_part(env):
    root, ws, truth, store_path, c = env
    assert c.post("/api/part", {"object": "mug", "action": "add", "name": "handle"})[0] == 200
    for i in (0, 2):
        rgb, handle, _ = truth[f"mug_{i}"]
        status, res, _ = c.post("/api/scribble", {"object": "mug", "part": "handle", "index": i, "png": canvas_png(handle)})
        assert status == 200, res
        assert res["pixels"] == int(handle.sum()) and res["warnings"] == []
    f = root / "photos/mug/scribbles/mug/handle/mug_0.png"
    saved = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
    assert saved.shape == (H, W) and saved.dtype == np.uint8
    np.testing.assert_array_equal(saved != 0, truth["mug_0"][1])
    assert not [p for p in f.parent.iterdir() if p.name.startswith(".")]  # no temporary left over

    # The page reloads the mask as RGBA whose alpha is the mask.
    status, png, ctype = c.get("/api/scribble", object="mug", part="handle", index=0)
    assert status == 200 and ctype == "image/png"
    rgba = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(rgba[..., 3] != 0, truth["mug_0"][1])
    assert c.get("/api/scribble", object="mug", part="handle", index=1)[0] == 404

    # The task on disk holds the part `vimex describe` would build from the same files.
    from vimex_jax.features.registry import make_featurizer
    from vimex_jax.recognition.stats import c_part

    feat = make_featurizer("classical")
    stats = NegativeStore.open(store_path).stats
    ref = []
    for i in (0, 2):
        rgb, handle, _ = truth[f"mug_{i}"]
        desc, tr = feat.describe(rgb[None], np.ones((1, H, W), bool))
        tr = type(tr)(*(np.asarray(x[0]) for x in tr))
        ref.append(scribbles.part_descriptors(np.asarray(desc.spatial[0]), handle, tr, feat))
    ref = np.concatenate(ref)
    part = load_task(root).objects["mug"].parts["handle"]
    np.testing.assert_allclose(part.descriptors, ref, atol=1e-6)
    assert part.c_A == pytest.approx(float(c_part(stats, ref)), abs=1e-6)


def test_part_rename_delete_and_erase(env):
    root, ws, truth, store_path, c = env
    base = root / "photos/mug/scribbles/mug"
    assert c.post("/api/part", {"object": "mug", "action": "add", "name": "body"})[0] == 200
    assert c.post("/api/part", {"object": "mug", "action": "add", "name": "body"})[0] == 409
    body = truth["mug_1"][2]
    assert c.post("/api/scribble", {"object": "mug", "part": "body", "index": 1, "png": canvas_png(body)})[0] == 200
    assert list(load_task(root).objects["mug"].parts) == ["handle", "body"]
    status, res, _ = c.post("/api/part", {"object": "mug", "action": "rename", "name": "body", "new_name": "mug body"})
    assert status == 200 and res["parts"] == ["handle", "mug body"]
    assert (base / "mug body/mug_1.png").is_file() and not (base / "body").exists()
    assert list(load_task(root).objects["mug"].parts) == ["handle", "mug body"]
    # An empty drawing erases the image's scribble; the part has no descriptors left.
    status, res, _ = c.post("/api/scribble", {"object": "mug", "part": "mug body", "index": 1,
                                               "png": canvas_png(np.zeros((H, W), bool))})
    assert status == 200 and res["pixels"] == 0 and res["descriptors"] == 0
    assert not (base / "mug body/mug_1.png").exists()
    assert list(load_task(root).objects["mug"].parts) == ["handle"]
    assert c.post("/api/part", {"object": "mug", "action": "delete", "name": "mug body"})[0] == 200
    assert not (base / "mug body").exists()
    assert [p["name"] for p in c.get("/api/state")[1]["objects"][0]["parts"]] == ["handle"]


BAD_NAMES = ["../evil", "..", "/tmp/evil", "a/b", "a\\b", "", ".hidden", "x" * 65, "%2e%2e%2fevil", "..%2fevil"]


@pytest.mark.parametrize("name", BAD_NAMES)
def test_part_names_cannot_escape(env, name):
    root, ws, truth, store_path, c = env
    before = files_under(root.parent)
    for body in ({"object": "mug", "action": "add", "name": urllib.parse.unquote(name)},
                 {"object": "mug", "action": "add", "name": name},
                 {"object": "mug", "action": "rename", "name": "handle", "new_name": urllib.parse.unquote(name)},
                 {"object": "mug", "part": urllib.parse.unquote(name), "index": 0, "png": canvas_png(truth["mug_0"][1])}):
        path = "/api/part" if "action" in body else "/api/scribble"
        status, res, _ = c.post(path, body)
        assert 400 <= status < 500 and "error" in res, (body, status, res)
    # URL-encoded in a query string, decoded once by the server.
    status, res, _ = c.request("GET", f"/api/scribble?object=mug&part={name}&index=0")
    assert 400 <= status < 500 and "error" in res
    assert files_under(root.parent) == before and not Path("/tmp/evil").exists()


def _bad_requests(truth):
    good = canvas_png(truth["mug_0"][1])
    ok, jpg = cv2.imencode(".jpg", truth["mug_0"][0])
    wrong_size = canvas_png(np.ones((H + 1, W), bool))
    truncated = good[: len(good) // 2]
    truncated = truncated[: len(truncated) // 4 * 4]
    return [
        ("unknown object", "POST", "/api/scribble", {"object": "cup", "part": "handle", "index": 0, "png": good}, 404),
        ("unknown part", "POST", "/api/scribble", {"object": "mug", "part": "lid", "index": 0, "png": good}, 404),
        ("index out of range", "POST", "/api/scribble", {"object": "mug", "part": "handle", "index": 3, "png": good}, 404),
        ("negative index", "POST", "/api/scribble", {"object": "mug", "part": "handle", "index": -1, "png": good}, 400),
        ("float index", "POST", "/api/scribble", {"object": "mug", "part": "handle", "index": 0.5, "png": good}, 400),
        ("bool index", "POST", "/api/scribble", {"object": "mug", "part": "handle", "index": True, "png": good}, 400),
        ("no data URL", "POST", "/api/scribble", {"object": "mug", "part": "handle", "index": 0, "png": "hello"}, 400),
        ("bad base64", "POST", "/api/scribble", {"object": "mug", "part": "handle", "index": 0, "png": "data:image/png;base64,@@@"}, 400),
        ("JPEG not PNG", "POST", "/api/scribble", {"object": "mug", "part": "handle", "index": 0,
                                                    "png": "data:image/png;base64," + base64.b64encode(jpg.tobytes()).decode()}, 400),
        ("truncated PNG", "POST", "/api/scribble", {"object": "mug", "part": "handle", "index": 0, "png": truncated}, 400),
        ("wrong size", "POST", "/api/scribble", {"object": "mug", "part": "handle", "index": 0, "png": wrong_size}, 400),
        ("missing png", "POST", "/api/scribble", {"object": "mug", "part": "handle", "index": 0}, 400),
        ("bad part action", "POST", "/api/part", {"object": "mug", "action": "explode", "name": "x"}, 400),
        ("bad decision", "POST", "/api/decision", {"object": "mug", "index": 0, "decision": "maybe"}, 400),
        ("decision index out of range", "POST", "/api/decision", {"object": "mug", "index": 6, "decision": "keep"}, 404),
        ("image index text", "GET", "/api/image?object=mug&index=abc", None, 400),
        ("image index missing", "GET", "/api/image?object=mug", None, 400),
        ("image of unknown object", "GET", "/api/image?object=..%2F..%2Fetc&index=0", None, 404),
        ("repeated parameter", "GET", "/api/image?object=mug&index=0&index=1", None, 400),
        ("check source", "GET", "/api/check?object=mug&source=disk&index=0", None, 400),
        ("check part", "GET", "/api/check?object=mug&source=exemplar&index=0&part=lid", None, 404),
        ("scene out of range", "GET", "/api/check?object=mug&source=scene&index=1", None, 404),
        ("negative thumb out of range", "GET", "/api/negative_image?object=mug&index=99", None, 404),
        ("unknown endpoint", "GET", "/api/../../etc/passwd", None, 404),
        ("unknown static", "GET", "/static/../server.py", None, 404),
    ]


def test_bad_requests_get_clear_4xx(env):
    root, ws, truth, store_path, c = env
    before = files_under(root.parent)
    task_before = (root / "photos/mug/task/manifest.json").read_bytes()
    for what, method, path, body, want in _bad_requests(truth):
        status, res, ctype = c.request(method, path, body)
        assert status == want, (what, status, res)
        assert "json" in ctype and isinstance(res["error"], str) and res["error"], what
    # Transport-level mistakes.
    status, res, _ = c.request("POST", "/api/part", raw=b"{not json")
    assert status == 400 and "JSON" in res["error"]
    status, res, _ = c.request("POST", "/api/part", raw=b"[1, 2]")
    assert status == 400 and "object" in res["error"]
    status, res, _ = c.request("POST", "/api/part", raw=b'{"object": "mug"}', headers={"Content-Type": "text/plain"})
    assert status == 415
    status, res, _ = c.request("POST", "/api/scribble", raw=b"{}", headers={"Content-Length": str(MAX_BODY_BYTES + 1)})
    assert status == 413 and str(MAX_BODY_BYTES) in res["error"]
    # A PNG claiming a gigantic size is refused before it is decoded.
    huge = bytearray(cv2.imencode(".png", np.zeros((4, 4), np.uint8))[1].tobytes())
    huge[16:24] = (100_000).to_bytes(4, "big") * 2
    status, res, _ = c.post("/api/scribble", {"object": "mug", "part": "handle", "index": 0,
                                              "png": "data:image/png;base64," + base64.b64encode(bytes(huge)).decode()})
    assert status == 413
    assert files_under(root.parent) == before
    assert (root / "photos/mug/task/manifest.json").read_bytes() == task_before


def test_mined_negatives_and_decisions(env):
    root, ws, truth, store_path, c = env
    status, res, _ = c.get("/api/negatives", object="mug")
    assert status == 200, res
    store = NegativeStore.open(store_path)
    obj = TaskDescription.load(root / "photos/mug/task").objects["mug"]
    photos = [i for i, n in enumerate(obj.image_names) if not n.startswith("store:")]
    ref = mine_negatives(ArraySource(obj.glb[photos], obj.spatial[photos]), store, SEARCH)
    assert [it["index"] for it in res["items"]] == ref.index.tolist()
    np.testing.assert_allclose([it["distance"] for it in res["items"]], ref.distance, atol=1e-9)
    assert res["threshold"] == pytest.approx(ref.threshold)
    mugs = {i for i, s in enumerate(store.sources) if s.startswith("a_mug")}
    assert mugs <= {it["index"] for it in res["items"]}, "the two other mugs must be marked"

    # Thumbnails: the source file's bytes, or a placeholder once it is gone.
    i_mug = min(mugs)
    status, png, _ = c.get("/api/negative_image", object="mug", index=i_mug)
    assert status == 200 and png == (root / "negs" / store.sources[i_mug]).read_bytes()
    gone = store.sources.index("noise_3.png")
    status, png, ctype = c.get("/api/negative_image", object="mug", index=gone)
    assert status == 200 and ctype == "image/png"
    assert cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR) is not None

    # Each decision is in the task on disk at once.
    assert c.post("/api/decision", {"object": "mug", "index": gone, "decision": "remove"})[0] == 200
    status, res, _ = c.post("/api/decision", {"object": "mug", "index": i_mug, "decision": "positive"})
    assert status == 200 and res["positives"] == 4
    obj = load_task(root).objects["mug"]
    assert obj.decisions == {gone: "remove", i_mug: "positive"}
    assert obj.image_names[-1] == f"store:{i_mug}"
    np.testing.assert_allclose(obj.glb[-1], store.global_chunk(i_mug, i_mug + 1)[0], atol=1e-3)
    assert c.post("/api/decision", {"object": "mug", "index": i_mug, "decision": "keep"})[0] == 200
    obj = load_task(root).objects["mug"]
    assert obj.decisions[i_mug] == "keep" and len(obj.image_names) == 3
    # Exemplar indices still count the photos only.
    assert c.get("/api/image", object="mug", index=2)[0] == 200


def test_check_overlay_matches_part_probability(env):
    root, ws, truth, store_path, c = env
    import jax.numpy as jnp

    from vimex_jax.features.registry import make_featurizer

    if "handle" not in load_task(root).objects["mug"].parts:
        c.post("/api/part", {"object": "mug", "action": "add", "name": "handle"})
        c.post("/api/scribble", {"object": "mug", "part": "handle", "index": 0, "png": canvas_png(truth["mug_0"][1])})
    status, png, ctype = c.get("/api/check", object="mug", source="exemplar", index=1, part="handle")
    assert status == 200 and ctype == "image/png", png
    rgba = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED), cv2.COLOR_BGRA2RGBA)
    assert rgba.shape == (H, W, 4)
    rgb, handle, body = truth["mug_1"]
    # Reference: the patch probabilities, read at patch centres mapped back into the image.
    task = load_task(root)
    feat = make_featurizer("classical")
    desc, tr = feat.describe(rgb[None], np.ones((1, H, W), bool))
    part = task.objects["mug"].parts["handle"]
    parts = PartSet(jnp.asarray(part.mean[None]), jnp.asarray([part.c_A], jnp.float32), jnp.ones(1, bool))
    prob = np.asarray(part_probability_2d(desc.spatial[0], parts, jnp.float32(task.c_mean)))[0]
    tr = type(tr)(*(np.asarray(x[0]) for x in tr))
    expect = part_overlay(prob[None], tr, (H, W), feat.patch_size, feat.stride, ["#e6194b"])
    np.testing.assert_array_equal(rgba, expect)
    assert rgba[handle, 3].mean() > rgba[body, 3].mean() + 20, "the handle must light up more than the body"
    assert (rgba[..., :3][rgba[..., 3] > 0] == (0xe6, 0x19, 0x4b)).all()  # the part's palette colour
    status, png, _ = c.get("/api/check", object="mug", source="scene", index=0)
    assert status == 200 and cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED).shape == (H, W, 4)


def test_overlay_reads_patch_probabilities_bilinearly():
    """Patch centres land on pixel centres here (offset 0.5, scale 1, 14-pixel patches)."""
    from vimex_jax.features.preprocess import CropTransform

    prob = np.array([[[0.2, 0.6], [1.0, 0.0]], [[0.0, 0.2], [0.0, 0.5]]], np.float32)  # (N=2, h=2, w=2)
    tr = CropTransform(np.array([0.5, 0.5], np.float32), np.float32(1.0), np.bool_(True))
    mask = np.ones((40, 40), bool)
    mask[7, 21] = False
    out = part_overlay(prob, tr, (40, 40), 14, 14, ["#ff0000", "#0000ff"], mask=mask)
    assert out[7, 7, 3] == round(255 * 0.2) and tuple(out[7, 7, :3]) == (255, 0, 0)
    assert out[21, 21, 3] == round(255 * 0.5) and tuple(out[21, 21, :3]) == (0, 0, 255)
    assert out[7, 21, 3] == 0  # outside the mask
    # Half-way between the centres of patch (0, 0) and (0, 1): the mean of the two.
    assert out[7, 14, 3] == round(255 * (0.2 + 0.6 + 0.0 + 0.2) / 2)
    assert tuple(out[7, 14, :3]) == (round(255 * 0.4 / 0.5), 0, round(255 * 0.1 / 0.5))
    assert (out[28:, :, 3] == 0).all() and (out[:, 28:, 3] == 0).all()  # beyond the 28-pixel crop


@contextlib.contextmanager
def cli_server(*args):
    """`vimex annotate ARGS --port 0` in a subprocess; yields (process, the printed address split
    by urllib, its token) and stops the process afterwards (its stderr is then in ``.stderr_text``)."""
    proc = subprocess.Popen([sys.executable, "-m", "vimex_jax", "annotate", *map(str, args), "--port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "JAX_PLATFORMS": "cpu"}, cwd=Path(__file__).parents[1])
    try:
        line = proc.stdout.readline()
        assert line.startswith("serving on http://127.0.0.1:"), (line, proc.stderr.read() if proc.poll() is not None else "")
        url = urllib.parse.urlsplit(line.split()[2])
        yield proc, url, urllib.parse.parse_qs(url.query)["token"][0]
    finally:
        proc.terminate()
        proc.stderr_text = proc.communicate(timeout=30)[1]


def test_cli_reopens_the_saved_workspace(env):
    """`vimex annotate PHOTOS` in a subprocess: prints its 127.0.0.1 address with the run's token,
    shows the saved parts to that token and to nothing else."""
    root = env[0]
    with cli_server(root / "photos/mug", "--scenes", root / "scenes") as (proc, url, token):
        assert url.path == "/" and len(token) >= 32 and token != env[4].token

        def get_state(headers):
            conn = http.client.HTTPConnection(url.hostname, url.port, timeout=30)
            conn.request("GET", "/api/state", headers=headers)
            res = conn.getresponse()
            return res.status, json.loads(res.read())

        status, state = get_state({TOKEN_HEADER: token})
        assert status == 200 and state["objects"][0]["parts"] and state == env[4].get("/api/state")[1]
        status, refused = get_state({})
        assert status == 403 and set(refused) == {"error"} and "token" in refused["error"]
    assert token not in proc.stderr_text


def test_cli_refuses_bad_paths(tmp_path, capsys):
    from vimex_jax import cli

    assert cli.main(["annotate", str(tmp_path / "nowhere")]) == 2
    assert "neither a task description" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert cli.main(["annotate", str(tmp_path / "empty")]) == 2
    assert "no images" in capsys.readouterr().err
