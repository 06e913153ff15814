"""Results files: a re-measured record replaces its old one by key, the others stay."""

from __future__ import annotations

import json

import pytest

from dmfd_jax.provenance import merge_record


def test_merge_record_replaces_by_key_and_keeps_the_rest(tmp_path):
    path = tmp_path / "sub" / "results.json"
    merge_record(path, {"env": "b", "algo": "dmfd", "mean": 0.1}, ("env", "algo"))
    merge_record(path, {"env": "a", "algo": "dmfd", "mean": 0.2}, ("env", "algo"))
    rows = merge_record(path, {"env": "b", "algo": "dmfd", "mean": 0.3}, ("env", "algo"))
    assert rows == json.loads(path.read_text())
    assert [(r["env"], r["mean"]) for r in rows] == [("a", 0.2), ("b", 0.3)]
    rows = merge_record(path, {"env": "0", "algo": "awac", "mean": 0.4}, ("env", "algo"), sort=True)
    assert [r["env"] for r in rows] == ["0", "a", "b"]


def test_merge_record_refuses_a_file_that_is_not_a_list(tmp_path):
    path = tmp_path / "results.json"
    path.write_text('{"env": "a"}')
    with pytest.raises(ValueError, match="JSON list"):
        merge_record(path, {"env": "a"}, ("env",))
    assert path.read_text() == '{"env": "a"}'
