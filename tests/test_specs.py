"""Tests for the one spec grammar (deepexplore.specs) and its readers for maps and planners."""

from __future__ import annotations

import inspect
import os
import pickle
from typing import Optional

import pytest

from deepexplore.maps import MapError, list_map_specs, load_map
from deepexplore.maps.knobs import parse_knob
from deepexplore.planners import make_planner, parse_planner_spec
from deepexplore.specs import (
    Spec,
    SpecError,
    param_kind,
    parse_bool,
    parse_literal,
    parse_spec,
    parse_value,
    spec_name,
    split_specs,
    typed_settings,
)

# ------------------------------------------------------------------------------------------
# grammar


def test_name_args_and_settings():
    s = parse_spec("generated:7:room_count=5-7,loop_prob=0.5")
    assert isinstance(s, Spec)
    assert (s.name, s.args, s.settings) == ("generated", ("7",), {"room_count": "5-7", "loop_prob": "0.5"})
    assert s.items == ("7", "room_count=5-7,loop_prob=0.5")
    assert s.text == "generated:7:room_count=5-7,loop_prob=0.5"


def test_both_separators_mean_the_same():
    colon, comma = parse_spec("utility:a=1:b=2"), parse_spec("utility:a=1,b=2")
    assert colon.settings == comma.settings == {"a": "1", "b": "2"}
    assert colon.args == comma.args == ()
    assert parse_spec("x:a=1,b=2:c=3").settings == {"a": "1", "b": "2", "c": "3"}


def test_name_only_whitespace_empty_parts_and_repeats():
    assert parse_spec("nearest") == Spec("nearest", "nearest", (), {}, ())
    s = parse_spec(" office : 3 : a = 1 ,, b=2 , ")
    assert (s.name, s.args, s.settings) == ("office", ("3",), {"a": "1", "b": "2"})
    assert parse_spec("x:a=1:a=2").settings == {"a": "2"}  # the later one wins
    assert parse_spec("x:").items == ("",) and parse_spec("x:").args == ()
    assert spec_name(" utility :a=1") == "utility"


def test_values_with_quotes_or_brackets_keep_their_separators():
    s = parse_spec("oracle:lams=(None,5.0):seed=3")
    assert s.settings == {"lams": "(None,5.0)", "seed": "3"}
    s = parse_spec("drl:checkpoint='runs/a:b,c.pt',greedy=true")
    assert s.settings == {"checkpoint": "'runs/a:b,c.pt'", "greedy": "true"}
    # a quote or bracket inside a value, not at its start, is plain text
    assert parse_spec("drl:checkpoint=bob's/x.pt").settings == {"checkpoint": "bob's/x.pt"}
    assert parse_spec("x:a=[1,(2,']')],b=2").settings == {"a": "[1,(2,']')]", "b": "2"}


@pytest.mark.parametrize("text, item, problem", [
    ("utility:=3", "=3", "no key"),
    ("x:a=1,seven", "seven", "not KEY=VALUE"),
    ("x:a=1:seven", "seven", "not KEY=VALUE"),
    ("oracle:lams=(1,2", "lams=(1,2", "unclosed '('"),
    ("drl:checkpoint='a.pt", "checkpoint='a.pt", "unclosed"),
])
def test_errors_name_the_item_the_spec_and_the_form(text, item, problem):
    with pytest.raises(SpecError) as exc:
        parse_spec(text, what="test spec", form="NAME:KEY=VALUE")
    msg = str(exc.value)
    assert isinstance(exc.value, ValueError)
    assert repr(item) in msg and repr(text) in msg and problem in msg
    assert msg.startswith("test spec ") and msg.endswith("write NAME:KEY=VALUE")
    assert exc.value.item == item and exc.value.spec == text


def test_split_specs_keeps_settings_with_their_spec():
    assert split_specs("nearest,utility:a=1,b=2,drl") == ["nearest", "utility:a=1,b=2", "drl"]
    assert split_specs("utility:a=1:b=2, utility ,oracle:lams=(None,5.0),seed=1") == [
        "utility:a=1:b=2", "utility", "oracle:lams=(None,5.0),seed=1"]
    assert split_specs("nearest,,utility") == ["nearest", "utility"] and split_specs("") == []


