"""Strict YAML → frozen-dataclass loading shared by every stage.

Unknown keys are rejected at any depth with the closest valid key; wrong types and
out-of-range values are rejected with what was expected. Later sources override earlier
ones; ``--set a.b=value`` overrides are typed by the schema.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import reprlib
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Literal, Union

import yaml

from loctool.pipeline.errors import ConfigError
from loctool.pipeline.schema import to_plain

#: a config file or manifest larger than this is refused before parsing (a real one is a
#: few kB; parsing 50 MB of YAML takes minutes)
MAX_YAML_BYTES = 8 * 1024 * 1024

#: how much of a value an error message shows
_SHOWN_CHARS = 80

_REPR = reprlib.Repr()
_REPR.maxstring = _REPR.maxother = _SHOWN_CHARS
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = _REPR.maxset = 6
_REPR.maxlevel = 3


def _clip(text: str, limit: int = _SHOWN_CHARS) -> str:
    """``text`` cut to ``limit`` characters with an ellipsis, on one line."""
    text = " ".join(text.split()) if "\n" in text or "\r" in text else text
    return text if len(text) <= limit else text[:limit - 1] + "…"


def short_repr(value: Any, limit: int = _SHOWN_CHARS) -> str:
    """``repr(value)`` for an error message: bounded (reprlib never walks a whole huge or
    deeply shared structure) and cut to ``limit`` characters, so a wrong value never copies
    a whole file into stderr."""
    return _clip(_REPR.repr(value), limit)


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _where(path: str, source: str) -> str:
    return f"`{path}` in {source}" if path else source


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if origin in (Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_name(args[0])}"
        return f"a list of {len(args)} values ({', '.join(_type_name(a) for a in args)})"
    if tp is type(None):
        return "null"
    return {float: "a number", int: "an integer", bool: "true or false", str: "a string"}.get(
        tp, getattr(tp, "__name__", str(tp))
    )


def _convert(tp: Any, value: Any, path: str, source: str, meta: Mapping[str, Any]) -> Any:
    """``value`` checked against the schema type ``tp`` (a ConfigError naming ``path`` in
    ``source`` when it does not fit)."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return build(tp, value, path, source)
    if origin in (Union, types.UnionType):
        return _convert_union(tp, value, path, source, meta)
    if origin is Literal:
        return _convert_literal(tp, value, path, source)
    if origin is tuple:
        return _convert_tuple(tp, value, path, source)
    if tp in (bool, int, float, str):
        return _convert_scalar(tp, value, path, source, meta)
    raise TypeError(f"unsupported config type {tp!r} at {path}")  # a schema bug, not user error


def _convert_union(tp: Any, value: Any, path: str, source: str, meta: Mapping[str, Any]
                   ) -> Any:
    """The first member type of an Optional/Union that ``value`` fits."""
    args = typing.get_args(tp)
    if value is None and type(None) in args:
        return None
    for a in args:
        if a is type(None):
            continue
        try:
            return _convert(a, value, path, source, meta)
        except ConfigError:
            pass                        # try the next member; none fits: one error below
    raise ConfigError(f"{_where(path, source)} "
                      f"must be {_type_name(tp)}, got {short_repr(value)}")


def _convert_literal(tp: Any, value: Any, path: str, source: str) -> Any:
    """One of a Literal's choices (the closest one suggested otherwise)."""
    choices = typing.get_args(tp)
    if value not in choices:
        close = difflib.get_close_matches(_clip(str(value)), [str(c) for c in choices], n=1)
        hint = f"; did you mean `{close[0]}`?" if close else ""
        raise ConfigError(
            f"{_where(path, source)} must be {_type_name(tp)}, got {short_repr(value)}{hint}"
        )
    return value


def _convert_tuple(tp: Any, value: Any, path: str, source: str) -> tuple[Any, ...]:
    """A YAML list as a tuple: ``tuple[X, ...]`` of any length, else exactly its items."""
    args = typing.get_args(tp)
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{_where(path, source)} "
                          f"must be {_type_name(tp)}, got {short_repr(value)}")
    if len(args) == 2 and args[1] is Ellipsis:
        return tuple(
            _convert(args[0], v, f"{path}[{i}]", source, {}) for i, v in enumerate(value)
        )
    if len(value) != len(args):
        raise ConfigError(
            f"{_where(path, source)} must be {_type_name(tp)}, got {len(value)} values"
        )
    return tuple(
        _convert(a, v, f"{path}[{i}]", source, {}) for i, (a, v) in enumerate(zip(args, value))
    )


