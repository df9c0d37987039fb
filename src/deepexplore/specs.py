"""One grammar for ``name:key=value,...`` specs, and typed reading of their values.

Map specs (``generated:7:room_count=5-7,loop_prob=0.5``), planner specs
(``utility:potential_scale=1.5:patience=3``) and boolean command-line flags all go through
here, so they share one syntax, one set of words for true and false, and one style of error::

    spec    := NAME [":" item]*
    item    := part ["," part]*          (":" and "," separate alike)
    part    := ARG | KEY "=" VALUE       (ARGs, e.g. a map's seed, come before any KEY=VALUE)

Whitespace around names, parts, keys and values is dropped; empty parts are skipped; a later
setting of the same key wins. A VALUE that starts with a quote or a bracket runs to its
matching close, so Python literals such as ``lams=(None,5.0)`` or ``checkpoint='a:b.pt'`` may
contain the separators (an unclosed one is an error). :func:`parse_spec` keeps values as text;
what a value means is up to its reader: :func:`parse_value` (a Python literal checked against
a kind: bool, int or float), :func:`parse_bool`, or a domain's own reader
(:func:`deepexplore.maps.knobs.parse_knob`). :func:`typed_settings` is the one rule for a
spec's settings against a signature (planner specs).

Errors are :class:`SpecError`, a ``ValueError`` whose message names the bad item, the whole
spec and the form that would have been accepted.
"""

from __future__ import annotations

import ast
import inspect
import math
import re
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

# The one vocabulary for booleans in specs and flags (case-insensitive).
BOOL_WORDS: dict[str, bool] = {
    "true": True, "yes": True, "on": True, "1": True,
    "false": False, "no": False, "off": False, "0": False,
}
BOOL_FORM = "true or false (also yes/no, on/off, 1/0)"

_CLOSE = {"(": ")", "[": "]", "{": "}"}
_QUOTES = "'\""


class SpecError(ValueError):
    """A spec or value that cannot be read: ``<what> '<spec>': '<item>' <problem>; write <form>``."""

    def __init__(self, item: str, problem: str, spec: str | None = None, form: str = "",
                 what: str = "spec") -> None:
        self.item, self.problem, self.spec, self.form, self.what = item, problem, spec, form, what
        head = f"{what} {spec!r}: " if spec is not None else ""
        tail = f"; write {form}" if form else ""
        super().__init__(f"{head}{item!r} {problem}{tail}")

    def __reduce__(self):
        # The default would call SpecError(message), which lacks ``problem``: keep it picklable
        # for errors raised in benchmark worker processes.
        return (type(self), (self.item, self.problem, self.spec, self.form, self.what))


@dataclass(frozen=True)
class Spec:
    """A parsed spec. ``items`` is the raw text of each ':' item after the name, for callers
    that pass part of a spec on verbatim (a map set's knobs go to each of its maps)."""

    text: str
    name: str
    args: tuple[str, ...]
    settings: dict[str, str]
    items: tuple[str, ...]


def spec_name(text: str) -> str:
    """The NAME of a spec (everything before the first ':'), without parsing the rest."""
    return text.partition(":")[0].strip()


def _group_end(text: str, i: int) -> int | None:
    """Index just past the quote or bracket group opening at ``text[i]``; None if unclosed."""
    closers: list[str] = []
    quote = ""
    j = i
    while j < len(text):
        ch = text[j]
        if quote:
            if ch == "\\":
                j += 1  # an escaped character cannot close the quote
            elif ch == quote:
                quote = ""
        elif ch in _QUOTES:
            quote = ch
        elif ch in _CLOSE:
            closers.append(_CLOSE[ch])
        elif closers and ch == closers[-1]:
            closers.pop()
        j += 1
        if not quote and not closers:
            return j
    return None


def _split_items(rest: str, spec: str, what: str, form: str) -> list[list[str]]:
    """The raw parts of each item of ``rest`` (the text after NAME:), split at ':' and ','."""
    items: list[list[str]] = []
    parts: list[str] = []
    start = i = 0
    seen_eq = at_value = False
    while i < len(rest):
        ch = rest[i]
        if at_value and (ch in _QUOTES or ch in _CLOSE):
            end = _group_end(rest, i)
            if end is None:
                raise SpecError(rest[start:].strip(), f"has an unclosed {ch!r}", spec, form, what)
            i, at_value = end, False
            continue
        if ch in ":,":
            parts.append(rest[start:i])
            start = i + 1
            if ch == ":":
                items.append(parts)
                parts = []
            seen_eq = at_value = False
        elif ch == "=" and not seen_eq:
            seen_eq = at_value = True
        elif not ch.isspace():
            at_value = False
        i += 1
    parts.append(rest[start:])
    items.append(parts)
    return items


