import json

import numpy as np
import pytest

from sn.data.cache import CacheError, content_key, read_store, store_key, write_store


def _arrays():
    return {"frames": np.arange(24, dtype=np.float32).reshape(2, 4, 3), "faces": np.array([[0, 1, 2]], np.int32)}


def test_round_trip_keeps_arrays_and_meta(tmp_path):
    write_store(tmp_path / "s", _arrays(), {"format_version": 3, "split": "train"})
    arrays, meta = read_store(tmp_path / "s", format_version=3)
    for name, array in _arrays().items():
        np.testing.assert_array_equal(arrays[name], array)
        assert arrays[name].dtype == array.dtype
    assert meta["split"] == "train"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "temporary directory left behind"


def test_key_depends_on_config_arrays_and_version():
    base = content_key(1, {"rings": 15}, np.zeros(3))
    assert base == content_key(1, {"rings": 15}, np.zeros(3))
    assert base != content_key(2, {"rings": 15}, np.zeros(3))
    assert base != content_key(1, {"rings": 14}, np.zeros(3))
    assert base != content_key(1, {"rings": 15}, np.ones(3))
    assert base != content_key(1, {"rings": 15}, np.zeros(3, dtype=np.float32))


def test_corrupted_array_is_detected(tmp_path):
    write_store(tmp_path / "s", _arrays(), {"format_version": 1})
    path = tmp_path / "s" / "frames.npy"
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CacheError, match="checksum.*delete"):
        read_store(tmp_path / "s", format_version=1)


def test_truncated_array_is_detected(tmp_path):
    write_store(tmp_path / "s", _arrays(), {"format_version": 1})
    path = tmp_path / "s" / "frames.npy"
    path.write_bytes(path.read_bytes()[:-8])
    with pytest.raises(CacheError, match="frames"):
        read_store(tmp_path / "s", format_version=1, verify_hashes=False)


def test_version_mismatch_and_missing_manifest_are_refused(tmp_path):
    write_store(tmp_path / "s", _arrays(), {"format_version": 1})
    with pytest.raises(CacheError, match="format version 1"):
        read_store(tmp_path / "s", format_version=2)
    (tmp_path / "s" / "manifest.json").unlink()
    with pytest.raises(CacheError, match="manifest"):
        read_store(tmp_path / "s", format_version=1)


def test_existing_store_is_not_overwritten(tmp_path):
    write_store(tmp_path / "s", _arrays(), {"format_version": 1, "writer": "first"})
    write_store(tmp_path / "s", _arrays(), {"format_version": 1, "writer": "second"})
    assert json.loads((tmp_path / "s" / "manifest.json").read_text())["writer"] == "first"


def _as_written_before_crc32(path):
    """Rewrite a store's manifest as stores written before CRC-32s were: sha256 per array."""
    import hashlib

    manifest = json.loads((path / "manifest.json").read_text())
    for name, entry in manifest["arrays"].items():
        del entry["crc32"]
        entry["sha256"] = hashlib.sha256((path / f"{name}.npy").read_bytes()).hexdigest()
    (path / "manifest.json").write_text(json.dumps(manifest))
    return manifest


def test_stores_record_crc32_and_older_sha256_stores_are_verified_then_upgraded(tmp_path):
    import zlib

    write_store(tmp_path / "s", _arrays(), {"format_version": 1})
    manifest = json.loads((tmp_path / "s" / "manifest.json").read_text())
    crc = zlib.crc32((tmp_path / "s" / "frames.npy").read_bytes())
    assert manifest["arrays"]["frames"]["crc32"] == f"{crc:08x}" and "sha256" not in manifest["arrays"]["frames"]

    old = _as_written_before_crc32(tmp_path / "s")
    key = store_key(old)
    arrays, meta = read_store(tmp_path / "s", format_version=1)
    np.testing.assert_array_equal(arrays["frames"], _arrays()["frames"])
    upgraded = json.loads((tmp_path / "s" / "manifest.json").read_text())
    assert upgraded["arrays"]["frames"]["crc32"] == f"{crc:08x}"
    assert upgraded["arrays"]["frames"]["sha256"] == old["arrays"]["frames"]["sha256"]
    assert store_key(upgraded) == key == store_key(meta)
    assert not [p for p in (tmp_path / "s").iterdir() if p.name.startswith(".")]

    # An old store whose array was damaged is refused, and its manifest is left as it was.
    write_store(tmp_path / "t", _arrays(), {"format_version": 1})
    _as_written_before_crc32(tmp_path / "t")
    before = (tmp_path / "t" / "manifest.json").read_text()
    path = tmp_path / "t" / "frames.npy"
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CacheError, match="checksum"):
        read_store(tmp_path / "t", format_version=1)
    assert (tmp_path / "t" / "manifest.json").read_text() == before


def test_the_store_key_follows_the_content():
    meta = {"format_version": 1, "arrays": {"a": {"shape": [2], "dtype": "<f4", "crc32": "0000abcd"}}}
    other = {"format_version": 1, "arrays": {"a": {"shape": [2], "dtype": "<f4", "crc32": "0000abce"}}}
    assert store_key(meta) != store_key(other) != store_key({**meta, "format_version": 2})