def _convert_scalar(tp: type, value: Any, path: str, source: str, meta: Mapping[str, Any]
                    ) -> Any:
    """A bool, int, float (finite, within the field's range) or str (one of its choices)."""
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{_where(path, source)} "
                              f"must be true or false, got {short_repr(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{_where(path, source)} must be an integer, got {short_repr(value)}")
        return _check_range(value, path, source, meta)
    if tp is float:
        if isinstance(value, str) and _FLOAT_LITERAL.fullmatch(value.strip()):
            value = float(value)  # YAML 1.1 reads 1e-7 (no dot) as a string
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{_where(path, source)} must be a number, got {short_repr(value)}")
        if isinstance(value, int) and abs(value) > 1e300:
            value = math.inf        # an integer too large for a float (10**400) is infinite
        if not math.isfinite(value):
            raise ConfigError(f"{_where(path, source)} must be finite, got {short_repr(value)}")
        return _check_range(float(value), path, source, meta)
    if not isinstance(value, str):
        raise ConfigError(f"{_where(path, source)} must be a string, got {short_repr(value)}")
    allowed = meta.get("choices")
    if allowed and value not in allowed:
        raise ConfigError(
            f"{_where(path, source)} "
            f"must be one of {', '.join(allowed)}, got {short_repr(value)}"
        )
    return value


_FLOAT_LITERAL = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")


def _check_range(value: float, path: str, source: str, meta: Mapping[str, Any]) -> Any:
    lo, hi = meta.get("min"), meta.get("max")
    excl = meta.get("min_exclusive", False)
    if lo is not None and (value < lo or (excl and value == lo)):
        rng = f"> {lo}" if excl else f">= {lo}"
        if hi is not None:
            rng += f" and <= {hi}"
        raise ConfigError(f"{_where(path, source)} must be {rng}, got {short_repr(value)}")
    if hi is not None and value > hi:
        raise ConfigError(f"{_where(path, source)} must be <= {hi}, got {short_repr(value)}")
    return value


class _CrossFieldError(ConfigError):
    """Two values of one section disagree (``detail`` says how); a later file or --set may
    still settle it, so load_config judges it on the merged configuration."""

    def __init__(self, message: str, detail: str) -> None:
        super().__init__(message)
        self.detail = detail


def build(cls: type, data: Any, path: str = "", source: str = "config") -> Any:
    """Build the frozen dataclass ``cls`` from a mapping, rejecting anything unknown."""
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{_where(path, source)} "
                          f"must be a mapping of keys, got {short_repr(data)}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = _hints(cls)
    for key in data:
        if key not in fields:
            full = f"{path}.{_clip(str(key))}" if path else _clip(str(key))
            close = difflib.get_close_matches(_clip(str(key)), list(fields), n=1, cutoff=0.6)
            hint = f"; did you mean `{close[0]}`?" if close else (
                f"; valid keys here: {', '.join(fields)}")
            raise ConfigError(f"unknown key `{full}` in {source}{hint}")
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            sub = f"{path}.{name}" if path else name
            kwargs[name] = _convert(hints[name], data[name], sub, source, f.metadata)
    try:
        return cls(**kwargs)
    except ValueError as err:               # a __post_init__ cross-field check
        raise _CrossFieldError(f"{_where(path, source)}: {err}", str(err)) from err


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


class _StrictLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing a key given twice in one mapping (it would silently
    keep the last value)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> Any:
        """The mapping of ``node``, refused when one of its keys is given twice."""
        seen: set[Any] = set()
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue                # `<<: *anchor` keys may be overridden explicitly
            key = self.construct_object(key_node, deep=deep)
            try:
                again = key in seen
            except TypeError:           # unhashable: the base class reports it
                break
            if again:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {short_repr(key)} is given twice in one mapping",
                    key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def read_yaml(path: Path) -> Any:
    """Parse one YAML file, turning every failure into a one-line ConfigError: a missing,
    unreadable, binary (not UTF-8) or oversized file (more than MAX_YAML_BYTES, refused
    before parsing) and invalid YAML."""
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_YAML_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except OSError as err:
        raise ConfigError(f"cannot read config file {path}: {err.strerror}") from err
    if len(raw) > MAX_YAML_BYTES:
        raise ConfigError(f"{path} is larger than {MAX_YAML_BYTES // (1024 * 1024)} MiB; a "
                          "config file or manifest is a few kB of YAML: check the path")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path} is not a YAML text file (byte {err.start} is not UTF-8 "
                          "text): check the path") from err
    try:
        return yaml.load(text, Loader=_StrictLoader)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        what = getattr(err, "problem", None) or str(err)
        raise ConfigError(f"{path}{where} is not valid YAML: {_clip(str(what))}") from err
    except RecursionError as err:
        raise ConfigError(f"{path} is nested too deeply to be a config file") from err


