"""Tuning files: TOML with one table per controller name, values = that controller's Config fields.

Example::

    # [pid] made by: exoassist tune --controller pid ...
    [pid]
    kp = 2.5
    ki = 40.0

Every table is checked when the file is loaded (unknown controller, unknown field, value out
of range), so a bad file is refused before anything runs.  The project ships tuned defaults in
``models/tuning.toml`` (:data:`DEFAULT_TUNING_PATH`); without that file the controllers' own
defaults apply.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ..control.base import ControllerError, controller_class

#: The shipped tuned defaults (made by ``exoassist tune``; see the comments inside).
DEFAULT_TUNING_PATH = Path(__file__).resolve().parents[3] / "models" / "tuning.toml"

Tuning = dict[str, dict[str, Any]]

_HEADER = re.compile(r"^\s*\[\s*([A-Za-z0-9_-]+)\s*\]\s*(#.*)?$")


class TuningError(ValueError):
    """A tuning file that cannot be used; the message names the table and field."""


def validate_tuning(doc: Mapping[str, Any], source: str = "tuning") -> Tuning:
    """Check each table against its controller's Config; return plain dicts."""
    out: Tuning = {}
    for name, table in doc.items():
        if not isinstance(table, dict):
            raise TuningError(f"{source}: top-level key {name!r} must be a [controller] table")
        try:
            controller_class(name).Config.from_mapping(table)
        except ControllerError as exc:
            raise TuningError(f"{source}: [{name}] {exc}") from None
        except TypeError as exc:  # a Config whose constructor refuses the combination
            raise TuningError(f"{source}: [{name}] {exc}") from None
        out[name] = dict(table)
    return out


def load_tuning(path: str | Path) -> Tuning:
    """Load and check a tuning TOML file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise TuningError(f"cannot read {p}: {exc}") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise TuningError(f"{p} is not valid TOML: {exc}") from None
    return validate_tuning(doc, str(p))


def default_tuning() -> Tuning:
    """The shipped ``models/tuning.toml`` if present, else {} (controller defaults)."""
    return load_tuning(DEFAULT_TUNING_PATH) if DEFAULT_TUNING_PATH.is_file() else {}


def toml_value(v: Any) -> str:
    """A TOML literal for a bool, int, finite float or str."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise TuningError(f"cannot write a non-finite value {v}")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    raise TuningError(f"cannot write a value of type {type(v).__name__}")


def table_text(name: str, values: Mapping[str, Any], comments: Sequence[str] = ()) -> str:
    """One ``[name]`` block: its comment lines, the header and ``key = value`` lines."""
    lines = [f"# {c}" if c else "#" for c in comments]
    lines.append(f"[{name}]")
    lines += [f"{k} = {toml_value(v)}" for k, v in values.items()]
    return "\n".join(lines) + "\n"


def split_blocks(text: str) -> tuple[str, dict[str, str]]:
    """Split a tuning file's text into its preamble and one text block per table.

    A table's block is the run of comment lines directly above its header, the header,
    and everything up to the next block.
    """
    lines = text.splitlines(keepends=True)
    starts: list[tuple[int, str]] = []
    for i, line in enumerate(lines):
        m = _HEADER.match(line)
        if m:
            j = i
            while j > 0 and lines[j - 1].lstrip().startswith("#") and (not starts or j - 1 > starts[-1][0]):
                j -= 1
            starts.append((j, m.group(1)))
    if not starts:
        return text, {}
    preamble = "".join(lines[: starts[0][0]])
    blocks: dict[str, str] = {}
    for n, (s, name) in enumerate(starts):
        end = starts[n + 1][0] if n + 1 < len(starts) else len(lines)
        blocks[name] = "".join(lines[s:end]).rstrip("\n") + "\n"
    return preamble, blocks


def merged_text(existing: str | None, name: str, values: Mapping[str, Any], comments: Sequence[str],
                preamble: str = "") -> str:
    """The text of a tuning file with table ``name`` replaced (or added), other tables kept verbatim."""
    pre, blocks = split_blocks(existing) if existing else (preamble, {})
    if not pre.strip():
        pre = preamble
    blocks[name] = table_text(name, values, comments)
    parts = [pre.rstrip("\n") + "\n\n"] if pre.strip() else []
    parts += [blocks[k] + "\n" for k in blocks]
    text = "".join(parts).rstrip("\n") + "\n"
    tomllib.loads(text)  # never write a file we could not read back
    return text
