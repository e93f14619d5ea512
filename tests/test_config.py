"""Config merging: unknown keys refused, types kept, --set parsing."""

import pytest

from softsense.config import flatten, merge_overrides, parse_sets
from softsense.errors import ConfigError

DEFAULTS = {"a": {"b": 1.0, "c": [1, 2], "name": "x", "flag": False}, "d": 3}


def test_merge_applies_nested_values_without_touching_defaults():
    out = merge_overrides(DEFAULTS, {"a": {"b": 2}, "d": 4.5})
    assert out["a"]["b"] == 2 and out["d"] == 4.5 and out["a"]["c"] == [1, 2]
    assert DEFAULTS["a"]["b"] == 1.0


@pytest.mark.parametrize("over, msg", [
    ({"a": {"bb": 1}}, "unknown key 'a.bb'"),
    ({"zz": 1}, "unknown key 'zz'"),
    ({"a": 1}, "is a table"),
    ({"a": {"b": "soft"}}, "expects a number"),
    ({"a": {"flag": 1}}, "expects bool"),
    ({"a": {"c": 3}}, "expects a list"),
])
def test_bad_overrides_are_refused(over, msg):
    with pytest.raises(ConfigError, match=msg):
        merge_overrides(DEFAULTS, over)


def test_unknown_key_suggests_close_match():
    with pytest.raises(ConfigError, match="did you mean a.b"):
        merge_overrides(DEFAULTS, {"a": {"bx": 1}})


def test_parse_sets_types_and_nesting():
    tree = parse_sets(["a.b=2.5", "a.c=[3, 4]", "a.name=bellows", "a.flag=true", "d=7"])
    assert tree == {"a": {"b": 2.5, "c": [3, 4], "name": "bellows", "flag": True}, "d": 7}
    assert flatten(tree)["a.c"] == [3, 4]
    with pytest.raises(ConfigError):
        parse_sets(["novalue"])
