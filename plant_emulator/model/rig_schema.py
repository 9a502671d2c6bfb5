"""The rig file's schema machinery: one :class:`Spec` per field (type, default, bounds, unit, doc),
checked by the table dataclasses themselves.

A table of the rig file is a frozen dataclass deriving from :class:`Table` whose fields are declared
with :func:`spec`; its ``__post_init__`` checks every field against its spec (and the table's own
cross-field rules in ``_check``), so a table built by the loader, by hand or by
``dataclasses.replace`` is valid or raises the same :class:`RigError`. The loader only adds what a
table cannot know alone: the file name, the index of an array-of-tables entry, and the checks that
need the beam (node and element numbers, mode counts, clamps).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar

class _Required:
    def __repr__(self) -> str:
        return "REQUIRED"


REQUIRED: Any = _Required()  #: the default of a field the file must give


class RigError(ValueError):
    """A rig file problem: ``source`` (file or rig name), ``field`` (dotted path), ``problem``."""

    def __init__(self, source: str, field: str, problem: str):
        self.source, self.field, self.problem = source, field, problem
        where = f"{source}: " if source else ""
        at = f"field '{field}': " if field else ""
        super().__init__(f"{where}{at}{problem}")


_TYPES = {float: "a number", int: "an integer", str: "a string", bool: "true or false",
          list: "a list", dict: "a table"}


def _range(lo: float | None, hi: float | None, unit: str = "") -> str:
    u = f" {unit}" if unit else ""
    if lo is not None and hi is not None:
        return f"in [{lo:g}, {hi:g}]{u}"
    return f"at least {lo:g}{u}" if lo is not None else f"at most {hi:g}{u}"


@dataclass(frozen=True)
class Spec:
    """One field: its type, default (:data:`REQUIRED` if the file must give it), bounds and doc.

    ``lo``/``hi`` bound it inclusively in ``unit``; ``zero_ok`` lets 0 (an "unset" default) pass
    them; ``positive``/``nonneg`` are checked first, with their own message; ``choices`` lists the
    allowed values (strings compared in lower case). ``typ`` "ratios" is a modal damping ratio in
    [0, 1) or a non-empty list of them (held as a tuple). A ``None`` default means "unset" and
    passes as such."""

    typ: Any
    default: Any = REQUIRED
    unit: str = ""
    doc: str = ""
    positive: bool = False
    nonneg: bool = False
    choices: tuple | None = None
    lo: float | None = None
    hi: float | None = None
    zero_ok: bool = False
    note: str = ""  #: a bound the loader checks against other fields, for the docs

    def check(self, path: str, v: Any) -> Any:
        """``v`` typed and within bounds, or a :class:`RigError` naming ``path`` (no source)."""
        if v is None and self.default is None:
            return v
        if self.typ == "ratios":
            return self._ratios(path, v)
        typ = self.typ
        if typ is float:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise RigError("", path, f"must be {_TYPES[float]}, got {v!r}")
            v = float(v)
            if not math.isfinite(v):
                raise RigError("", path, f"must be finite, got {v!r}")
        elif typ is int:
            if isinstance(v, bool) or not isinstance(v, int):
                raise RigError("", path, f"must be {_TYPES[int]}, got {v!r}")
        elif not isinstance(v, typ) or (typ is not bool and isinstance(v, bool)):
            raise RigError("", path, f"must be {_TYPES.get(typ, getattr(typ, '__name__', typ))}, got {v!r}")
        if self.positive and not v > 0:
            raise RigError("", path, f"must be positive, got {v!r}")
        if self.nonneg and v < 0:
            raise RigError("", path, f"must not be negative, got {v!r}")
        if self.choices is not None:
            key_v = v.lower() if isinstance(v, str) else v
            if key_v not in self.choices:
                raise RigError("", path, f"must be one of {', '.join(map(str, self.choices))}; got {v!r}")
            v = key_v
        lo, hi = self.lo, self.hi
        if (lo is not None or hi is not None) and not (self.zero_ok and v == 0):
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                raise RigError("", path, f"must be {_range(lo, hi, self.unit)}"
                                         f"{' (or 0)' if self.zero_ok else ''}, got {v!r}")
        return v

    def _ratios(self, path: str, v: Any) -> tuple[float, ...]:
        many = isinstance(v, (list, tuple))
        ratios = list(v) if many else [v]
        if not ratios:
            raise RigError("", path, "must be a number or a non-empty list of numbers")
        number = Spec(float)
        out = []
        for i, z in enumerate(ratios):
            z = number.check(path, z)
            if not 0.0 <= z < 1.0:
                raise RigError("", path + (f"[{i + 1}]" if many else ""),
                               f"modal damping ratio must be in [0, 1), got {z!r}")
            out.append(z)
        return tuple(out)

    def range_text(self) -> str:
        """The allowed values in words, as the README's rig-file reference lists them."""
        parts = []
        if self.choices is not None:
            parts.append(" | ".join(f'"{c}"' if isinstance(c, str) else str(c) for c in self.choices))
        elif self.typ == "ratios":
            parts.append("[0, 1), or a list of them")
        elif self.lo is not None or self.hi is not None:
            lo = self.lo if self.lo is not None else (0 if self.nonneg else 1 if self.positive and self.typ is int
                                                      else None)
            if self.typ is int and lo is not None and self.hi is not None:  # whole numbers as written
                text = f"{lo}..{self.hi}" + (f" {self.unit}" if self.unit else "")
            else:
                text = _range(lo, self.hi, self.unit)
            parts.append(("0 or " if self.zero_ok else "") + ("positive, " if self.positive and lo is None else "")
                         + text)
        elif self.positive:
            parts.append("positive")
        elif self.nonneg:
            parts.append("at least 0")
        if self.note:
            parts.append(self.note)
        return "; ".join(parts) or "any"