def test_spec_error_survives_pickling():
    e = SpecError("a=b", "is bad", "x:a=b", "FORM", "planner spec")
    again = pickle.loads(pickle.dumps(e))
    assert type(again) is SpecError and str(again) == str(e) and again.item == "a=b"


# ------------------------------------------------------------------------------------------
# values


@pytest.mark.parametrize("text, value", [
    ("true", True), ("True", True), ("YES", True), ("on", True), ("1", True), (" false ", False),
    ("no", False), ("Off", False), ("0", False),
])
def test_parse_bool(text, value):
    assert parse_bool(text) is value


@pytest.mark.parametrize("text", ["7", "maybe", "", "2", "tru"])
def test_parse_bool_refuses(text):
    with pytest.raises(SpecError, match="true or false"):
        parse_bool(text)


def test_parse_literal_keeps_literal_eval_semantics():
    assert parse_literal("1.5") == 1.5 and parse_literal("3") == 3 and parse_literal("0x10") == 16
    assert parse_literal("True") is True and parse_literal("None") is None
    assert parse_literal("(None,5.0)") == (None, 5.0) and parse_literal("'a b'") == "a b"
    assert parse_literal("fp32") == "fp32" and parse_literal("runs/x.pt") == "runs/x.pt"
    assert parse_literal("{[]}") == "{[]}"  # not a literal (unhashable): kept as text


def test_parse_value_typed():
    assert parse_value("yes", bool, "greedy") is True and parse_value("False", bool, "greedy") is False
    assert parse_value("3", int, "patience") == 3
    assert parse_value("1", float, "scale") == 1 and parse_value("1.5", float, "scale") == 1.5
    assert parse_value("inf", float, "budget_s") == float("inf")
    assert parse_value("None", int, "threads", optional=True) is None
    assert parse_value("fp32", None, "precision") == "fp32" and parse_value("7", None, "x") == 7
    assert parse_value(" a b ", str, "x") == "a b"
    with pytest.raises(TypeError):
        parse_value("1", list, "x")


@pytest.mark.parametrize("raw, kind, problem", [
    ("7", bool, "not true or false"), ("maybe", bool, "not true or false"),
    ("1.5", int, "not a whole number"), ("abc", int, "not a whole number"), ("True", int, "not a whole number"),
    ("abc", float, "not a number"), ("None", float, "not a number"),
])
def test_parse_value_refuses(raw, kind, problem):
    with pytest.raises(SpecError) as exc:
        parse_value(raw, kind, "k", spec=f"p:k={raw}", what="planner spec")
    msg = str(exc.value)
    assert problem in msg and repr(f"k={raw}") in msg and repr(f"p:k={raw}") in msg and "write k=" in msg


def test_param_kind_from_annotation_or_default():
    # (annotations stay text here, as in the planners' modules: from __future__ import annotations)
    def f(a: bool = True, b: int | None = 1, c: bool | None = None, d: float = 0.5,
          e: str = "auto", f=3, g=None, h=(1, 2), i: str | os.PathLike | None = None,
          j: Optional[float] = None):  # noqa: UP007 (the old spelling)
        pass

    kinds = {n: param_kind(p) for n, p in inspect.signature(f).parameters.items()}
    assert kinds == {"a": (bool, False), "b": (int, True), "c": (bool, True), "d": (float, False),
                     "e": (None, False), "f": (int, False), "g": (None, True), "h": (None, False),
                     "i": (None, True), "j": (float, True)}

    def typed(a: int | None = None, b: bool = False):  # evaluated annotations work too
        pass

    typed.__annotations__ = {"a": int | None, "b": bool}
    params = inspect.signature(typed).parameters
    assert param_kind(params["a"]) == (int, True) and param_kind(params["b"]) == (bool, False)


# ------------------------------------------------------------------------------------------
# planners


def test_planner_specs_both_separators():
    assert parse_planner_spec("utility:potential_scale=1.5:patience=3") == (
        "utility", {"potential_scale": 1.5, "patience": 3})
    assert parse_planner_spec("utility:potential_scale=1.5,patience=3") == (
        "utility", {"potential_scale": 1.5, "patience": 3})
    assert parse_planner_spec("drl:precision=fp32") == ("drl", {"precision": "fp32"})
    p = make_planner("utility:potential_scale=2,patience=4")
    assert p.potential_scale == 2 and p.patience == 4


