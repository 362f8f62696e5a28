"""Writing what a bring-up command found back into a cell's YAML, the way a person would edit it.

The file is changed in place by ruamel.yaml's round-trip mode, so its comments, key order and flow style
stay as the integrator wrote them; only the values named by dotted paths ("camera.T_base_cam",
"bins.pick.pose") change. The edited text must still load as a valid config (`cell.config.parse_config`,
passed in as `validate` so this package keeps importing nothing from `cell`), the unified diff is shown,
and the file is replaced atomically (fsync, rename) only after the operator says yes (`--yes` for
scripts; with no terminal to ask on and no `--yes`, nothing is written). The previous text is kept beside
it as `<name>.bak`, so a wrong calibration written back can be undone by hand.

Two editors of one file (a `teach` and a `gripper check` at once, or a person's editor) never lose each
other's change: the replace happens under an fcntl lock on the sidecar `.<name>.lock` (left in place:
removing a lock file races the next locker), and only if the file still holds the text the diff was made
from; otherwise `FileChanged` says so and nothing is written.
"""

from __future__ import annotations

import contextlib
import difflib
import fcntl
import io
import os
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from ruamel.yaml import YAML
from ruamel.yaml.comments import CommentedMap, CommentedSeq
from ruamel.yaml.util import load_yaml_guess_indent

from settings.errors import ConfigError
from settings.yaml_read import read_text

DIGITS = 6  # decimals written for floats: micrometres and microradians, more than any calibration resolves


class FileChanged(RuntimeError):
    """The file changed on disk between reading it and replacing it: nothing was written."""


def _read(path: Path) -> str | None:
    """The file's text (by the bounded reader: a config is small), or None where there is no file."""
    return read_text(path) if os.path.lexists(path) else None


