"""The one style of coperc's config validation, shared by scenario, training and model configs.

Every problem names where it is and what was expected: `FILE: KEY.PATH: expected WHAT, got VALUE`
(`expected`), or `FILE: KEY.PATH: what is wrong` when no single value is at fault. Key paths join
with dots (`key_path`); list items are `KEY[i]`. YAML files are read by `read_yaml`, whose
every failure (missing file, malformed YAML, not UTF-8, a key given twice) is an error of the
caller's class naming the file.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import yaml


def key_path(parent: str, key: object) -> str:
    """`parent.key`, or `key` alone at the top level (`parent` empty)."""
    return f"{parent}.{key}" if parent else str(key)


def expected(where: str, what: str, got: Any) -> str:
    """The message of a bad value: `WHERE: expected WHAT, got VALUE` (the value as repr).

    A number that YAML read as text (PyYAML takes `1e-6` for a string: its floats need a dot)
    gets a hint saying how to write it.
    """
    hint = ""
    if isinstance(got, str):
        try:
            float(got)
            hint = f" (YAML read it as text; write it with a dot, as {float(got)!r} or 1.0e-6)"
        except ValueError:
            pass
    return f"{where}: expected {what}, got {got!r}{hint}"


def fits_type(value: Any, default: Any) -> bool:
    """Whether a config value has the type of its field's default: an int stands for a float, a
    list and a tuple for each other (YAML has only lists), and a bool only for a bool."""
    wanted = type(default)
    kinds = (tuple, list) if wanted in (tuple, list) else wanted
    ok = isinstance(value, kinds) or (wanted is float and isinstance(value, int))
    return ok and isinstance(value, bool) == (wanted is bool)


def unknown_keys(keys: Sequence[str], known: Iterable[str]) -> str:
    """The message of keys outside the schema, each named by its key path, and the known ones."""
    noun = "unknown key" if len(keys) == 1 else "unknown keys"
    return f"{', '.join(keys)}: {noun}; expected one of {', '.join(sorted(known))}"


def bounds_text(lo: float | None, hi: float | None, lo_open: bool = False) -> str:
    """The interval `[lo, hi]` (or `(lo, hi]` when `lo_open`) as messages write it."""
    return f"{'(' if lo_open else '['}{lo}, {hi}]"


def out_of_bounds(value: float, lo: float | None, hi: float | None, lo_open: bool = False) -> bool:
    """Whether `value` lies outside the bounds (inclusive, the lower one open when `lo_open`);
    a bound of None is no bound."""
    below = lo is not None and (value <= lo if lo_open else value < lo)
    return below or (hi is not None and value > hi)


class _DuplicateKey(yaml.YAMLError):
    """A key given twice in one mapping; `where` is its key path."""

    def __init__(self, where: str, line: int, first_line: int) -> None:
        super().__init__(f"{where}: duplicate key at line {line} (first at line {first_line}); "
                         f"expected each key once")


class _UniqueKeyLoader(yaml.SafeLoader):
    """yaml's SafeLoader, except that a key given twice in one mapping is an error naming its key
    path and both lines (SafeLoader silently keeps the last one)."""

    def construct_document(self, node: yaml.Node) -> Any:
        self._root = node
        return super().construct_document(node)

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        if isinstance(node, yaml.MappingNode):
            first_line: dict[Any, int] = {}
            for key_node, _ in node.value:  # the node's own keys; `<<` merges may be overridden
                if not isinstance(key_node, yaml.ScalarNode) or key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node)
                line = key_node.start_mark.line + 1
                if key in first_line:
                    raise _DuplicateKey(key_path(_node_path(self._root, node, "") or "", key), line,
                                        first_line[key])
                first_line[key] = line
        return super().construct_mapping(node, deep=deep)


def _node_path(at: yaml.Node, target: yaml.Node, path: str, seen: set[int] | None = None) -> str | None:
    """The key path ('' for the document) of node `target` under node `at`, or None if absent."""
    seen = set() if seen is None else seen
    if at is target:
        return path
    if id(at) in seen:
        return None
    seen.add(id(at))
    if isinstance(at, yaml.MappingNode):
        children = [(key_path(path, k.value), v) for k, v in at.value]
    elif isinstance(at, yaml.SequenceNode):
        children = [(f"{path}[{i}]", v) for i, v in enumerate(at.value)]
    else:
        return None
    for child_path, child in children:
        found = _node_path(child, target, child_path, seen)
        if found is not None:
            return found
    return None


def read_yaml(path: Path, error: type[Exception], *, missing: str, unique_keys: bool = False) -> Any:
    """The YAML document of file `path` (None when it is empty).

    Every problem raises `error` (the caller's CopercError) with a message `PATH: ...`: `missing`
    when there is no such file, the line and column of malformed YAML, a file that is not UTF-8
    text and, with `unique_keys`, a key given twice in one mapping.
    """
    if not path.is_file():
        raise error(f"{path}: {missing}")
    try:
        return yaml.load(path.read_text(encoding="utf-8"), Loader=_UniqueKeyLoader if unique_keys else yaml.SafeLoader)
    except _DuplicateKey as exc:
        raise error(f"{path}: {exc}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise error(f"{path}: malformed YAML{at}: {problem}") from None
    except UnicodeDecodeError:
        raise error(f"{path}: not a UTF-8 text file") from None
