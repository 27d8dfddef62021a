"""pac.core.checks: the field checks behind scenario files, launch manifests and chaos
configs, and the one id rule.

Reference: the rules as the module states them (an id is 1-32 of [A-Za-z0-9_-], starting with
a letter or digit) and the message form ``'path' = value: rule``."""

from __future__ import annotations

import pytest

from pac.core import checks
from pac.core.checks import FieldError


def test_numbers_and_their_bounds() -> None:
    assert checks.number(3, "a.b") == 3.0 and isinstance(checks.number(3, "a.b"), float)
    assert checks.number(0.0, "x", ge=0.0, lt=1.0) == 0.0
    for bad in (True, "1", float("nan"), float("inf"), None):
        with pytest.raises(FieldError, match=r"^'a\.b' = .*: must be a finite number$"):
            checks.number(bad, "a.b")
    with pytest.raises(FieldError, match=r"^'p' = 1\.0: must be a finite number >= 0 and < 1$"):
        checks.number(1.0, "p", ge=0.0, lt=1.0)
    with pytest.raises(FieldError, match=r"^'plant\.u_max' = -2\.0: must be a finite number > 0$"):
        checks.positive(-2.0, "plant.u_max")


def test_integers_choices_strings_and_booleans() -> None:
    assert checks.integer(8, "n", ge=0, le=8) == 8
    for bad in (9, -1, 1.0, True):
        with pytest.raises(FieldError, match=r"must be an integer >= 0 and <= 8$"):
            checks.integer(bad, "n", ge=0, le=8)
    assert checks.choice("lockstep", "mode", ("realtime", "lockstep")) == "lockstep"
    with pytest.raises(FieldError, match=r"^'k' = True: must be one of 1, 2$"):
        checks.choice(True, "k", (1, 2))  # True == 1, but not the option
    with pytest.raises(FieldError, match=r"must be a non-empty string"):
        checks.string("", "name")
    with pytest.raises(FieldError, match=r"^'plant' = 'yes': must be true or false$"):
        checks.boolean("yes", "plant")


def test_tables_name_unknown_and_missing_keys() -> None:
    t = checks.table({"T": 1.0}, "plant", {"T", "C"})
    assert checks.required(t, "T", "plant") == 1.0
    with pytest.raises(FieldError, match=r"^missing field 'plant\.C'$") as exc:
        checks.required(t, "C", "plant")
    assert exc.value.path == "plant.C"
    with pytest.raises(FieldError, match=r"^unknown key 'plant\.X' \(allowed: C, T\)$"):
        checks.table({"X": 1}, "plant", {"T", "C"})
    with pytest.raises(FieldError, match=r"^unknown key 'X' "):
        checks.table({"X": 1}, "", {"T"})
    with pytest.raises(FieldError, match=r"^'plant' = 3: must be a table$"):
        checks.table(3, "plant", {"T"})


@pytest.mark.parametrize("good", ["j1", "a", "J_2", "fusion-b", "0", "a" * 32, "a-", "9_x"])
def test_ids_that_are_accepted(good: str) -> None:
    assert checks.identifier(good, "id") == good and checks.is_identifier(good)


@pytest.mark.parametrize("bad", ["", "-a", "_a", ".a", "a.b", "a/b", "a b", "a*", "a" * 33,
                                 "é", 7, None])
def test_ids_that_are_refused(bad: object) -> None:
    """Not a key chunk (``/ *``), an option (leading ``-``), a hidden file (leading ``.``), too
    long for ``worker-<id>`` as a certificate identity, or not ASCII."""
    with pytest.raises(FieldError, match=r"must be an id: 1-32 letters, digits, _ or -"):
        checks.identifier(bad, "hosts.a.fusion[0]")
    assert not checks.is_identifier(bad)


def test_reported_as_turns_a_field_error_into_the_callers_type() -> None:
    class MyError(ValueError):
        pass

    with pytest.raises(MyError, match=r"^'x' = 0: must be a finite number > 0$"):
        with checks.reported_as(MyError):
            checks.positive(0, "x")
