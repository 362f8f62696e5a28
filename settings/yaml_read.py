"""The one bounded reader of the YAML files a person writes: cell configs, item libraries, training settings.

Hostile or unlucky files are refused before they cost anything, each with a one-line `ConfigError` naming
the file: only a regular file is opened (a FIFO would block for good, `/dev/zero` never ends, `/dev/urandom`
is not text), at most `MAX_CONFIG_BYTES` are read, UTF-8 text only, no anchors or aliases (the "billion
laughs"), nesting at most `MAX_YAML_DEPTH` levels, integer literals of at most `MAX_INT_DIGITS` digits, no
duplicate keys.

Scalars are read by YAML 1.2's core schema, not PyYAML's YAML 1.1: `1:30` is the string "1:30" (not 90
minutes in base 60), `yes`/`on` are strings (only true/false are booleans), `0777` is 777, `1e-3` is a
number, and nothing becomes a date. The round-trip editor (settings.yaml_edit, ruamel) reads YAML 1.2 too, so
a value means the same to both.
"""

from __future__ import annotations

import math
import os
import re
import stat
from pathlib import Path
from typing import Any

import yaml

from settings.errors import ConfigError

MAX_CONFIG_BYTES = 1 << 20  # 1 MiB: a config is a few KB; anything bigger is not parsed at all
MAX_YAML_DEPTH = 32  # nesting levels (a config needs 6); deeper files are refused before they recurse
MAX_INT_DIGITS = 40  # longer integer literals are refused before Python converts them

_INT = re.compile(r"^(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)$")
_FLOAT = re.compile(r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?|[-+]?\.(?:inf|Inf|INF)"
                    r"|\.(?:nan|NaN|NAN))$")
_BOOL = re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$")
_NULL = re.compile(r"^(?:~|null|Null|NULL|)$")


