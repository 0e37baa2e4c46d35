"""One config mechanism: YAML with line numbers, one error type, frozen dataclasses built from a mapping.

- ``LocatedYaml(path)`` reads a file (the one place here that touches the file system) and parses
  it into plain data plus a map from field paths (``"a.b[2]"``) to 1-based lines. Syntax errors,
  duplicate keys, non-UTF-8 bytes and empty files become a ``ConfigError``.
  ``LocatedYaml.from_text`` / ``from_data`` do the same without reading a file.
- ``ConfigError``: the message is one line, ``file:line: field: what``.
- ``build(cls, raw, doc, prefix)`` turns a mapping into the frozen dataclass ``cls``: unknown keys,
  missing required fields, types (from the annotations: int, float, str, bool, Literal, X | None,
  tuple[float, ...], dict, nested dataclasses) and ranges (``Rule`` in the field metadata, or a
  ``rules`` overlay for dataclasses defined elsewhere) are checked, each error naming its field.
  Defaults live in the dataclasses only; ``json_schema(cls)`` derives the JSON Schema from them.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import yaml

DOCUMENT = "<document>"  # the field name of errors about the file as a whole


class ConfigError(ValueError):
    """A file that cannot be used; the message is one line naming file, line and field."""


# ---------------------------------------------------------------- YAML with line numbers


class LocatedYaml:
    """Parsed YAML (``data``) plus ``lines``: field path -> 1-based line of its key (or node)."""

    def __init__(self, path: str | Path, text: str | bytes | None = None):
        self.path = str(path)
        self.lines: dict[str, int] = {}
        if text is None:
            try:
                text = Path(path).read_bytes()
            except OSError as exc:
                raise ConfigError(f"{self.path}:1: {DOCUMENT}: cannot read: {exc.strerror}") from None
        if isinstance(text, bytes):
            text = self._decode(text)
        if not text.strip():
            raise ConfigError(f"{self.path}:1: {DOCUMENT}: empty file")
        loader = None
        try:
            loader = yaml.SafeLoader(text)
            node = loader.get_single_node()
            if node is None:
                raise ConfigError(f"{self.path}:1: {DOCUMENT}: empty file (comments only)")
            self._index(node, "")
            self.data: Any = loader.construct_document(node)
        except yaml.MarkedYAMLError as exc:
            mark = exc.problem_mark or exc.context_mark
            line = mark.line + 1 if mark is not None else 1
            problem = exc.problem or str(exc).splitlines()[0]
            if exc.problem == "second occurrence" and exc.context and exc.context_mark:  # a duplicate anchor
                problem = f"{exc.context.split(';')[0]} (first at line {exc.context_mark.line + 1})"
            raise ConfigError(f"{self.path}:{line}: {_path_at_error(text) or DOCUMENT}: invalid YAML: {problem}") from None
        except yaml.YAMLError as exc:  # ReaderError: a control character
            pos = getattr(exc, "position", 0) or 0
            raise ConfigError(f"{self.path}:{text.count(chr(10), 0, pos) + 1}: {DOCUMENT}: "
                              f"not a text file: {str(exc).splitlines()[0]}") from None
        finally:
            if loader is not None:
                loader.dispose()

    @classmethod
    def from_text(cls, text: str | bytes, source: str = "<memory>") -> "LocatedYaml":
        return cls(source, text)

    @classmethod
    def from_data(cls, data: Any, source: str = "<memory>") -> "LocatedYaml":
        """A document built in memory: the same errors, without line numbers."""
        self = cls.__new__(cls)
        self.path, self.data, self.lines = str(source), data, {}
        return self

    def _decode(self, raw: bytes) -> str:
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            line = raw.count(b"\n", 0, exc.start) + 1
            raise ConfigError(f"{self.path}:{line}: {DOCUMENT}: not UTF-8 text (byte 0x{raw[exc.start]:02x} "
                              f"at offset {exc.start})") from None

    def _index(self, node, prefix: str, seen_nodes: set | None = None) -> None:
        self.lines.setdefault(prefix, node.start_mark.line + 1)
        seen_nodes = set() if seen_nodes is None else seen_nodes
        if id(node) in seen_nodes:  # an alias: its fields are indexed where the anchor is
            return
        seen_nodes.add(id(node))
        if isinstance(node, yaml.MappingNode):
            seen: dict[str, int] = {}
            for key, value in node.value:
                name = f"{prefix}.{key.value}" if prefix else str(key.value)
                line = key.start_mark.line + 1
                if isinstance(key, yaml.ScalarNode) and key.value in seen:
                    raise ConfigError(f"{self.path}:{line}: {name}: duplicate key (first at line {seen[key.value]})")
                if isinstance(key, yaml.ScalarNode):
                    seen[key.value] = line
                self._index(value, name, seen_nodes)
                self.lines[name] = line
        elif isinstance(node, yaml.SequenceNode):
            for k, item in enumerate(node.value):
                self._index(item, f"{prefix}[{k}]", seen_nodes)

    def line(self, field: str) -> int | None:
        """Line of ``field`` or of its nearest known parent."""
        probe = field
        while probe and probe not in self.lines:
            cut = max(probe.rfind("."), probe.rfind("["))
            probe = probe[:cut] if cut > 0 else ""
        return self.lines.get(probe)

    def where(self, field: str) -> str:
        """``file:line: field`` (``file: field`` for documents built in memory)."""
        line = self.line(field)
        return f"{self.path}:{line}: {field}" if line else f"{self.path}: {field}"

    def error(self, field: str, message: str) -> ConfigError:
        return ConfigError(f"{self.where(field or DOCUMENT)}: {message}")

    def mapping(self, what: str) -> dict:
        """The document, which must be a mapping (``what`` lists its keys for the message)."""
        if not isinstance(self.data, dict):
            raise self.error(DOCUMENT, f"must be a YAML mapping with {what}, got {_kind(self.data)}")
        return self.data


def _path_at_error(text: str) -> str:
    """The field path the parser was in when it failed (best effort, from the event stream)."""
    stack: list[list] = []  # ["map", key, expecting_key] | ["seq", index]

    def node_starts(key: str | None) -> None:
        if stack and stack[-1][0] == "map":
            top = stack[-1]
            if top[2]:
                top[1], top[2] = key if key is not None else "?", False
                return "key"
        elif stack:
            stack[-1][1] += 1
        return "value"

    def value_done() -> None:
        if stack and stack[-1][0] == "map":
            stack[-1][2] = True

    try:
        for ev in yaml.parse(text, Loader=yaml.SafeLoader):
            if isinstance(ev, yaml.ScalarEvent):
                if node_starts(ev.value) == "value":
                    value_done()
            elif isinstance(ev, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
                node_starts(None)
                stack.append(["map", None, True] if isinstance(ev, yaml.MappingStartEvent) else ["seq", -1])
            elif isinstance(ev, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
                stack.pop()
                value_done()
    except yaml.YAMLError:
        pass
    out = ""
    for frame in stack:
        if frame[0] == "map" and frame[1] not in (None, "", "?") and not frame[2]:  # inside this key's value
            out += f".{frame[1]}" if out else str(frame[1])
    return out


def show(x, limit: int = 80) -> str:
    """``repr(x)`` cut to ``limit`` characters, in bounded time (a YAML alias bomb stays cheap)."""
    parts: list[str] = []
    left = [limit + 1]

    def emit(text: str) -> None:
        parts.append(text[:left[0]])
        left[0] -= len(text)

    def walk(v) -> None:
        if isinstance(v, (list, tuple, dict)):
            items = v.items() if isinstance(v, dict) else v
            emit("{" if isinstance(v, dict) else "[")
            for k, item in enumerate(items):
                if left[0] <= 0:
                    return
                if k:
                    emit(", ")
                if isinstance(v, dict):
                    walk(item[0])
                    emit(": ")
                    item = item[1]
                walk(item)
            emit("}" if isinstance(v, dict) else "]")
        else:
            emit(repr(v) if not isinstance(v, str) or len(v) <= limit else repr(v[:limit]))

    walk(x)
    text = "".join(parts)
    return text if left[0] > 0 else text[:limit] + "..."


def _kind(x) -> str:
    return {dict: "a mapping", list: "a list", str: "a string", type(None): "nothing"}.get(type(x), repr(x))


# ---------------------------------------------------------------- dataclasses from mappings


@dataclass(frozen=True)
class Rule:
    """Range and documentation of one field: ``gt``/``ge``/``lt``/``le`` bounds (numbers)."""

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    doc: str = ""


def spec(default: Any = dataclasses.MISSING, *, factory: Any = dataclasses.MISSING, doc: str = "",
         **bounds) -> Any:
    """A dataclass field with its ``Rule``: ``rate_hz: float = spec(50.0, gt=0, le=1000, doc="...")``."""
    return dataclasses.field(default=default, default_factory=factory,
                             metadata={"rule": Rule(doc=doc, **bounds)})


Rules = dict  # {dataclass: {field name: Rule}} for dataclasses whose fields carry no Rule


def _rule(f: dataclasses.Field, cls, rules: Rules | None) -> Rule:
    return (rules or {}).get(cls, {}).get(f.name) or f.metadata.get("rule") or Rule()


def _default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _fmt(x) -> str:
    return f"{x:g}" if _is_number(x) else repr(x)


class _Bad(Exception):
    """A value that does not fit its type (message without the field)."""


def _convert(tp, x, doc: LocatedYaml, fld: str, rules: Rules | None):
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return x
    if origin in (typing.Union, types.UnionType):
        if x is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _convert(inner[0], x, doc, fld, rules)
    if origin is Literal:
        if any(x == a and type(x) is type(a) for a in args):
            return x
        raise _Bad(f"must be one of {', '.join(map(repr, args))}, got {show(x)}")
    if dataclasses.is_dataclass(tp):
        return build(tp, x, doc, fld, rules)
    if tp is bool:
        if isinstance(x, bool):
            return x
        raise _Bad(f"must be true or false, got {show(x)}")
    if tp is int:
        if isinstance(x, int) and not isinstance(x, bool):
            return x
        raise _Bad(f"must be an integer, got {show(x)}")
    if tp is float:
        if not _is_number(x):
            raise _Bad(f"must be a number, got {show(x)}")
        if not math.isfinite(x):
            raise _Bad(f"must be a finite number, got {show(x)}")
        return float(x)
    if tp is str:
        if isinstance(x, str):
            return x
        raise _Bad(f"must be a string, got {show(x)}")
    if (origin is tuple or tp is tuple) and args and args[0] is str:
        if not (isinstance(x, (list, tuple)) and all(isinstance(v, str) for v in x)):
            raise _Bad(f"must be a list of strings, got {show(x)}")
        return tuple(x)
    if origin is tuple or tp is tuple:
        n = None if (not args or args[-1] is Ellipsis) else len(args)
        if not (isinstance(x, (list, tuple)) and all(_is_number(v) for v in x) and (n is None or len(x) == n)):
            raise _Bad(f"must be a list of {n or 'any number of'} numbers, got {show(x)}")
        if not all(math.isfinite(v) for v in x):
            raise _Bad(f"must be finite numbers, got {show(x)}")
        return tuple(float(v) for v in x)
    if origin is dict or tp is dict:
        if not isinstance(x, dict):
            raise _Bad(f"must be a mapping, got {_kind(x)}")
        for k, v in x.items():
            if not isinstance(k, str):
                raise _Bad(f"keys must be names, got {show(k)}")
            if not (v is None or isinstance(v, (str, bool)) or _is_number(v)):
                raise doc.error(f"{fld}.{k}", f"must be a number, string, true/false or null, got {_kind(v)}")
            if _is_number(v) and not math.isfinite(v):
                raise doc.error(f"{fld}.{k}", f"must be a finite number, got {show(v)}")
        return dict(x)
    raise TypeError(f"configfile: unsupported field type {tp!r} for {fld}")


def _check_range(rule: Rule, x) -> None:
    if not _is_number(x):
        return
    for bound, ok, word in ((rule.gt, lambda b: x > b, ">"), (rule.ge, lambda b: x >= b, ">="),
                            (rule.lt, lambda b: x < b, "<"), (rule.le, lambda b: x <= b, "<=")):
        if bound is not None and not ok(bound):
            raise _Bad(f"must be {word} {bound:g}, got {_fmt(x)}")


def build(cls, raw, doc: LocatedYaml, prefix: str = "", rules: Rules | None = None):
    """The frozen dataclass ``cls`` from the mapping ``raw`` (a section of ``doc`` at ``prefix``).

    ``None`` (an empty section) means all defaults. Raises ConfigError naming the first bad field.
    """
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise doc.error(prefix or DOCUMENT, f"must be a mapping, got {_kind(raw)}")
    hints = typing.get_type_hints(cls)
    known = [f.name for f in dataclasses.fields(cls) if f.init]
    for key in raw:
        if key not in known:
            raise doc.error(_join(prefix, key), f"unknown field (known: {', '.join(known)})")
    values = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        fld = _join(prefix, f.name)
        if f.name not in raw:
            if _default(f) is dataclasses.MISSING:
                raise doc.error(fld, "missing (required)")
            continue
        try:
            value = _convert(hints[f.name], raw[f.name], doc, fld, rules)
            _check_range(_rule(f, cls, rules), value)
        except _Bad as exc:
            raise doc.error(fld, str(exc)) from None
        values[f.name] = value
    return cls(**values)


def _join(prefix: str, key) -> str:
    return f"{prefix}.{key}" if prefix else str(key)


# ---------------------------------------------------------------- JSON Schema from the dataclasses


def _type_schema(tp, rules: Rules | None) -> dict:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return {}
    if origin in (typing.Union, types.UnionType):
        inner = _type_schema([a for a in args if a is not type(None)][0], rules)
        if "enum" in inner:
            return {"enum": [*inner["enum"], None]}
        t = inner.get("type")
        return {**inner, "type": [t, "null"]} if isinstance(t, str) else {"anyOf": [inner, {"type": "null"}]}
    if origin is Literal:
        return {"enum": list(args)}
    if dataclasses.is_dataclass(tp):
        return json_schema(tp, rules)
    simple = {bool: "boolean", int: "integer", float: "number", str: "string"}
    if tp in simple:
        return {"type": simple[tp]}
    if origin is tuple or tp is tuple:
        out: dict = {"type": "array", "items": {"type": "string" if args and args[0] is str else "number"}}
        if args and args[-1] is not Ellipsis:
            out.update(minItems=len(args), maxItems=len(args))
        return out
    if origin is dict or tp is dict:
        return {"type": "object", "additionalProperties": {"type": ["number", "string", "boolean", "null"]}}
    raise TypeError(f"configfile: unsupported field type {tp!r}")


def _json_value(x):
    if isinstance(x, tuple):
        return [_json_value(v) for v in x]
    if dataclasses.is_dataclass(x):
        return None
    return x


def json_schema(cls, rules: Rules | None = None) -> dict:
    """The JSON Schema (draft 2020-12 object) of the dataclass ``cls``, defaults and ranges included."""
    hints = typing.get_type_hints(cls)
    props, required = {}, []
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        rule = _rule(f, cls, rules)
        p = _type_schema(hints[f.name], rules)
        for name, key in (("gt", "exclusiveMinimum"), ("ge", "minimum"), ("lt", "exclusiveMaximum"), ("le", "maximum")):
            if getattr(rule, name) is not None:
                p[key] = getattr(rule, name)
        default = _default(f)
        if default is dataclasses.MISSING:
            required.append(f.name)
        elif not dataclasses.is_dataclass(default):
            p["default"] = _json_value(default)
        if rule.doc:
            p["description"] = rule.doc
        props[f.name] = p
    out: dict = {"type": "object", "additionalProperties": False}
    if required:
        out["required"] = required
    out["properties"] = props
    return out
