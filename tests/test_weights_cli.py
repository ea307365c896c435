"""`vimex weights`: resumable downloads from a local HTTP server, conversion, listing."""

from __future__ import annotations

import hashlib
import http.server
import json
import threading

import numpy as np
import pytest
from test_checkpoint import hub_state_dict, leaves_equal, save_pth

from vimex_jax.backbone import checkpoint, convert, download
from vimex_jax.cli import main
from vimex_jax.errors import FileFormatError, InputError


class Server:
    """Serves ``files`` on 127.0.0.1 with HTTP Range support; ``cut_after`` bytes per response
    (when set) are sent before the connection is dropped, as a flaky network would."""

    def __init__(self, files: dict[str, bytes]):
        self.files, self.cut_after, self.ranges, self.ignore_range = files, None, [], False
        outer = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_GET(self):
                data = outer.files.get(self.path)
                if data is None:
                    self.send_error(404)
                    return
                start, status = 0, 200
                rng = self.headers.get("Range")
                outer.ranges.append(rng)
                if rng and not outer.ignore_range:
                    start = int(rng.removeprefix("bytes=").split("-")[0])
                    if start >= len(data):
                        self.send_response(416)
                        self.send_header("Content-Range", f"bytes */{len(data)}")
                        self.end_headers()
                        return
                    status = 206
                body = data[start:]
                self.send_response(status)
                self.send_header("Content-Length", str(len(body)))
                if status == 206:
                    self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
                self.end_headers()
                if outer.cut_after is not None:
                    self.wfile.write(body[: outer.cut_after])
                    self.wfile.flush()
                    self.close_connection = True
                    return
                self.wfile.write(body)

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def server():
    payload = np.random.default_rng(0).integers(0, 256, 300_000, dtype=np.uint8).tobytes()
    s = Server({"/dinov2/file.pth": payload})
    yield s, payload
    s.close()


def test_interrupted_download_resumes_to_the_same_file(server, tmp_path):
    s, payload = server
    dest = tmp_path / "file.pth"
    s.cut_after = 100_000
    with pytest.raises(download.DownloadError, match="rerun to resume"):
        download.download(s.url + "/dinov2/file.pth", dest, progress=False, chunk_bytes=8192)
    part = tmp_path / "file.pth.part"
    assert not dest.exists() and part.stat().st_size == 100_000
    with pytest.raises(download.DownloadError):
        download.download(s.url + "/dinov2/file.pth", dest, progress=False, chunk_bytes=8192)
    assert part.stat().st_size == 200_000
    s.cut_after = None
    sha = hashlib.sha256(payload).hexdigest()
    out = download.download(s.url + "/dinov2/file.pth", dest, size=len(payload), sha256=sha, progress=False)
    assert out == dest and dest.read_bytes() == payload and not part.exists()
    assert s.ranges == [None, "bytes=100000-", "bytes=200000-"]


def test_server_without_range_support_restarts_cleanly(server, tmp_path):
    s, payload = server
    dest = tmp_path / "file.pth"
    (tmp_path / "file.pth.part").write_bytes(payload[:1000][::-1])  # stale junk
    s.ignore_range = True
    download.download(s.url + "/dinov2/file.pth", dest, progress=False)
    assert dest.read_bytes() == payload


def test_complete_part_and_checksum_mismatch(server, tmp_path):
    s, payload = server
    dest = tmp_path / "file.pth"
    (tmp_path / "file.pth.part").write_bytes(payload)  # died just before the rename
    download.download(s.url + "/dinov2/file.pth", dest, progress=False)
    assert dest.read_bytes() == payload
    other = tmp_path / "other.pth"
    with pytest.raises(FileFormatError, match="sha256.*deleted"):
        download.download(s.url + "/dinov2/file.pth", other, sha256="0" * 64, progress=False)
    assert not other.exists() and not (tmp_path / "other.pth.part").exists()
    with pytest.raises(download.DownloadError, match="404"):
        download.download(s.url + "/nope.pth", tmp_path / "x.pth", progress=False)


def test_manifest_lists_the_eight_official_urls():
    m = download.load_manifest()
    assert sorted(m) == sorted(f"dinov2_vit{a}14{r}" for a in "sblg" for r in ("", "_reg"))
    assert m["dinov2_vitb14"]["url"] == "https://dl.fbaipublicfiles.com/dinov2/dinov2_vitb14/dinov2_vitb14_pretrain.pth"
    assert m["dinov2_vitb14_reg"]["url"] == (
        "https://dl.fbaipublicfiles.com/dinov2/dinov2_vitb14/dinov2_vitb14_reg4_pretrain.pth"
    )
    with pytest.raises(InputError, match="known: dinov2_vitb14"):
        download.manifest_entry("dinov3_huge", m)


def test_manifest_fallback_equals_the_file(tmp_path, monkeypatch):
    # An installed wheel has no weights/ folder; the built-in URLs must be the manifest's.
    from_file = download.load_manifest()
    monkeypatch.setattr(download, "MANIFEST_PATH", tmp_path / "absent.json")
    built_in = download.load_manifest()
    assert {k: v["url"] for k, v in built_in.items()} == {k: v["url"] for k, v in from_file.items()}


def test_convert_command_round_trips_a_torch_file(tmp_path, capsys):
    sd = hub_state_dict(seed=3)
    src = save_pth(sd, tmp_path / "tiny_pretrain.pth")
    assert main(["weights", "convert", str(src), "--out", str(tmp_path / "w")]) == 0
    assert "converted tiny_pretrain.pth" in capsys.readouterr().out
    cfg, params, meta = checkpoint.load_params(tmp_path / "w")
    cfg_ref, params_ref = convert.load(src)
    assert cfg == cfg_ref and leaves_equal(params, params_ref)
    np.testing.assert_array_equal(np.asarray(params["pos_embed"].value), sd["pos_embed"])
    assert meta["source"]["sha256"] == hashlib.sha256(src.read_bytes()).hexdigest()
    assert main(["weights", "show", str(tmp_path / "w")]) == 0
    assert json.loads(capsys.readouterr().out)["variant"] == cfg.variant


def test_download_command_resumes_then_converts(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("VIMEX_CACHE", str(tmp_path / "cache"))
    src = save_pth(hub_state_dict(seed=4), tmp_path / "tiny_pretrain.pth")
    data = src.read_bytes()
    s = Server({"/tiny_pretrain.pth": data})
    try:
        s.cut_after = len(data) // 3
        args = ["weights", "download", "tiny", "--url", s.url + "/tiny_pretrain.pth", "--quiet"]
        assert main(args) == 2
        assert "rerun to resume" in capsys.readouterr().err
        s.cut_after = None
        assert main(args + ["--out", str(tmp_path / "w")]) == 0
    finally:
        s.close()
    raw = tmp_path / "cache" / "weights" / "raw" / "tiny_pretrain.pth"
    assert raw.read_bytes() == data
    _, params, _ = checkpoint.load_params(tmp_path / "w")
    assert leaves_equal(params, convert.load(src)[1])


def test_list_and_unknown_names(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("VIMEX_CACHE", str(tmp_path))
    assert main(["weights", "list"]) == 0
    out = capsys.readouterr().out
    assert str(tmp_path / "weights") in out and out.count("https://dl.fbaipublicfiles.com/dinov2/") == 8
    assert main(["weights", "download", "dinov3_huge"]) == 2
    assert "unknown weights 'dinov3_huge'" in capsys.readouterr().err
    assert main(["weights", "convert", str(tmp_path / "missing.pth"), "--out", str(tmp_path / "w")]) == 2
    assert "missing.pth" in capsys.readouterr().err