@contextlib.contextmanager
def locked(path: Path):
    """Holds the exclusive lock of `path`'s sidecar `.<name>.lock` (made if absent) for the block: every writer
    through this module replaces the file under it."""
    with open(path.with_name(f".{path.name}.lock"), "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _plain(value: Any) -> Any:
    """numpy scalars and arrays, tuples and nested mappings as YAML-ready Python values (floats rounded)."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, bool) or value is None or isinstance(value, (int, str)):
        return value
    if isinstance(value, float):
        if not np.isfinite(value):
            raise ValueError(f"refusing to write a non-finite number ({value}) into a config")
        return round(value, DIGITS) + 0.0  # + 0.0: no "-0.0" in the file
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    raise TypeError(f"cannot write a {type(value).__name__} into a config")


def _flow(value: Any) -> Any:
    """New values in the compact style the shipped configs use: `{xyz: [..], rpy: [..]}`, `[0.3, 0.34, 0.12]`."""
    if isinstance(value, dict):
        m = CommentedMap((k, _flow(v)) for k, v in value.items())
        m.fa.set_flow_style()
        return m
    if isinstance(value, list):
        s = CommentedSeq(_flow(v) for v in value)
        s.fa.set_flow_style()
        return s
    return value


def _yaml(text: str = "") -> YAML:
    y = YAML()  # round-trip: comments, order and styles survive
    y.preserve_quotes = True
    y.width = 150
    mapping, sequence, offset = 2, 4, 2  # the shipped configs' block style; a file of its own keeps its own
    nested = [len(line) - len(line.lstrip(" ")) for line in text.splitlines()
              if line.startswith(" ") and line.strip() and not line.lstrip().startswith(("-", "#"))]
    if nested:
        mapping = min(nested)
    try:  # ruamel's guess of the block sequences' indent (None without any)
        _, seq, off = load_yaml_guess_indent(text)
    except Exception:  # noqa: BLE001 - the real load reports what is wrong with the file
        seq, off = None, None
    if seq is not None:
        sequence, offset = seq, off or 0
    y.indent(mapping=mapping, sequence=sequence, offset=offset)
    # `null` stays `null` (ruamel writes an empty value, which reads the same but not as the integrator wrote it)
    y.representer.add_representer(type(None), lambda r, _: r.represent_scalar("tag:yaml.org,2002:null", "null"))
    return y


def _set(doc: CommentedMap, dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    node = doc
    for i, k in enumerate(keys[:-1]):
        nxt = node.get(k)
        if nxt is None:
            nxt = CommentedMap()
            node[k] = nxt
        elif not isinstance(nxt, dict):
            raise ConfigError(f"{'.'.join(keys[:i + 1])}: is a {type(nxt).__name__}, cannot hold {keys[i + 1]!r}")
        node = nxt
    old = node.get(keys[-1])
    new = _flow(_plain(value))
    if isinstance(old, CommentedMap) and isinstance(new, CommentedMap) and not old.fa.flow_style():
        new.fa.set_block_style()  # a block mapping the integrator wrote stays a block mapping
    node[keys[-1]] = new


def edited_text(text: str, updates: Mapping[str, Any]) -> str:
    """`text` (a YAML document) with each dotted path in `updates` set to its value; the rest untouched."""
    y = _yaml(text)
    doc = y.load(text) if text.strip() else CommentedMap()
    if doc is None:
        doc = CommentedMap()
    if not isinstance(doc, dict):
        raise ConfigError("the config file does not hold a mapping at its top level")
    for dotted, value in updates.items():
        _set(doc, dotted, value)
    out = io.StringIO()
    y.dump(doc, out)
    return _realign_comments(text, out.getvalue())


def _realign_comments(old: str, new: str) -> str:
    """ruamel puts an edited value's end-of-line comment one space after it: put it back in the column the
    integrator aligned it to, where the new value leaves room."""
    a, b = old.splitlines(True), new.splitlines(True)
    for op, i1, i2, j1, j2 in difflib.SequenceMatcher(None, a, b, autojunk=False).get_opcodes():
        if op != "replace" or i2 - i1 != j2 - j1:
            continue
        for i, j in zip(range(i1, i2), range(j1, j2)):
            col, at = a[i].find(" #"), b[j].find(" #")  # the comments' "#" stand at col + 1 and at + 1
            if col <= 0 or at <= 0:
                continue
            head, comment = b[j][:at].rstrip(), b[j][at:].lstrip(" ")
            if len(head) < col + 1 and comment == a[i][col + 1:]:
                b[j] = head.ljust(col + 1) + comment
    return "".join(b)


def diff(old: str, new: str, path: str | Path) -> str:
    return "".join(difflib.unified_diff(old.splitlines(True), new.splitlines(True), f"{path} (now)",
                                        f"{path} (proposed)"))


def write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    try:
        os.chmod(tmp, path.stat().st_mode & 0o7777)
    except FileNotFoundError:
        pass
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def replace_text(path: Path, new: str, read: str | None) -> None:
    """Replaces `path` with `new`, keeping its previous text as `<name>.bak`, provided it still holds `read` (None:
    no file), under the sidecar lock; FileChanged (nothing written) where another editor wrote it since."""
    with locked(path):
        if _read(path) != read:  # another editor wrote it since: writing now would undo their change
            raise FileChanged(f"{path} changed on disk since it was read: run again (nothing written)")
        if read:
            write_text_atomic(path.with_name(path.name + ".bak"), read)
        write_text_atomic(path, new)


def write_updates(path: str | Path, updates: Mapping[str, Any], *, yes: bool = False,
                  validate: Callable[[str], Any] | None = None, ask: Callable[[str], str] | None = None,
                  out: Callable[[str], None] = print, interactive: bool | None = None) -> bool:
    """Shows the diff that setting `updates` makes to the config at `path` and, once the operator agrees (or
    with `yes`), writes it. `validate(text)` must accept the edited text (raise ConfigError otherwise): a
    change that makes the config invalid is never written. Returns whether the file was written."""
    path = Path(path)
    read = _read(path)
    old = read or ""
    new = edited_text(old, updates)
    if validate is not None:
        validate(new)
    if new == old:
        out(f"{path}: already up to date, nothing to write")
        return False
    out(diff(old, new, path).rstrip("\n"))
    if not yes:
        if interactive is None:
            interactive = sys.stdin.isatty()
        if not interactive:
            out(f"{path}: not written (no terminal to confirm on; pass --yes to write it)")
            return False
        answer = (ask or input)(f"write these changes to {path}? [y/N] ").strip().lower()
        if answer not in ("y", "yes"):
            out(f"{path}: not written")
            return False
    replace_text(path, new, read)
    out(f"{path}: written" + (f" (the previous version is {path.name}.bak)" if old else ""))
    return True
