"""JSON documents: the fast rendering of long integer arrays is json.dumps's own text."""

from __future__ import annotations

import json

import numpy as np

from autoragdoll.pipeline.export import documents


def _reference(doc: object) -> bytes:
    """What dumps wrote before long arrays were rendered on their own."""
    return (json.dumps(documents._plain(doc), indent=2, allow_nan=False) + "\n").encode()


def test_long_arrays_render_as_json_dumps_does() -> None:
    rng = np.random.default_rng(0)
    docs = [
        {"vertex_segments": rng.integers(-1, 40, 5000), "root": "pelvis", "x": 1.23456789},
        [np.arange(documents.LONG_LIST), np.arange(documents.LONG_LIST - 1), []],
        {"a": {"b": [1, {"c": np.arange(300, dtype=np.int32)}]}, "mask": rng.random(400) > 0.5},
        {"empty": np.zeros(0, np.int64), "bytes": np.arange(300, dtype=np.uint8)},
        np.arange(1000),
        {"labels": rng.integers(0, 40, 5000), "u16": rng.integers(0, 300, 700).astype(np.uint16)},
    ]
    for doc in docs:
        assert documents.dumps(doc) == _reference(doc)


def test_a_string_holding_the_placeholder_is_left_alone() -> None:
    doc = {"name": documents._MARK + "0", "labels": np.arange(500)}
    assert documents.dumps(doc) == _reference(doc)
    assert json.loads(documents.dumps(doc))["name"] == documents._MARK + "0"
