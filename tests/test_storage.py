"""vimex_jax.storage: atomic directories, self-checksummed manifests, file checks, crash recovery."""

import json
import os

import pytest

from vimex_jax import storage
from vimex_jax.errors import FileFormatError, MismatchError

KIND = storage.ManifestKind(file="m.json", noun="test artefact", format_key="format", format="t",
                            version_key="version", version=2, version_error=MismatchError, missing_hint="; make one")


def publish(target, text, **kw):
    with storage.atomic_directory(target, **kw) as tmp:
        (tmp / "data.txt").write_text(text)
        storage.write_manifest(tmp / "m.json", {"format": "t", "version": 2, "files": storage.files_table(tmp)})
    return target


def test_manifest_round_trip_and_checks(tmp_path):
    d = publish(tmp_path / "a", "hello")
    man = storage.read_manifest(d, KIND)
    assert man["files"]["data.txt"]["size"] == 5 and storage.SELF_HASH_KEY not in man
    raw = json.loads((d / "m.json").read_text())
    (d / "m.json").write_text(json.dumps(dict(raw, note="edited")))
    with pytest.raises(FileFormatError, match="m.json: checksum mismatch"):
        storage.read_manifest(d, KIND)
    # The version is checked before the checksum, with the kind's error class.
    (d / "m.json").write_text(json.dumps(dict(raw, version=3)))
    with pytest.raises(MismatchError, match="test artefact format version 3, this vimex_jax reads version 2"):
        storage.read_manifest(d, KIND)
    (d / "m.json").write_text(json.dumps(dict(raw, format="u")))
    with pytest.raises(FileFormatError, match="format is 'u', expected 't'"):
        storage.read_manifest(d, KIND)
    # Without its checksum (hand-written, or from before checksums) a manifest is read unchecked.
    del raw[storage.SELF_HASH_KEY]
    (d / "m.json").write_text(json.dumps(dict(raw, note="edited")))
    assert storage.read_manifest(d, KIND)["note"] == "edited"
    (d / "m.json").write_text("{broken")
    with pytest.raises(FileFormatError, match="m.json: corrupt metadata"):
        storage.read_manifest(d, KIND)
    with pytest.raises(FileFormatError, match="no such test artefact"):
        storage.read_manifest(tmp_path / "nope", KIND)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileFormatError, match=r"not a test artefact \(m.json is missing\); make one"):
        storage.read_manifest(tmp_path / "empty", KIND)


def test_check_file_names_what_is_wrong(tmp_path):
    d = publish(tmp_path / "a", "hello")
    info = storage.read_manifest(d, KIND)["files"]["data.txt"]
    storage.check_file(d / "data.txt", info["size"], info["sha256"], "artefact")
    (d / "data.txt").write_text("hellO")
    storage.check_file(d / "data.txt", info["size"], None, "artefact")  # sizes alone pass
    with pytest.raises(FileFormatError, match="data.txt: checksum mismatch .*the artefact records"):
        storage.check_file(d / "data.txt", info["size"], info["sha256"], "artefact")
    (d / "data.txt").write_text("hell")
    with pytest.raises(FileFormatError, match="data.txt: 4 bytes, the artefact records 5 .truncated"):
        storage.check_file(d / "data.txt", info["size"], None, "artefact")
    os.remove(d / "data.txt")
    with pytest.raises(FileFormatError, match="data.txt: missing from the artefact"):
        storage.check_files(d, {"data.txt": (5, None)}, "artefact")


@pytest.mark.parametrize("stage", ["payload", "staged", "aside"])
def test_a_failed_replace_leaves_the_old_directory(tmp_path, fail_at, stage):
    d = publish(tmp_path / "a", "old")
    fail_at(stage, OSError("disk full"))
    with pytest.raises(OSError, match="disk full"):
        publish(d, "new")
    assert (d / "data.txt").read_text() == "old" and os.listdir(tmp_path) == ["a"]


def test_replace_and_exclusive_create(tmp_path):
    d = publish(tmp_path / "a", "old")
    publish(d, "new")
    assert (d / "data.txt").read_text() == "new" and os.listdir(tmp_path) == ["a"]
    with pytest.raises(FileExistsError, match="another process"):
        publish(d, "other", replace=False)
    assert (d / "data.txt").read_text() == "new" and os.listdir(tmp_path) == ["a"]


SCRIPT = """
import sys
from pathlib import Path
from vimex_jax import storage
with storage.atomic_directory(Path(sys.argv[1])) as tmp:
    (tmp / "data.txt").write_text("new")
    storage.write_manifest(tmp / "m.json", {"format": "t", "version": 2})
"""


@pytest.mark.parametrize("stage", ["payload", "staged", "aside"])
def test_a_crash_at_any_stage_leaves_the_old_directory_readable(tmp_path, crash_at, stage):
    d = publish(tmp_path / "a", "old")
    proc = crash_at(SCRIPT, stage, d)
    assert proc.returncode == crash_at.exit_code, proc.stderr
    assert (d.exists()) == (stage != "aside")  # between the renames only the aside copy is left
    storage.recover(d, "m.json")
    assert (d / "data.txt").read_text() == "old"
    storage.read_manifest(d, KIND)
    publish(d, "newer")  # the next write removes what the crash left
    assert os.listdir(tmp_path) == ["a"]