GENERIC_FORM = "NAME[:ARG...][:KEY=VALUE[,KEY=VALUE...]...]"


def parse_spec(text: str, *, what: str = "spec", form: str = GENERIC_FORM) -> Spec:
    """``"generated:7:room_count=5-7,loop_prob=0.5"`` ->
    ``Spec(name="generated", args=("7",), settings={"room_count": "5-7", "loop_prob": "0.5"})``.

    ``what`` ("map spec", "planner spec") and ``form`` (the accepted form) go into error messages.
    Raises :class:`SpecError` for a KEY=VALUE without a key, an ARG after a KEY=VALUE and an
    unclosed quote or bracket.
    """
    name, sep, rest = text.partition(":")
    raw_items = _split_items(rest, text, what, form) if sep else []
    args: list[str] = []
    settings: dict[str, str] = {}
    for part in (p.strip() for parts in raw_items for p in parts):
        if not part:
            continue
        key, eq, value = part.partition("=")
        if not eq:
            if settings:
                raise SpecError(part, "is not KEY=VALUE (plain values come before any KEY=VALUE)",
                                text, form, what)
            args.append(part)
        elif not key.strip():
            raise SpecError(part, "has no key before '='", text, form, what)
        else:
            settings[key.strip()] = value.strip()
    return Spec(text=text, name=name.strip(), args=tuple(args), settings=settings,
                items=tuple(",".join(parts) for parts in raw_items))


def split_specs(text: str) -> list[str]:
    """A comma-separated list of specs, whose commas may also separate one spec's settings.

    ``"nearest,utility:a=1,b=2,drl"`` -> ``["nearest", "utility:a=1,b=2", "drl"]``: a piece
    that starts with KEY=VALUE (an '=' before any ':') belongs to the spec before it.
    """
    pieces: list[str] = []
    for k, parts in enumerate(_split_items(text, text, "spec list", "SPEC[,SPEC...]")):
        for j, part in enumerate(parts):
            if j == 0 and k > 0:
                pieces[-1] += ":" + part  # a ':' continues the piece it is in
            else:
                pieces.append(part)
    out: list[str] = []
    for piece in (p.strip() for p in pieces):
        if piece and out and "=" in piece.partition(":")[0]:
            out[-1] += "," + piece
        elif piece:
            out.append(piece)
    return out


def parse_bool(text: str) -> bool:
    """true/yes/on/1 -> True, false/no/off/0 -> False (any case); anything else: SpecError."""
    value = BOOL_WORDS.get(text.strip().lower())
    if value is None:
        raise SpecError(text, "is not true or false", form=BOOL_FORM)
    return value


def parse_point(text: str, kind: type = float, sizes: tuple[int, ...] = (2,)) -> tuple | None:
    """``"A,B"`` (or as many comma-separated numbers as ``sizes`` allows) -> a tuple of finite
    numbers of ``kind`` (``int``: whole numbers only), or None where ``text`` is no such point.

    The one parser of the command line's and the parameters' points (``--start X,Y``, ``--pose
    X,Y[,YAW]``, ``~start``, ``~pad``); each caller words its own error, naming its flag."""
    if not isinstance(text, str):
        return None
    values = []
    for part in text.split(","):
        try:
            values.append(kind(part.strip()))
        except ValueError:
            return None
    if len(values) not in sizes or not all(math.isfinite(v) for v in values):
        return None
    return tuple(values)


def parse_literal(raw: str) -> Any:
    """A Python literal (numbers, True/False/None, quoted strings, tuples...), else the text."""
    text = raw.strip()
    try:
        return ast.literal_eval(text)
    except (ValueError, TypeError, SyntaxError, MemoryError, RecursionError):
        return text


def _as_bool(value: Any, raw: str) -> bool | None:
    if isinstance(value, bool):
        return value
    try:
        return parse_bool(raw)
    except SpecError:
        return None


def _as_int(value: Any, raw: str) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def _as_float(value: Any, raw: str) -> float | None:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return value  # an int stays an int: the arithmetic it meets gives the same result
    try:
        return float(raw.strip())  # inf, nan: numbers, though not literals
    except ValueError:
        return None


# kind -> (reader returning None when the value does not fit, problem, accepted form)
_READERS = {
    bool: (_as_bool, "is not true or false", "{0}=true or {0}=false (also yes/no, on/off, 1/0)"),
    int: (_as_int, "is not a whole number", "{0}=INT, e.g. {0}=3"),
    float: (_as_float, "is not a number", "{0}=NUMBER, e.g. {0}=1.5"),
}


