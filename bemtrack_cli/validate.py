"""Config-file validation helpers shared by the config and suite parsers: a YAML loader that
refuses duplicate keys and reads ``1e6`` as a number, a :class:`Section` reader that records every
problem as ``dotted.key: message`` instead of stopping at the first, and small value checks.
"""

from __future__ import annotations

import difflib
import math
import numbers
import os
import re
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from .errors import ConfigError

#: Values a config document may expand to through YAML aliases (a "billion laughs" document is
#: small on disk and astronomically large once expanded).
MAX_YAML_VALUES = 1_000_000

#: Largest config or suite file read, bytes (a config is a few kB; this also bounds /dev/zero).
MAX_YAML_BYTES = 10 * 2**20


class Loader(yaml.SafeLoader):
    """SafeLoader that reads ``1e6`` as a float (YAML 1.2), refuses duplicate keys and documents
    that expand to more than :data:`MAX_YAML_VALUES` values through aliases.

    PyYAML follows YAML 1.1, where ``1e6`` (no dot) is a *string*; users write it for E.
    Duplicate keys would otherwise silently keep the last value.
    """

    def compose_document(self):
        node = super().compose_document()
        if _expanded_size(node, MAX_YAML_VALUES) > MAX_YAML_VALUES:
            raise _TooManyValues(
                None, None, f"the document expands to more than {MAX_YAML_VALUES:,} values through "
                "aliases (&anchor / *alias); write the values out or use fewer nested aliases",
                node.start_mark)
        return node

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            if not isinstance(key_node, yaml.ScalarNode) or key_node.tag.endswith(":merge"):
                continue
            key = self.construct_object(key_node, deep=True)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    "while constructing a mapping", node.start_mark,
                    f"found duplicate key {key!r}", key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


class _TooManyValues(yaml.composer.ComposerError):
    """A document refused for its expanded size, not for its syntax."""


def _expanded_size(root: yaml.Node, limit: int) -> int:
    """How many nodes ``root`` stands for with every alias expanded, counted over the distinct
    nodes only (memoised), and stopping once past ``limit``."""
    sizes: dict[int, int] = {}
    stack = [(root, False)]
    while stack:
        node, children_done = stack.pop()
        if id(node) in sizes:
            continue
        children = ([child for pair in node.value for child in pair] if isinstance(node, yaml.MappingNode)
                    else node.value if isinstance(node, yaml.SequenceNode) else [])
        if children_done or not children:
            sizes[id(node)] = min(limit + 1, 1 + sum(sizes.get(id(c), 0) for c in children))
            continue
        stack.append((node, True))
        stack.extend((child, False) for child in children if id(child) not in sizes)
    return sizes[id(root)]


Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."))


def read_yaml(path: Path, source: str) -> Any:
    try:
        if path.exists() and not path.is_dir() and not path.is_file():
            raise ConfigError(source, ["not a regular file (a device or a pipe); give a YAML file"])
        with open(path, "rb") as fh:
            data = fh.read(MAX_YAML_BYTES + 1)
        if len(data) > MAX_YAML_BYTES:
            raise ConfigError(source, [f"larger than {MAX_YAML_BYTES // 2**20} MB; a config is a few "
                                       "kB of YAML (put long point lists in template.contour_file)"])
        text = data.decode("utf-8")
    except FileNotFoundError:
        raise ConfigError(source, ["config file not found"]) from None
    except IsADirectoryError:
        raise ConfigError(source, ["is a directory, not a config file"]) from None
    except UnicodeDecodeError:
        raise ConfigError(source, ["not a UTF-8 text file"]) from None
    except OSError as exc:
        raise ConfigError(source, [f"cannot read config file ({exc.strerror or exc})"]) from None
    try:
        return yaml.load(text, Loader=Loader)
    except _TooManyValues as exc:
        raise ConfigError(source, [str(exc.problem)]) from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"{source}:{mark.line + 1}:{mark.column + 1}" if mark else source
        problem = exc.problem or exc.context or "invalid YAML"
        raise ConfigError(source, [f"{where}: YAML syntax error: {problem}"]) from None
    except yaml.YAMLError as exc:
        raise ConfigError(source, [f"{source}: YAML syntax error: {exc}"]) from None


