"""One validation layer for typed settings: stage configs, the demo config, scene specs.

A setting is a dataclass field; its type is the annotation and its range a :class:`Rule` in the field's metadata
(:func:`ranged`). A number without a rule must be finite and ``>= 0`` (every count, weight, rate and distance in
lgs-mi is). :func:`merge` writes a mapping (from a YAML file, a preset, or ``key=value`` text from ``--set``) into
a dataclass and stops at the first bad value with an error that names the source, the key, what was given and
what is allowed — before anything is built. Values from YAML must have their type (``azimuths: "4"`` is refused:
a string is not an integer); ``--set`` text is parsed into the field's type.
"""
from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

_MISSING = dataclasses.MISSING


def yaml_load(text: str):
    """``yaml.safe_load`` that also reads ``1e-5`` and ``2E3`` as numbers (YAML 1.1, which PyYAML follows, wants a
    dot in the mantissa: it reads them as strings, which the strict types would then refuse)."""
    import re

    import yaml

    class _Loader(yaml.SafeLoader):
        pass
    _Loader.add_implicit_resolver(
        "tag:yaml.org,2002:float",
        re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"), list("-+0123456789."))
    return yaml.load(text, Loader=_Loader)


def read_yaml(path, what: str):
    """The mapping in a YAML settings file; a missing file, bad YAML or a non-mapping is named."""
    import yaml
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: file not found")
    try:
        data = yaml_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid YAML ({e})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected {what}, got {type(data).__name__}")
    return data


@dataclass(frozen=True)
class Rule:
    """The allowed values of one setting: a closed or open numeric interval, or a set of choices."""
    lo: float | None = 0.0
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple | None = None
    length: int | None = -1          # tuples: the number of items (-1: as many as the default's, None: any)
    increasing: bool = False         # tuples: lo < hi
    pattern: str | None = None       # strings: a regular expression they must match in full ...
    hint: str = ""                   # ... described in words for the error

    def allowed(self, kind: str) -> str:
        if self.choices is not None:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        parts = []
        if self.lo is not None:
            parts.append(f"{'>' if self.lo_open else '>='} {self.lo:g}")
        if self.hi is not None:
            parts.append(f"{'<' if self.hi_open else '<='} {self.hi:g}")
        what = {"int": "an integer", "float": "a number", "tuple": "numbers"}.get(kind, kind)
        return what + (" " + " and ".join(parts) if parts else "")


NONNEG = Rule()


def ranged(default=_MISSING, *, default_factory=_MISSING, **rule):
    """A dataclass field with a :class:`Rule` (``lo``, ``hi``, ``choices``, ...)."""
    md = {"rule": Rule(**rule)}
    if default_factory is not _MISSING:
        return field(default_factory=default_factory, metadata=md)
    return field(default=default, metadata=md)


def _kind(tp) -> tuple:
    """(kind, optional) of an annotation: kind in int, float, bool, str, tuple, list, dataclass."""
    optional = False
    origin = typing.get_origin(tp)
    if origin is typing.Union or origin is types.UnionType:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        optional = len(args) < len(typing.get_args(tp))
        tp = args[0]
        origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return "dataclass", optional
    base = origin or tp
    name = getattr(base, "__name__", str(base))
    return name, optional


def _number(value, kind: str, rule: Rule, where: str, text: bool):
    if text and isinstance(value, str):
        try:
            value = int(value) if kind == "int" else float(value)
        except ValueError:
            raise ValueError(f"{where}: cannot read {value!r} as {'an integer' if kind == 'int' else 'a number'}; "
                             f"allowed: {rule.allowed(kind)}") from None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (kind == "int" and not isinstance(value, int)):
        raise ValueError(f"{where}: {value!r} is {_what(value)}, not {'an integer' if kind == 'int' else 'a number'}; "
                         f"allowed: {rule.allowed(kind)}")
    if not math.isfinite(value):
        raise ValueError(f"{where}: {value!r} is not finite; allowed: {rule.allowed(kind)}")
    bad = ((rule.lo is not None and (value <= rule.lo if rule.lo_open else value < rule.lo))
           or (rule.hi is not None and (value >= rule.hi if rule.hi_open else value > rule.hi)))
    if bad:
        raise ValueError(f"{where}: {value!r} is out of range; allowed: {rule.allowed(kind)}")
    return value          # an int given for a float stays an int (hashes of existing specs do not change)


def _what(value) -> str:
    return {str: "a string", bool: "a boolean", list: "a list", dict: "a mapping", type(None): "empty"}.get(
        type(value), type(value).__name__)


def coerce(value, tp, rule: Rule | None, where: str, text: bool = False, default=None):
    """``value`` checked against the annotation ``tp`` and ``rule``; ``text``: it came from ``key=value``."""
    kind, optional = _kind(tp)
    if optional and (value is None or (text and str(value).lower() in ("none", "null"))):
        return None
    if rule is None:
        rule = NONNEG if kind in ("int", "float", "tuple") else Rule(lo=None)
    if rule.choices is not None:
        if text and kind != "str":
            value = type(rule.choices[0])(value)
        if value not in rule.choices:
            raise ValueError(f"{where}: {value!r} is not allowed; allowed: {rule.allowed(kind)}")
        return value
    if kind in ("int", "float"):
        if kind == "float" and text and isinstance(value, str) and value.lower() in ("none", "off"):
            value = 0.0     # a float knob set to 'none' switches its constraint off (e.g. scale_clip), if 0 is allowed
        return _number(value, kind, rule, where, text)
    if kind == "bool":
        if text and isinstance(value, str) and value.lower() in ("1", "true", "yes", "on"):
            return True
        if text and isinstance(value, str) and value.lower() in ("0", "false", "no", "off"):
            return False
        if not isinstance(value, bool):
            raise ValueError(f"{where}: {value!r} is {_what(value)}, not a boolean; allowed: true or false")
        return value
    if kind == "str":
        if not isinstance(value, str):
            raise ValueError(f"{where}: {value!r} is {_what(value)}, not a string")
        if rule.pattern is not None:
            import re
            if not re.fullmatch(rule.pattern, value):
                raise ValueError(f"{where}: {value!r} is not {rule.hint or 'of the form ' + repr(rule.pattern)}")
        return value
    if kind == "tuple":
        if text and isinstance(value, str):
            value = [v for v in value.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where}: {value!r} is {_what(value)}, not a list of numbers; allowed: "
                             f"{rule.allowed('tuple')}")
        n = rule.length
        if n == -1:
            n = len(default) if isinstance(default, tuple) and default else None
        if n is not None and len(value) != n:
            raise ValueError(f"{where}: {list(value)!r} has {len(value)} items, expected {n}")
        if not value:
            raise ValueError(f"{where}: an empty list; expected at least one value")
        item = "int" if isinstance(default, tuple) and default and isinstance(default[0], int) else "float"
        out = tuple(_number(v, item, rule, f"{where}[{i}]", text) for i, v in enumerate(value))
        if rule.increasing and not all(a < b for a, b in zip(out, out[1:])):
            raise ValueError(f"{where}: {list(out)!r} must be increasing (low, high)")
        return out
    if kind == "list":
        if text and isinstance(value, str):
            value = [v for v in value.split(",") if v]
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise ValueError(f"{where}: {value!r} must be a list of strings")
        return list(value)
    raise TypeError(f"{where}: unsupported setting type {tp!r}")   # a programming error, not an input error