def typed_value(value: Any, kind: type) -> Any:
    """``value`` as ``kind`` (bool, int or float) by the one typing rule of every setting, or
    None where it does not fit. ``value`` is text (a spec's ``KEY=VALUE``, read as a literal
    first) or a Python value as a parameter server holds it (a ROS parameter): ``"2"`` and
    ``2`` are the same int, ``"yes"`` and ``True`` the same bool, ``1.5`` no int."""
    raw = value if isinstance(value, str) else str(value)
    literal = parse_literal(value) if isinstance(value, str) else value
    if kind not in _READERS:
        raise TypeError(f"typed_value: kind must be bool, int or float, not {kind!r}")
    return _READERS[kind][0](literal, raw)


def parse_value(raw: str, kind: type | None, name: str, *, optional: bool = False,
                spec: str | None = None, what: str = "spec") -> Any:
    """Read the setting ``name=raw`` as ``kind``; errors name the item, ``spec`` and the form.

    - ``None``: any Python literal, else the text (``fp32`` stays ``"fp32"``);
    - ``str``: the text as written;
    - ``bool``: True/False or a :data:`BOOL_WORDS` word (``7``, ``maybe`` are refused);
    - ``int``: a whole number (``3``; not ``1.5``, ``True`` or ``abc``);
    - ``float``: any number (``1``, ``1.5``, ``inf``; not ``abc``); an int stays an int.

    ``optional``: ``None`` is accepted too.
    """
    value = parse_literal(raw)
    if kind is None or (optional and value is None):
        return value
    if kind is str:
        return raw.strip()
    if kind not in _READERS:
        raise TypeError(f"parse_value: kind must be None, str, bool, int or float, not {kind!r}")
    _, problem, form = _READERS[kind]
    out = typed_value(raw, kind)
    if out is None:
        raise SpecError(f"{name}={raw}", problem, spec, form.format(name), what)
    return out


_TYPED = {"bool": bool, "int": int, "float": float}
_NONE_NAMES = {"None", "NoneType"}


def _annotation_names(annotation: Any) -> set[str] | None:
    """The type names in an annotation (``"bool | None"`` -> {"bool", "None"}); None if absent."""
    if annotation is inspect.Parameter.empty:
        return None
    if isinstance(annotation, str):  # ``from __future__ import annotations`` leaves text
        text = re.sub(r"^Optional\[(.*)\]$", r"\1 | None", annotation.strip().strip("'\""))
        return {p.strip() for p in text.split("|")}
    members = typing.get_args(annotation) if typing.get_origin(annotation) else ()
    return {getattr(a, "__name__", str(a)) for a in (members or (annotation,))}


def param_kind(param: inspect.Parameter) -> tuple[type | None, bool]:
    """(kind for :func:`parse_value`, whether None is accepted) of a constructor parameter.

    The annotation decides when there is one: ``bool``, ``int``, ``float``, optionally
    ``| None``, give that kind; anything else (``str``, a union of several types) gives
    ``None``, i.e. any literal. Without an annotation the default's type decides
    (bool, int or float; otherwise any literal).
    """
    default = param.default
    names = _annotation_names(param.annotation)
    if names is None:
        kind = type(default) if type(default) in _TYPED.values() else None
        return kind, default is None
    optional = bool(names & _NONE_NAMES) or default is None
    typed = names - _NONE_NAMES
    kind = _TYPED.get(next(iter(typed))) if len(typed) == 1 else None
    return kind, optional


def typed_settings(spec: Spec, params: Mapping[str, inspect.Parameter] | None = None, *,
                   what: str = "spec") -> dict[str, Any]:
    """The one typing rule of a spec's settings: each ``KEY=VALUE`` of ``spec`` read by
    :func:`parse_value` as the parameter ``params[KEY]`` says (:func:`param_kind`: its
    annotation, else its default's type), and as any Python literal where ``params`` is None
    or has no such parameter. Errors name the item and the whole spec (``what``, e.g.
    "planner spec"). ``planners.parse_planner_spec`` (no parameters) and ``make_planner``
    (the constructor's) both read settings with it."""
    out: dict[str, Any] = {}
    for key, raw in spec.settings.items():
        param = None if params is None else params.get(key)
        kind, optional = (None, False) if param is None else param_kind(param)
        out[key] = parse_value(raw, kind, key, optional=optional, spec=spec.text, what=what)
    return out


__all__ = ["BOOL_FORM", "BOOL_WORDS", "Spec", "SpecError", "param_kind", "parse_bool",
           "parse_literal", "parse_spec", "parse_value", "spec_name", "split_specs", "typed_settings", "typed_value"]