@pytest.mark.parametrize("spec, fragment", [
    ("drl:rarefaction=7", "'rarefaction=7' is not true or false"),
    ("drl:greedy=maybe", "'greedy=maybe' is not true or false"),
    ("utility:patience=1.5", "'patience=1.5' is not a whole number"),
    ("utility:patience=abc", "'patience=abc' is not a whole number"),
    ("utility:potential_scale=abc", "'potential_scale=abc' is not a number"),
    ("utility:potential_scale", "write NAME"),
])
def test_planner_settings_are_checked_against_the_constructor(spec, fragment):
    with pytest.raises(SpecError) as exc:
        make_planner(spec)
    assert fragment in str(exc.value) and repr(spec) in str(exc.value)


def test_planner_typed_settings_accepted():
    assert make_planner("utility:patience=3,potential_scale=1").patience == 3
    assert make_planner("hierarchical:commit=false,lam=None").commit is False
    assert make_planner("rollout:max_rollout_steps=None").max_rollout_steps is None


def test_one_typing_rule_for_planner_settings():
    # parse_planner_spec and make_planner both read settings with typed_settings: without a
    # signature as literals, with one as each parameter's kind says.
    def ctor(patience: int = 3, greedy: bool = False, precision: str = "auto"):
        pass

    params = inspect.signature(ctor).parameters
    spec = parse_spec("p:patience=4,greedy=yes,precision=fp32,other=1.5")
    assert typed_settings(spec) == {"patience": 4, "greedy": "yes", "precision": "fp32", "other": 1.5}
    assert typed_settings(spec, params) == {"patience": 4, "greedy": True, "precision": "fp32", "other": 1.5}
    with pytest.raises(SpecError, match="'patience=1.5' is not a whole number") as exc:
        typed_settings(parse_spec("p:patience=1.5"), params, what="planner spec")
    assert str(exc.value).startswith("planner spec 'p:patience=1.5': ")


# ------------------------------------------------------------------------------------------
# maps


@pytest.mark.parametrize("text, value", [
    ("5", 5), ("-3", -3), ("0.5", 0.5), (".5", 0.5), ("1e-3", 1e-3), ("5-7", (5, 7)),
    ("0.2-0.4", (0.2, 0.4)), ("true", True), ("off", False), ("1", 1), ("0", 0), ("abc", "abc"),
])
def test_parse_knob(text, value):
    got = parse_knob(text)
    assert got == value and type(got) is type(value)


def test_map_specs_through_the_grammar():
    assert list_map_specs("generated:4-5:clutter=0") == ["generated:4:clutter=0", "generated:5:clutter=0"]
    m = load_map("generated:3:room_count=3-4:clutter=0")  # ':' between knobs, like ','
    assert m.meta["knobs"]["room_count"] == (3, 4) and m.meta["knobs"]["clutter"] == 0
    assert m.name == "generated:3:room_count=3-4:clutter=0"
    with pytest.raises(MapError, match="knob 'room_count' is not key=value"):
        load_map("generated:3:room_count")
    with pytest.raises(MapError, match="has no key"):
        load_map("generated:3:=4")
    with pytest.raises(MapError, match="not an integer"):
        load_map("generated:3,clutter=0")


@pytest.mark.parametrize(("text", "kind", "sizes", "expected"), [
    ("320,240", int, (2,), (320, 240)),
    (" -1 , 5 ", int, (2,), (-1, 5)),
    ("1.5,2", int, (2,), None),          # a cell is a whole number
    ("1.5,-2", float, (2,), (1.5, -2.0)),
    ("1,2,0.5", float, (2, 3), (1.0, 2.0, 0.5)),
    ("1,2,3", float, (2,), None),
    ("nan,1", float, (2,), None),
    ("inf,1", float, (2,), None),
    ("1", float, (2,), None),
    ("", float, (2,), None),
    ("a,b", float, (2,), None),
])
def test_one_point_parser_for_every_flag_and_parameter(text, kind, sizes, expected):
    from deepexplore.specs import parse_point
    assert parse_point(text, kind, sizes) == expected