def merge(obj, updates, where: str, text: bool = False, prefix: str = ""):
    """Write ``updates`` (a mapping, nested for nested dataclasses) into the dataclass ``obj``, checked."""
    if not isinstance(updates, dict):
        raise ValueError(f"{where}{': ' + prefix.rstrip('.') if prefix else ''}: expected a mapping of settings, "
                         f"got {_what(updates)}")
    hints = typing.get_type_hints(type(obj))
    fields = {f.name: f for f in dataclasses.fields(obj)}
    for k, v in updates.items():
        key = f"{prefix}{k}"
        if k not in fields:
            raise ValueError(f"{where}: {key}: unknown key; known: {sorted(fields)}")
        cur = getattr(obj, k)
        if dataclasses.is_dataclass(cur):
            merge(cur, v, where, text, f"{key}.")
            continue
        f = fields[k]
        setattr(obj, k, coerce(v, hints[k], f.metadata.get("rule"), f"{where}: {key}", text, default=cur))
    return obj


def check(obj, where: str, prefix: str = ""):
    """Check every field of ``obj`` (and nested dataclasses) against its type and rule, as set."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            check(v, where, f"{prefix}{f.name}.")
        else:
            coerce(v, hints[f.name], f.metadata.get("rule"), f"{where}: {prefix}{f.name}", False,
                   default=f.default if f.default is not _MISSING else None)
    return obj