class _StrictLoader(yaml.SafeLoader):
    """yaml.SafeLoader with YAML 1.2's core schema, refusing what a config never needs and an attacker would
    use: anchors and aliases (an alias bomb expands a few hundred bytes into billions of nodes), nesting deeper
    than MAX_YAML_DEPTH (PyYAML composes recursively), integer literals too long to convert cheaply, and
    duplicate keys (the second silently replaced the first)."""

    yaml_implicit_resolvers: dict = {}  # the core schema's, below (SafeLoader's are YAML 1.1's)

    def __init__(self, stream):
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent, index):
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent):
            raise yaml.composer.ComposerError(None, None, f"aliases (*{event.anchor}) are not allowed in a config",
                                              event.start_mark)
        if getattr(event, "anchor", None) is not None:
            raise yaml.composer.ComposerError(None, None, f"anchors (&{event.anchor}) are not allowed in a config",
                                              event.start_mark)
        self._depth += 1
        try:
            if self._depth > MAX_YAML_DEPTH:
                raise yaml.composer.ComposerError(None, None, f"nested more than {MAX_YAML_DEPTH} levels deep",
                                                  event.start_mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_core_int(self, node):
        value = self.construct_scalar(node)
        digits = sum(c.isdigit() for c in value)
        if digits > MAX_INT_DIGITS:
            raise yaml.constructor.ConstructorError(None, None, f"an integer of {digits} digits is too long "
                                                    f"(at most {MAX_INT_DIGITS})", node.start_mark)
        return int(value, 0) if value[:2] in ("0o", "0x") else int(value, 10)

    def construct_core_float(self, node):
        value = self.construct_scalar(node)
        special = value.lower().lstrip("+")
        if special in (".inf", "-.inf", ".nan"):
            return {".inf": math.inf, "-.inf": -math.inf, ".nan": math.nan}[special]
        return float(value)

    def construct_core_bool(self, node):
        return self.construct_scalar(node).lower() == "true"

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen: set = set()
            for key_node, _ in node.value:
                if isinstance(key_node, yaml.ScalarNode):
                    key = (key_node.tag, key_node.value)
                    if key in seen:
                        raise yaml.constructor.ConstructorError(
                            None, None, f"duplicate key {key_node.value!r}", key_node.start_mark)
                    seen.add(key)
        return super().construct_mapping(node, deep)


for _tag, _pattern, _first in (("bool", _BOOL, "tTfF"), ("null", _NULL, ["~", "n", "N", ""]),
                               ("int", _INT, "-+0123456789"), ("float", _FLOAT, "-+0123456789.")):
    _StrictLoader.add_implicit_resolver(f"tag:yaml.org,2002:{_tag}", _pattern, list(_first))
_StrictLoader.add_constructor("tag:yaml.org,2002:int", _StrictLoader.construct_core_int)
_StrictLoader.add_constructor("tag:yaml.org,2002:float", _StrictLoader.construct_core_float)
_StrictLoader.add_constructor("tag:yaml.org,2002:bool", _StrictLoader.construct_core_bool)
_StrictLoader.add_constructor("tag:yaml.org,2002:timestamp", None)  # an explicit !!timestamp is an error too


def one_line(text: Any) -> str:
    return " ".join(str(text).split())


def _read_regular(path: Path, what: str) -> bytes:
    """At most MAX_CONFIG_BYTES + 1 bytes of a regular file (following symlinks); anything else is refused
    before a byte is read: O_NONBLOCK makes opening a FIFO return at once, fstat then says what it is."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such {what}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror or exc})") from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kind = ("a directory" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode)
                    else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode)
                    else "a socket" if stat.S_ISSOCK(mode) else "a special file")
            article = "an" if what[:1] in "aeiou" else "a"
            raise ConfigError(f"{path}: cannot read {kind} as {article} {what} (only regular files are read)")
        with os.fdopen(fd, "rb", closefd=False) as f:
            return f.read(MAX_CONFIG_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror or exc})") from None
    finally:
        os.close(fd)


def parse_yaml(text: str, source: str | Path, what: str = "config file") -> Any:
    """YAML text a person wrote, parsed as `read_yaml` parses a file (its size is the caller's to bound)."""
    try:
        loader = _StrictLoader(text)
        try:
            return loader.get_single_data()
        finally:
            loader.dispose()
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        why = ": ".join(str(part) for part in (exc.context, exc.problem) if part) or str(exc)
        raise ConfigError(f"{source}: not valid YAML{where}: {one_line(why)}") from None
    except yaml.reader.ReaderError as exc:
        char = f"#x{exc.character:04x}" if isinstance(exc.character, int) else repr(exc.character)
        raise ConfigError(f"{source}: not a text {what} (unacceptable character {char} at position "
                          f"{exc.position})") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: not valid YAML: {one_line(exc)}") from None
    except RecursionError:
        raise ConfigError(f"{source}: nested too deeply to parse") from None
    except (ValueError, TypeError, OverflowError) as exc:  # a constructor's conversion
        raise ConfigError(f"{source}: not valid YAML: {one_line(exc)}") from None


def read_text(path: str | Path, what: str = "config file") -> str:
    """A text file a person wrote, bounded as `read_yaml` bounds it (a regular file, MAX_CONFIG_BYTES, UTF-8)."""
    path = Path(path)
    raw = _read_regular(path, what)
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{path}: larger than the {MAX_CONFIG_BYTES / 2**20:g} MiB size limit for a {what} "
                          f"(settings.yaml_read.MAX_CONFIG_BYTES): not parsed")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a text {what} (invalid UTF-8 at byte {exc.start})") from None


def read_yaml(path: str | Path, what: str = "config file") -> Any:
    """Parse a YAML file written by a person, with bounded cost (see the module's docstring). Every failure
    is a one-line ConfigError naming the file; `what` says what the file was meant to be."""
    return parse_yaml(read_text(path, what), Path(path), what)


def parse_set(items: list[str] | None, example: str = "epochs=5") -> dict[str, Any]:
    """`--set KEY=VALUE` items (every command's one parser) as a dict: each value read as a YAML scalar or
    flow value by `parse_yaml` (3e-3, true, null, [1, 2], a path; what json.dumps writes reads back the same),
    an empty value as None. A ConfigError names an item without `=` or a key, or a value that is not YAML."""
    out = {}
    for item in items or []:
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. --set {example}")
        out[key.strip()] = parse_yaml(value, f"--set {key.strip()}") if value.strip() else None
    return out
