"""The one cache-validity rule: a record holds the content hash of the identity it was made from."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rbencore_nav.core.provenance import check_cache, config_hash, dict_diff, file_digest, identity_record


def test_a_record_is_valid_only_for_the_identity_whose_hash_it_holds(tmp_path: Path) -> None:
    identity = {"stage": "refine", "recipe": {"refine": {"k": 8}, "seed": 0}, "sampler": 1}
    record = tmp_path / "stage.json"
    absent = check_cache(record, identity)
    assert (absent.valid, absent.stale, absent.record) == (False, False, None)
    record.write_text(json.dumps({"n": 3, **identity_record(identity)}))
    same = check_cache(record, {"sampler": 1, "recipe": {"seed": 0, "refine": {"k": 8}}, "stage": "refine"})
    assert same.valid and not same.stale and same.record["n"] == 3  # key order does not matter
    other = check_cache(record, {**identity, "sampler": 2, "recipe": {"refine": {"k": 16}, "seed": 0}})
    assert other.stale and not other.valid
    assert other.changes() == ["recipe.refine.k", "sampler"]


def test_the_hash_decides_not_the_recorded_identity(tmp_path: Path) -> None:
    identity = {"k": 8}
    record = tmp_path / "eval.json"
    record.write_text(json.dumps({"config": identity, "config_hash": "0" * 16}))  # a hash of something else
    assert check_cache(record, identity).stale
    record.write_text(json.dumps({"config": {"k": 1}, "config_hash": config_hash(identity)}))
    assert check_cache(record, identity).valid


def test_a_record_that_is_not_a_json_object_is_named(tmp_path: Path) -> None:
    bad = tmp_path / "cache.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match=r"cache\.json: not a JSON record"):
        check_cache(bad, {})
    bad.write_text("[1, 2]")
    with pytest.raises(ValueError, match=r"cache\.json: expected a JSON object, got list"):
        check_cache(bad, {})


def test_dict_diff_and_file_digest(tmp_path: Path) -> None:
    assert dict_diff({"a": {"b": 1, "c": 2}}, {"a": {"b": 1, "c": 3}, "d": 0}) == ["a.c", "d"]
    assert dict_diff(1, 1) == [] and dict_diff(1, 2) == ["<root>"]
    f = tmp_path / "x.txt"
    f.write_bytes(b"abc")
    # SHA-256 of "abc", first 16 hex digits
    assert file_digest(f) == "ba7816bf8f01cfea"