def parse_override(text: str) -> dict[str, Any]:
    """``a.b.c=value`` as a nested mapping; the value is read as YAML (typed by the schema)."""
    if "=" not in text:
        raise ConfigError(f"--set {short_repr(text)} must look like key.path=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {short_repr(text)} has an empty key path")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    node: Any = value
    for part in reversed(key.split(".")):
        node = {part: node}
    return node


def nested_settings(dotted: Mapping[str, Any]) -> dict[str, Any]:
    """Settings keyed ``a.b.c`` (a scenario's overrides) as the nested mapping a config file
    would hold, for :func:`load_config`'s ``base``."""
    out: dict[str, Any] = {}
    for key, value in dotted.items():
        node: Any = value
        for part in reversed(str(key).split(".")):
            node = {part: node}
        out = _merge(out, node)
    return out


def load_config(
    cls: type,
    files: Iterable[Path] = (),
    overrides: Iterable[str] = (),
    base: Mapping[str, Any] | None = None,
    shared: Mapping[str, type] | None = None,
) -> Any:
    """Defaults, then ``base``, then each file, then each ``--set`` override, validated.
    Each source is checked alone (its errors name it); a cross-field disagreement is judged
    on the merged result, and named by the source that alone has it when one does.
    ``shared``: config sections (name → class) a file may hold for other stages (a robot
    profile with its laser's ``lines`` settings): validated by their own class, not used
    here."""
    merged: dict[str, Any] = dict(base or {})
    alone: list[_CrossFieldError] = []

    def check(data: Any, source: str) -> None:
        try:
            build(cls, data, source=source)
        except _CrossFieldError as err:
            alone.append(err)

    if base:
        check(base, "built-in settings")
    own = {f.name for f in dataclasses.fields(cls)}
    for f in files:
        data = read_yaml(Path(f))
        if shared and isinstance(data, dict):
            other = {k: v for k, v in data.items() if k not in own and k in shared}
            validate_sections(other, shared, str(f))
            data = {k: v for k, v in data.items() if k not in other}
        check(data, str(f))  # attribute errors to the file that has them
        merged = _merge(merged, data or {})
    for text in overrides:
        data = parse_override(text)
        check(data, f"--set {_clip(text)}")
        merged = _merge(merged, data)
    try:
        return build(cls, merged, source="the merged configuration")
    except _CrossFieldError as err:
        raise next((e for e in alone if e.detail == err.detail), err) from None


def validate_sections(data: Any, sections: Mapping[str, type], source: str) -> None:
    """Check a config file that may hold any of ``sections`` (name → config class), each
    strictly at every depth; an unknown section is named with the closest valid one."""
    if data is None:
        return
    if not isinstance(data, dict):
        raise ConfigError(f"{source} must be a mapping of config sections")
    for key, value in data.items():
        if key not in sections:
            close = difflib.get_close_matches(str(key), list(sections), n=1)
            hint = f"; did you mean `{close[0]}`?" if close else (
                f"; valid sections: {', '.join(sections)}")
            raise ConfigError(f"unknown key `{key}` in {source}{hint}")
        build(sections[key], value, path=str(key), source=source)


def render_yaml(obj: Any, indent: int = 0) -> str:
    """The config as YAML with one comment per key (documentation and unit)."""
    lines: list[str] = []
    pad = "  " * indent
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        doc = f.metadata.get("doc", "")
        unit = f.metadata.get("unit")
        comment = doc + (f" [{unit}]" if unit else "")
        if dataclasses.is_dataclass(value):
            lines.append(f"{pad}{f.name}:" + (f"  # {comment}" if comment else ""))
            lines.append(render_yaml(value, indent + 1))
        else:
            scalar = yaml.safe_dump(to_plain(value), default_flow_style=True, width=10_000)
            scalar = scalar.strip().removesuffix("...").strip()
            lines.append(f"{pad}{f.name}: {scalar}" + (f"  # {comment}" if comment else ""))
    return "\n".join(line for line in lines if line)
