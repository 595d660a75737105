"""The package's one JSON helper (sttcbf_gym.jsonio)."""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from sttcbf_gym import jsonio


@dataclass
class _Rec:
    name: str
    value: float
    where: Path
    tags: list[int] = field(default_factory=list)


def test_numpy_values_become_python_values() -> None:
    got = jsonio.to_jsonable(
        {
            1: np.float32(0.5),
            "i": np.int64(7),
            "b": np.bool_(True),
            "a": np.arange(4, dtype=np.int32).reshape(2, 2),
            "t": (np.float64(1.25), "x", None),
        }
    )
    assert got == {"1": 0.5, "i": 7, "b": True, "a": [[0, 1], [2, 3]], "t": [1.25, "x", None]}
    assert type(got["i"]) is int and type(got["b"]) is bool and type(got["1"]) is float
    assert all(type(v) is int for row in got["a"] for v in row)


def test_paths_and_dataclasses() -> None:
    got = jsonio.to_jsonable(_Rec("r", np.float64(math.inf), Path("a/b"), [np.int8(3)]))
    assert got == {"name": "r", "value": None, "where": "a/b", "tags": [3]}


@pytest.mark.parametrize("x", [math.nan, math.inf, -math.inf, np.float32(np.inf)])
def test_nonfinite_null_policy_gives_strict_json(x: float) -> None:
    text = jsonio.dumps({"x": x, "arr": np.array([1.0, x])})
    assert json.loads(text) == {"x": None, "arr": [1.0, None]}
    assert "Infinity" not in text and "NaN" not in text


def test_nonfinite_keep_policy_round_trips() -> None:
    obj = {"x": math.inf, "y": [-math.inf, 0.1 + 0.2], "z": np.float64(1e-300)}
    back = json.loads(jsonio.dumps(obj, nonfinite="keep"))
    assert back["x"] == math.inf and back["y"][0] == -math.inf
    assert back["y"][1] == 0.1 + 0.2 and back["z"] == 1e-300


def test_bad_policy_is_named() -> None:
    with pytest.raises(ValueError, match=r"nonfinite must be one of \('null', 'keep'\)"):
        jsonio.to_jsonable(1.0, nonfinite="drop")  # type: ignore[arg-type]


def test_unknown_objects_fail_loudly_unless_a_default_is_given() -> None:
    class Thing:
        def __str__(self) -> str:
            return "thing"

    with pytest.raises(TypeError, match="Thing"):
        jsonio.dumps({"t": Thing()})
    assert json.loads(jsonio.dumps({"t": Thing()}, default=str)) == {"t": "thing"}


def test_write_json_is_atomic(tmp_path: Path) -> None:
    p = tmp_path / "sub" / "out.json"
    jsonio.write_json(p, {"a": np.float64(2.0)}, indent=2)
    assert json.loads(p.read_text()) == {"a": 2.0}
    old = p.read_text()

    class Bad:
        pass

    with pytest.raises(TypeError):
        jsonio.write_json(p, {"a": Bad()})
    assert p.read_text() == old  # a failed write leaves the old file
    assert sorted(x.name for x in p.parent.iterdir()) == ["out.json"]  # and no temp file
    mode = p.stat().st_mode & 0o777
    assert mode == 0o666 & ~jsonio.current_umask()


def test_write_bytes_atomic_replaces(tmp_path: Path) -> None:
    p = tmp_path / "m.bin"
    jsonio.write_bytes_atomic(p, b"one")
    jsonio.write_bytes_atomic(p, b"two")
    assert p.read_bytes() == b"two"
    assert os.listdir(tmp_path) == ["m.bin"]


def test_canonical_json_ignores_key_order() -> None:
    assert jsonio.canonical_json({"b": 1, "a": [1, 2]}) == '{"a":[1,2],"b":1}'
    assert jsonio.canonical_json({"a": [1, 2], "b": 1}) == jsonio.canonical_json(
        {"b": 1, "a": [1, 2]}
    )