MISSING = object()   # key absent: use the default


INVALID = object()   # key present but wrong (a problem was recorded); never reaches a user


Check = Callable[[float], "str | None"]   # returns "must be ..." or None when the value is fine


class Section:
    """One mapping of the config; reads typed values and records ``dotted.key: message``."""

    def __init__(self, problems: list[str], name: str, raw: Any, known: Sequence[str]):
        self.problems = problems
        self.name = name
        # A section that is not a mapping is one problem, not one per required key in it.
        self.broken = raw is not None and not isinstance(raw, Mapping)
        self.raw = self._as_mapping(raw)
        for key in self.raw:
            if key not in known:
                self.problem(key, "unknown key" + did_you_mean(key, known))

    def _as_mapping(self, raw: Any) -> dict:
        if raw is None:                     # `init:` with nothing under it
            return {}
        if isinstance(raw, Mapping):
            return dict(raw)
        self.problems.append(f"{self.name}: expected a mapping of keys, got {show(raw)}")
        return {}

    def sub(self, name: str, known: Sequence[str]) -> Section:
        return Section(self.problems, self.key_path(name), self.raw.get(name), known)

    def key_path(self, key: Any) -> str:
        return f"{self.name}.{key}" if self.name else str(key)

    def problem(self, key: Any, message: str) -> None:
        self.problems.append(f"{self.key_path(key)}: {message}")

    def section_problem(self, message: str) -> None:
        self.problems.append(f"{self.name}: {message}")

    def present(self, key: str) -> Any:
        """The raw value, or MISSING; an explicit null counts as absent here."""
        value = self.raw.get(key)
        return MISSING if value is None else value

    def _lookup(self, key: str, required: str | None) -> Any:
        if key in self.raw:
            return self.raw[key]
        if required and self.broken:
            return INVALID
        if required:
            self.problem(key, f"required ({required})")
            return INVALID
        return MISSING

    def _checked(self, key: str, value: Any, raw: Any, check: Check | None) -> Any:
        message = check(value) if check else None
        if message:
            self.problem(key, f"{message}, got {show(raw)}")
            return INVALID
        return value

    def number(self, key: str, default: Any = MISSING, *, required: str | None = None,
               check: Check | None = None, nullable: bool = False) -> Any:
        return self._scalar(key, default, required, check, nullable, as_number, "a number")

    def integer(self, key: str, default: Any = MISSING, *, required: str | None = None,
                check: Check | None = None, nullable: bool = False) -> Any:
        return self._scalar(key, default, required, check, nullable, as_integer, "an integer")

    def _scalar(self, key: str, default: Any, required: str | None, check: Check | None,
                nullable: bool, convert: Callable[[Any], Any], expected: str) -> Any:
        """A number read with ``convert`` (None when the raw value is not one), finite, checked."""
        raw = self._lookup(key, required)
        if raw is MISSING or raw is INVALID:
            return default if raw is MISSING else raw
        if raw is None and nullable:
            return None
        value = convert(raw)
        if value is None:
            self.problem(key, f"expected {expected}, got {show(raw)}")
            return INVALID
        if not math.isfinite(value):
            self.problem(key, f"expected a finite number, got {show(raw)}")
            return INVALID
        return self._checked(key, value, raw, check)

    def choice(self, key: str, default: str, options: Sequence[str]) -> Any:
        raw = self._lookup(key, None)
        if raw is MISSING:
            return default
        if isinstance(raw, str) and raw in options:
            return raw
        listed = ", ".join(repr(option) for option in options)
        hint = did_you_mean(raw, options) if isinstance(raw, str) else ""
        self.problem(key, f"must be one of {listed}, got {show(raw)}{hint}")
        return INVALID

    def boolean(self, key: str, default: bool) -> Any:
        raw = self._lookup(key, None)
        if raw is MISSING:
            return default
        if isinstance(raw, bool):
            return raw
        self.problem(key, f"expected true or false, got {show(raw)}")
        return INVALID

    def path(self, key: str, base_dir: Path) -> Any:
        """An optional file path, resolved against ``base_dir`` (existence not checked)."""
        raw = self._lookup(key, None)
        if raw is MISSING or raw is None:
            return None
        if not isinstance(raw, str) or not raw.strip():
            self.problem(key, f"expected a file path, got {show(raw)}")
            return INVALID
        return resolve(base_dir, raw)


