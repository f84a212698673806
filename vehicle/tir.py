"""Strict reader for MDI / Adams tyre property files (`.tir`, TeimOrbit format).

Format handled (as in `vehicle/data/*.tir`):

* `[SECTION]` headers; every `KEY = value` line belongs to the section above it.
* `$` and `!` start a comment anywhere outside a quoted string (whole-line comments
  such as `$----units` or `!CONTACT_MODEL = ...` included).
* Values are numbers (`4`, `-0.079328`, `1.75e+005`, `.5`) stored as `float`, or
  single-quoted strings (`'PAC2002'`) stored as `str` without the quotes.
* Table sections: a section whose first line is a `{col1 col2 ...}` header, followed by
  rows of bare numbers (e.g. `[SHAPE]` with `{radial width}`). They are stored in
  `TirFile.tables`, not in `TirFile.sections`.
* LF, CRLF or CR line ends, even mixed within one file (mf_185_80R14.tir mixes LF and CRLF).

Everything else is an error: `TirError` (a `ValueError`) whose message reads
`<file>:<line>: <KEY>: <what>` (or `<file>:<line>: <what>` when the line has no key),
e.g. `mf.tir:57: PCX1: not a number: 'abc'`. A duplicate key within a section, a duplicate
section, a key before the first section, an unquoted non-number, an unterminated string
and a line that is neither a header, an assignment nor a table row are all rejected.

`read_tir(path)` returns a `TirFile`; `TirFile.get(key)` finds a coefficient in whichever
section holds it (PAC2002 coefficient names are unique across sections) and raises
`TirKeyError` (a `TirError` and a `KeyError`) naming the file and the key when it is absent.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["TirError", "TirKeyError", "TirTable", "TirFile", "read_tir", "parse_tir"]


class TirError(ValueError):
    """A `.tir` file is malformed or lacks a value; the message names file, line and key."""


class TirKeyError(TirError, KeyError):
    """A requested key is not in the file (also a KeyError, so `except KeyError` works)."""

    def __str__(self) -> str:  # KeyError would repr() the message; keep it readable
        return str(self.args[0]) if self.args else ""


_SECTION_RE = re.compile(r"\[([A-Za-z_][A-Za-z0-9_]*)\]")
_KEY_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_NUMBER_RE = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_TABLE_HEADER_RE = re.compile(r"\{([^{}]*)\}")
_LINE_END_RE = re.compile(r"\r\n|\r|\n")  # LF, CRLF (even mixed) or CR; nothing else


@dataclass(frozen=True)
class TirTable:
    """A table block: column names from the `{...}` header and the numeric rows."""

    columns: tuple[str, ...]
    rows: list[tuple[float, ...]]
    line: int  # line number of the section header


@dataclass
class TirFile:
    path: Path
    sections: dict[str, dict[str, float | str]] = field(default_factory=dict)
    tables: dict[str, TirTable] = field(default_factory=dict)
    # (section, key) -> line number, for error messages of later consumers
    lines: dict[tuple[str, str], int] = field(default_factory=dict)
    # section (or table) name -> line number of its [HEADER]
    section_lines: dict[str, int] = field(default_factory=dict)

    def _where(self, key: str) -> list[str]:
        return [sec for sec, table in self.sections.items() if key in table]

    def __contains__(self, key: object) -> bool:
        return isinstance(key, str) and bool(self._where(key))

    def has(self, key: str) -> bool:
        return key in self

    def line_of(self, key: str) -> int:
        """Line number of `key` (0 if absent)."""
        for sec in self._where(key):
            return self.lines[(sec, key)]
        return 0

    def get(self, key: str, section: str | None = None) -> float | str:
        """Value of `key`, searched in every section (or only in `section`)."""
        if section is not None:
            table = self.sections.get(section)
            if table is None:
                raise TirKeyError(f"{self.path}: [{section}]: no such section (looking for {key})")
            if key not in table:
                raise TirKeyError(f"{self.path}: {key}: not in section [{section}]")
            return table[key]
        found = self._where(key)
        if not found:
            raise TirKeyError(f"{self.path}: {key}: missing from the tyre file")
        if len(found) > 1:
            where = ", ".join(f"[{s}] line {self.lines[(s, key)]}" for s in found)
            raise TirError(f"{self.path}: {key}: ambiguous, defined in {where}; pass section=")
        return self.sections[found[0]][key]

    def number(self, key: str) -> float:
        """`get(key)` that must be a number."""
        value = self.get(key)
        if not isinstance(value, float):
            raise TirError(f"{self.path}:{self.line_of(key)}: {key}: expected a number, got '{value}'")
        return value

    def string(self, key: str) -> str:
        """`get(key)` that must be a quoted string."""
        value = self.get(key)
        if not isinstance(value, str):
            raise TirError(f"{self.path}:{self.line_of(key)}: {key}: expected a quoted string, got {value!r}")
        return value


def _strip_comment(line: str) -> tuple[str, bool]:
    """Cut the line at the first `$` or `!` outside a quoted string.

    Returns (code, unterminated_quote)."""
    in_quote = False
    for i, ch in enumerate(line):
        if ch == "'":
            in_quote = not in_quote
        elif not in_quote and ch in "$!":
            return line[:i], False
    return line, in_quote


def _parse_value(text: str) -> float | str | None:
    """Parse one value: a quoted string or a number; None if it is neither."""
    if text.startswith("'"):
        end = text.find("'", 1)
        if end < 0 or text[end + 1:].strip():
            return None
        return text[1:end]
    if _NUMBER_RE.fullmatch(text):
        return float(text)
    return None


def parse_tir(text: str, path: str | Path = "<string>") -> TirFile:
    """Parse the text of a `.tir` file (see the module docstring for the rules)."""
    p = Path(path)
    tir = TirFile(path=p)
    section: str | None = None
    section_line = 0
    table: TirTable | None = None
    section_has_keys = False

    for lineno, raw in enumerate(_LINE_END_RE.split(text), start=1):
        code, unterminated = _strip_comment(raw)
        code = code.strip()
        if unterminated:
            key = code.split("=", 1)[0].strip() if "=" in code else ""
            prefix = f"{p}:{lineno}: {key}: " if key else f"{p}:{lineno}: "
            raise TirError(prefix + f"unterminated string: {raw.strip()!r}")
        if not code:
            continue

        if code.startswith("["):
            m = _SECTION_RE.fullmatch(code)
            if m is None:
                raise TirError(f"{p}:{lineno}: malformed section header: {code!r}")
            section = m.group(1)
            if section in tir.sections or section in tir.tables:
                first = tir.section_lines[section]
                raise TirError(f"{p}:{lineno}: [{section}]: duplicate section (first on line {first})")
            tir.sections[section] = {}
            tir.section_lines[section] = lineno
            section_line = lineno
            table = None
            section_has_keys = False
            continue

        if code.startswith("{"):
            m = _TABLE_HEADER_RE.fullmatch(code)
            if m is None:
                raise TirError(f"{p}:{lineno}: malformed table header: {code!r}")
            if section is None:
                raise TirError(f"{p}:{lineno}: table header outside any section: {code!r}")
            if table is not None or section_has_keys:
                raise TirError(
                    f"{p}:{lineno}: [{section}]: a table header must be the first line of its section"
                )
            columns = tuple(m.group(1).split())
            if not columns:
                raise TirError(f"{p}:{lineno}: [{section}]: empty table header")
            table = TirTable(columns=columns, rows=[], line=section_line)
            del tir.sections[section]
            tir.tables[section] = table
            continue

        if "=" in code:
            key_text, value_text = code.split("=", 1)
            key = key_text.strip()
            value_text = value_text.strip()
            if not _KEY_RE.fullmatch(key):
                raise TirError(f"{p}:{lineno}: malformed key: {key!r}")
            if section is None:
                raise TirError(f"{p}:{lineno}: {key}: key outside any section")
            if table is not None:
                raise TirError(f"{p}:{lineno}: {key}: assignment inside table section [{section}]")
            if not value_text:
                raise TirError(f"{p}:{lineno}: {key}: missing value")
            value = _parse_value(value_text)
            if value is None:
                what = "malformed string" if value_text.startswith("'") else "not a number"
                raise TirError(f"{p}:{lineno}: {key}: {what}: {value_text!r}")
            sec = tir.sections[section]
            if key in sec:
                first = tir.lines[(section, key)]
                raise TirError(f"{p}:{lineno}: {key}: duplicate key in [{section}] (first on line {first})")
            sec[key] = value
            tir.lines[(section, key)] = lineno
            section_has_keys = True
            continue

        if table is not None:
            fields = code.split()
            if not all(_NUMBER_RE.fullmatch(f) for f in fields):
                raise TirError(f"{p}:{lineno}: [{section}]: table row is not all numbers: {code!r}")
            if len(fields) != len(table.columns):
                raise TirError(
                    f"{p}:{lineno}: [{section}]: table row has {len(fields)} values, "
                    f"header {{{' '.join(table.columns)}}} has {len(table.columns)}"
                )
            table.rows.append(tuple(float(f) for f in fields))
            continue

        raise TirError(f"{p}:{lineno}: neither a [SECTION], KEY = value nor a table row: {code!r}")

    return tir


def read_tir_bytes(path: str | Path) -> bytes:
    """A `.tir` file's bytes (TirError when it cannot be read)."""
    p = Path(path)
    try:
        return p.read_bytes()
    except OSError as exc:
        raise TirError(f"{p}: cannot read: {exc.strerror}") from exc


def parse_tir_bytes(data: bytes, path: str | Path = "<bytes>") -> TirFile:
    """`parse_tir` of a file's bytes: UTF-8, else Latin-1."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = data.decode("latin-1")  # old Adams files are often Latin-1; never fails
    return parse_tir(text, Path(path))


def read_tir(path: str | Path) -> TirFile:
    """Read and parse a `.tir` file strictly."""
    return parse_tir_bytes(read_tir_bytes(path), path)