def spec(typ: Any, default: Any = REQUIRED, **kw: Any) -> Any:
    """A dataclass field carrying its :class:`Spec` (``dataclasses.field`` with metadata)."""
    s = Spec(typ, default, **kw)
    if default is REQUIRED:  # a required dataclass field: no default
        return dataclasses.field(metadata={"spec": s})
    return dataclasses.field(default=default, metadata={"spec": s})


class Table:
    """Base of a rig file table: ``TABLE`` is its name in the file (the path in messages)."""

    TABLE: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for name, s in self.schema().items():
            object.__setattr__(self, name, s.check(f"{self.TABLE}.{name}", getattr(self, name)))
        self._check()

    def _check(self) -> None:
        """Rules across this table's fields (the loader checks those across tables)."""

    def _fail(self, key: str, problem: str) -> RigError:
        return RigError("", f"{self.TABLE}.{key}", problem)

    @classmethod
    def schema(cls) -> dict[str, Spec]:
        return {f.name: f.metadata["spec"] for f in dataclasses.fields(cls) if "spec" in f.metadata}

    @classmethod
    def from_table(cls, t: dict, path: str, source: str, **given: Any):
        """Build from a TOML table at ``path`` (``sensor[2]``), refusing unknown keys and missing
        required fields; ``given`` overrides defaults the loader knows (the tip node). Errors name
        ``source`` and ``path``."""
        known = cls.schema()
        extra = sorted(set(t) - set(known))
        if extra:
            raise RigError(source, f"{path}.{extra[0]}", f"unknown key (known: {', '.join(sorted(known))})")
        kw = {**given, **t}
        for name, s in known.items():
            if s.default is REQUIRED and name not in kw:
                raise RigError(source, f"{path}.{name}", "missing (required)")
        try:
            return cls(**kw)
        except RigError as exc:
            field = path + exc.field[len(cls.TABLE):] if exc.field.startswith(cls.TABLE) else exc.field
            raise RigError(source, field, exc.problem) from None


def _default_text(s: Spec) -> str:
    d = s.default
    if d is REQUIRED:
        return "required"
    if d is None:
        return "unset"
    if isinstance(d, tuple):
        d = d[0] if len(d) == 1 else list(d)
    if isinstance(d, list):
        return "[" + ", ".join(f'"{x}"' if isinstance(x, str) else repr(x) for x in d) + "]"
    if isinstance(d, bool):
        return "true" if d else "false"
    if isinstance(d, str):
        return f'"{d}"'
    return f"{d!r}" if isinstance(d, float) else str(d)


def markdown(tables: list[tuple[str, dict[str, Spec]]]) -> str:
    """The reference table of ``tables`` ((name, schema) pairs), one row per field."""
    rows = ["| field | default | allowed | meaning |", "|---|---|---|---|"]
    for name, fields in tables:
        for key, s in fields.items():
            doc = s.doc.replace("|", "\\|")
            rows.append(f"| `{name}.{key}` | {_default_text(s)} | {s.range_text().replace('|', chr(92) + '|')} | {doc} |")
    return "\n".join(rows) + "\n"