def resolve(base_dir: Path, path: str) -> str:
    expanded = Path(path).expanduser()
    return os.path.abspath(expanded if expanded.is_absolute() else base_dir / expanded)


def as_number(raw: Any) -> float | None:
    # bool is a subclass of int, but `E: true` is a mistake, not 1 Pa.
    if isinstance(raw, bool) or not isinstance(raw, numbers.Real):
        return None
    return float(raw)


def as_integer(raw: Any) -> int | None:
    if isinstance(raw, bool):
        return None
    if isinstance(raw, numbers.Integral):
        return int(raw)
    if isinstance(raw, float) and raw.is_integer():      # `nodes: 90.0` is still 90
        return int(raw)
    return None


def did_you_mean(word: Any, options: Sequence[str]) -> str:
    matches = difflib.get_close_matches(str(word), list(options), n=1)
    return f" (did you mean {matches[0]!r}?)" if matches else ""


def show(value: Any) -> str:
    """A value as the user wrote it (YAML spelling for true/false/null, short)."""
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif value is None:
        text = "null"
    elif isinstance(value, float) and value.is_integer() and abs(value) < 1e15:
        text = str(int(value))
    else:
        text = short_repr(value, 61)
    return text if len(text) <= 60 else text[:57] + "..."


def short_repr(value: Any, limit: int) -> str:
    """``repr(value)``, or its first ``limit``-odd characters, built piece by piece: never the
    whole text of a huge nested value (a YAML alias bomb is billions of items once expanded)."""
    pieces: list[str] = []
    size = 0

    def emit(text: str) -> bool:
        nonlocal size
        pieces.append(text)
        size += len(text)
        return size < limit

    def walk(item: Any) -> bool:
        if isinstance(item, (list, tuple, Mapping)):
            opening, closing = ("{", "}") if isinstance(item, Mapping) else \
                ("[", "]") if isinstance(item, list) else ("(", ")")
            if not emit(opening):
                return False
            for k, element in enumerate(item.items() if isinstance(item, Mapping) else item):
                if k and not emit(", "):
                    return False
                if isinstance(item, Mapping):
                    if not (walk(element[0]) and emit(": ") and walk(element[1])):
                        return False
                elif not walk(element):
                    return False
            return emit(closing)
        return emit(repr(item) if not isinstance(item, str) or len(item) <= limit
                    else repr(item[:limit]))
    walk(value)
    return "".join(pieces)


def type_name(value: Any) -> str:
    names = {list: "a list", str: "a string", int: "a number", float: "a number", bool: "a boolean"}
    return names.get(type(value), type(value).__name__)


def greater(bound: float) -> Check:
    return lambda v: None if v > bound else f"must be > {show(bound)}"


def at_least(bound: float) -> Check:
    return lambda v: None if v >= bound else f"must be >= {show(bound)}"


def open_interval(low: float, high: float) -> Check:
    return lambda v: None if low < v < high else f"must be in ({show(low)}, {show(high)})"


def open_closed(low: float, high: float) -> Check:
    return lambda v: None if low < v <= high else f"must be in ({show(low)}, {show(high)}]"


def closed_interval(low: float, high: float) -> Check:
    return lambda v: None if low <= v <= high else f"must be in [{show(low)}, {show(high)}]"


def integer_range(low: int, high: int) -> Check:
    return lambda v: None if low <= v <= high else f"must be in {low}..{high}"


def number_pair(item: Any) -> tuple[float, float] | None:
    if not isinstance(item, (list, tuple)) or len(item) != 2:
        return None
    pair = tuple(as_number(v) for v in item)
    if any(v is None or not math.isfinite(v) for v in pair):
        return None
    return pair


def integer_pair(item: Any) -> tuple[int, int] | None:
    if not isinstance(item, (list, tuple)) or len(item) != 2:
        return None
    pair = tuple(as_integer(v) for v in item)
    return None if any(v is None for v in pair) else pair
