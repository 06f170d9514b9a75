"""Submap batching: boundaries with and without overlap, flush rules, state round trip."""

from __future__ import annotations

import json

import pytest

from scarf_service.engine.batching import SubmapBatcher
from scarf_service.engine.config import MapConfig
from scarf_service.errors import ConfigError, InvalidInputError


def _feed(b: SubmapBatcher, ids: list[str]) -> list[list[str]]:
    return [batch for k in ids if (batch := b.add(k)) is not None]


def test_overlap_one_shares_the_last_frame() -> None:
    b = SubmapBatcher(6, 1)
    ids = [f"k{i}" for i in range(16)]
    batches = _feed(b, ids)
    assert batches == [ids[0:6], ids[5:11], ids[10:16]]
    assert b.pending == ["k15"] and b.carried == 1 and b.n_new == 0


def test_overlap_zero_has_disjoint_batches() -> None:
    b = SubmapBatcher(3, 0)
    batches = _feed(b, [str(i) for i in range(8)])
    assert batches == [["0", "1", "2"], ["3", "4", "5"]]
    assert b.pending == ["6", "7"] and b.carried == 0


def test_overlap_two() -> None:
    b = SubmapBatcher(4, 2)
    batches = _feed(b, [str(i) for i in range(8)])
    assert batches == [["0", "1", "2", "3"], ["2", "3", "4", "5"], ["4", "5", "6", "7"]]


def test_flush_rules() -> None:
    b = SubmapBatcher(6, 1)
    assert b.flush() is None  # nothing pending
    b.add("a")
    assert b.flush() is None and b.pending == ["a"]  # one frame, no previous submap
    b.add("b")
    assert b.flush() == ["a", "b"]
    assert b.pending == ["b"]  # the overlap frame stays for the next submap
    assert b.flush() is None  # only the carried frame: nothing new
    b.add("c")
    assert b.flush() == ["b", "c"]  # one new frame attached through the overlap

    z = SubmapBatcher(6, 0)
    z.add("a")
    _feed(z, ["b", "c", "d", "e", "f"])
    assert z.pending == []
    z.add("g")
    assert z.flush() is None  # no overlap: a single new frame cannot form a submap
    z.add("h")
    assert z.flush() == ["g", "h"] and z.pending == []


def test_batching_continues_after_flush() -> None:
    b = SubmapBatcher(3, 1)
    assert _feed(b, ["0", "1", "2", "3"]) == [["0", "1", "2"]]
    assert b.flush() == ["2", "3"]
    assert _feed(b, ["4", "5"]) == [["3", "4", "5"]]
    assert b.n_batches == 3


def test_invalid_arguments() -> None:
    with pytest.raises(ConfigError):
        SubmapBatcher(1, 0)
    with pytest.raises(ConfigError):
        SubmapBatcher(4, 4)
    b = SubmapBatcher(4, 1)
    b.add("x")
    with pytest.raises(InvalidInputError):
        b.add("x")
    with pytest.raises(InvalidInputError):
        b.add("")


def test_from_config() -> None:
    b = SubmapBatcher.from_config(MapConfig(batch_size=11, overlap=2))
    assert (b.batch_size, b.overlap) == (11, 2)


def test_state_round_trip() -> None:
    ids = [f"k{i}" for i in range(20)]
    ref = SubmapBatcher(5, 1)
    b = SubmapBatcher(5, 1)
    ref_batches = _feed(ref, ids)
    got = _feed(b, ids[:7])
    b = SubmapBatcher.from_state(json.loads(json.dumps(b.state_dict())))
    got += _feed(b, ids[7:])
    assert got == ref_batches
    assert b.state_dict() == ref.state_dict()
    assert b.flush() == ref.flush()


def test_from_state_rejects_inconsistent_state() -> None:
    with pytest.raises(InvalidInputError):
        SubmapBatcher.from_state({"batch_size": 3, "overlap": 1, "pending": ["a", "b", "c"], "carried": 0})
    with pytest.raises(InvalidInputError):
        SubmapBatcher.from_state({"batch_size": 3, "overlap": 1, "pending": ["a"], "carried": 2})
    with pytest.raises(InvalidInputError):
        SubmapBatcher.from_state({"batch_size": 3})
