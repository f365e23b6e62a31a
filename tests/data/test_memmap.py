import hashlib
import json
import os
import re
import time

import pytest
import torch
from tensordict import TensorDict

from aed_rl.data import memmap
from aed_rl.data.memmap import check_memmap, content_hashes, open_memmap


@pytest.fixture()
def saved(tmp_path):
    td = TensorDict({"x": torch.arange(24, dtype=torch.float32).view(6, 4), "n": {"ids": torch.arange(6)}}, [6])
    td.memmap(tmp_path / "td")
    return tmp_path / "td", td


def test_open_memmap_round_trips_and_keeps_the_leading_rows(saved):
    path, td = saved
    loaded = open_memmap(path)
    assert loaded.batch_size == (6,) and torch.equal(loaded["x"], td["x"])
    assert torch.equal(loaded["n", "ids"], td["n", "ids"])
    first = open_memmap(path, rows=4)
    assert first.batch_size == (4,) and torch.equal(first["x"], td["x"][:4])
    with pytest.raises(ValueError, match=r"td/meta.json: holds a batch of \[6\], expected at least 7 rows"):
        open_memmap(path, rows=7)


def test_an_overlong_file_and_a_missing_one_are_refused(saved):
    path, _ = saved
    with open(path / "x.memmap", "ab") as f:
        f.write(b"\0" * 4)
    with pytest.raises(ValueError, match=rf"^{re.escape(str(path / 'x.memmap'))}: 100 bytes, expected 96 "):
        check_memmap(path)
    os.remove(path / "x.memmap")
    with pytest.raises(ValueError, match=r"x.memmap: missing"):
        check_memmap(path)


@pytest.mark.parametrize("entry", [{"../../escape": {"type": "TensorDict"}},
                                   {"x": {"device": "cpu", "shape": [6, 4], "dtype": "os.system", "is_nested": False}},
                                   {"x": {"device": "cpu", "shape": [6, -4], "dtype": "torch.float32"}},
                                   {"x": {"device": "cpu", "shape": [5, 4], "dtype": "torch.float32"}},
                                   {"x": {"type": "NonTensorData"}}])
def test_a_meta_json_with_other_than_plain_tensors_is_refused(saved, entry):
    path, _ = saved
    meta = json.loads((path / "meta.json").read_text())
    (path / "meta.json").write_text(json.dumps({**meta, **entry}))
    with pytest.raises(ValueError, match=rf"^{re.escape(str(path / 'meta.json'))}: entry "):
        open_memmap(path)


def test_only_the_leading_rows_are_hashed(saved):
    path, _ = saved
    raw = (path / "x.memmap").read_bytes()
    hashes = content_hashes(path, rows=2)
    assert hashes == {"x.memmap": hashlib.sha256(raw[:32]).hexdigest(),
                      "n/ids.memmap": hashlib.sha256((path / "n" / "ids.memmap").read_bytes()[:16]).hexdigest()}
    with open(path / "x.memmap", "r+b") as f:
        f.seek(40)  # row 2: not hashed
        f.write(b"\1")
    assert content_hashes(path, rows=2) == hashes
    assert content_hashes(path, rows=3) != content_hashes(path, rows=2)


def test_a_remembered_hash_is_reused_until_the_file_changes(saved, monkeypatch):
    path, _ = saved
    hour_ago = time.time_ns() - 3600 * 10**9
    for file in (path / "x.memmap", path / "n" / "ids.memmap"):
        os.utime(file, ns=(hour_ago, hour_ago))
    hashed = []
    real = memmap._sha256_prefix
    monkeypatch.setattr(memmap, "_sha256_prefix", lambda file, n: hashed.append(file.name) or real(file, n))
    memo = path.parent / "cache" / "hashes.json"
    first = content_hashes(path, rows=6, memo=memo)
    assert sorted(hashed) == ["ids.memmap", "x.memmap"] and memo.is_file()
    assert content_hashes(path, rows=6, memo=memo) == first and len(hashed) == 2  # nothing read again
    with open(path / "x.memmap", "r+b") as f:
        f.write(b"\7")
    changed = content_hashes(path, rows=6, memo=memo)
    assert hashed[2:] == ["x.memmap"] and changed["x.memmap"] != first["x.memmap"]
    assert changed["x.memmap"] == hashlib.sha256((path / "x.memmap").read_bytes()).hexdigest()
    assert content_hashes(path, rows=6, memo=memo) == changed and hashed[3:] == ["x.memmap"]  # too fresh to remember
    memo.write_text("{broken")  # a damaged sidecar only costs time
    assert content_hashes(path, rows=6, memo=memo) == changed


def test_a_non_finite_value_is_refused_naming_the_row(tmp_path):
    x = torch.zeros(5, 2, 3)
    x[3, 1, 2] = float("-inf")
    TensorDict({"x": x}, [5]).memmap(tmp_path / "td")
    with pytest.raises(ValueError, match=r"td/x.memmap: row 3 holds NaN or infinity"):
        open_memmap(tmp_path / "td")
    assert open_memmap(tmp_path / "td", rows=3)["x"].abs().sum() == 0  # rows past those kept are not read
