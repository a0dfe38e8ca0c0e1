"""The schema framework of the configuration files: field specs, validation, YAML reading.

Every dataclass field that comes from YAML carries a :class:`_Spec` in its metadata (YAML key,
kind, scale factor to SI, value rule). The loader (:func:`_build`) walks those specs to convert
and check a mapping, and every dataclass checks the same rules again in ``__post_init__``
(:func:`_validate`), so an object built directly (or with :func:`dataclasses.replace`) is
validated as well. Checks that involve several fields are written once, in the
``__post_init__`` of the class that holds all of them.

The underscore names are the framework that the schema modules of :mod:`immhil.config`
(``machine``, ``mold``, ``scenario``, ``controller``, ``safety``, ``faults``) build on; they are
not part of the public interface. The layout of the files is in docs/design.md section 4.
"""

from __future__ import annotations

import dataclasses
import decimal
import difflib
import enum
import math
import numbers
import re
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml

from immhil.errors import ConfigError, excerpt

__all__ = ["MAX_YAML_BYTES", "MAX_YAML_NODES", "read_yaml", "yaml_problem"]

_MS = 1.0e-3
"""s per ms (immhil.units has no time constant; this is the only place a time unit changes)."""

_T = TypeVar("_T")

# PyYAML (YAML 1.1) reads "0.8e9" and "1e5" (exponent without sign, or no dot) as strings.
_FLOAT_STR = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)[eE][+-]?\d+$")

_META = "immhil.config"

_NAME_CHARS = 80
"""The most characters of a name from a file (a key, a config name) a message shows."""

MAX_YAML_BYTES = 256 * 1024
"""The largest configuration file read [bytes]: 50 times the largest shipped one (the machine
files, 5.2 kB). A file over it is refused before PyYAML reads it (a 5 MB list of numbers took
27 s and 590 MB to compose)."""

MAX_YAML_NODES = 100_000
"""The most YAML nodes a file may hold with every alias expanded (its anchor's node counted
again at each alias). The shipped files hold at most a few hundred; an alias bomb of 9 levels
of 9 aliases expands to 9^9 = 387 million."""


# --------------------------------------------------------------------------------------------
# Field specifications
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Rule:
    """A value rule: ``ok(si_value)`` must hold, else ``"<key> <text>"`` is the message."""

    text: str
    ok: Callable[[Any], bool]


_POSITIVE = _Rule("must be > 0", lambda v: v > 0)
_NONNEG = _Rule("must be >= 0", lambda v: v >= 0)
_NEGATIVE = _Rule("must be < 0", lambda v: v < 0)
_NONPOS = _Rule("must be <= 0 (negative = injecting)", lambda v: v <= 0)
_UNIT = _Rule("must be in (0, 1]", lambda v: 0 < v <= 1)
_AT_LEAST_1 = _Rule("must be >= 1", lambda v: v >= 1)
_NONEMPTY = _Rule("must not be empty", lambda v: v != "")
_FRACTION = _Rule("must be in [0, 1]", lambda v: 0 <= v <= 1)


@dataclasses.dataclass(frozen=True)
class _Spec:
    """How one dataclass field is read from YAML.

    Attributes
    ----------
    key
        The YAML key (with unit suffix).
    kind
        ``"float"``, ``"int"``, ``"str"``, ``"enum"``, ``"section"`` (nested dataclass),
        ``"column"`` (one column of a table of rows) or ``"custom"`` (a class that reads
        itself: ``target.from_yaml(raw, ctx)``, e.g. the scenario's ``Switchover``).
    scale
        SI per YAML unit (``BAR`` for ``_bar`` keys); the field holds ``yaml_value * scale``.
    rule
        Value rule checked on the SI value, or None.
    optional
        If True the key may be absent; the dataclass default applies.
    target
        The Enum class (``"enum"``), the dataclass (``"section"``) or the class
        (``"custom"``).
    column
        Column index (``"column"``); the columns sharing ``key`` form one table.
    increasing
        Column 0 only: True if the first column must be strictly increasing as written; False if
        it may be strictly monotone in either direction (rows are then stored ascending).
    label
        Column 0 only: the row layout for messages, e.g. ``"[position_mm, k]"``.
    """

    key: str
    kind: str
    scale: float = 1.0
    rule: _Rule | None = None
    optional: bool = False
    target: Any = None
    column: int = 0
    increasing: bool = False
    label: str = ""


def _field(spec: _Spec, **kwargs: Any) -> Any:
    return dataclasses.field(metadata={_META: spec}, **kwargs)


def _num(key: str, scale: float = 1.0, rule: _Rule | None = _POSITIVE, **kw: Any) -> Any:
    """A float field read from ``key`` (YAML unit) and stored as ``value * scale`` (SI)."""
    return _field(_Spec(key, "float", scale, rule, optional="default" in kw), **kw)


def _int(key: str, rule: _Rule | None = _NONNEG, **kw: Any) -> Any:
    """An int field (bools and floats rejected)."""
    return _field(_Spec(key, "int", 1.0, rule, optional="default" in kw), **kw)


def _str(key: str, rule: _Rule | None = None, **kw: Any) -> Any:
    """A str field."""
    return _field(_Spec(key, "str", 1.0, rule, optional="default" in kw), **kw)


def _enum(key: str, target: type[enum.Enum], **kw: Any) -> Any:
    """An Enum field, written in YAML as the member's value."""
    return _field(_Spec(key, "enum", target=target, optional="default" in kw), **kw)


def _section(key: str, target: type) -> Any:
    """A nested section (YAML mapping) read into the dataclass ``target``."""
    return _field(_Spec(key, "section", target=target))


def _col(key: str, column: int, scale: float = 1.0, rule: _Rule | None = None, **kw: Any) -> Any:
    """Column ``column`` of the table ``key`` (a list of rows), stored as a tuple (SI)."""
    return _field(_Spec(key, "column", scale, rule, column=column, **kw))


def _specs(cls: type) -> list[tuple[str, _Spec]]:
    return [(f.name, f.metadata[_META]) for f in dataclasses.fields(cls) if _META in f.metadata]


def _spec_of(obj: object, name: str) -> _Spec:
    for f in dataclasses.fields(obj):  # type: ignore[arg-type]
        if f.name == name:
            return f.metadata[_META]
    raise AttributeError(name)  # pragma: no cover - programming error


def _yaml_value(si: Any, scale: float) -> Any:
    """An SI value back in YAML units, rounded so that ``-5e-05 / 1e-06`` reads ``-50.0``."""
    if isinstance(si, float) and scale != 1.0:
        return float(f"{si / scale:.12g}")
    return si


def _fail(obj: object, attr_path: str, message: str) -> ConfigError:
    """A ConfigError about the field ``attr_path`` ("hydraulics.V_ci0") of ``obj``.

    The key is translated into YAML keys ("hydraulics.V_ci0_cm3") and the value into YAML units.
    """
    keys = []
    value: Any = obj
    scale = 1.0
    for name in attr_path.split("."):
        spec = _spec_of(value, name)
        keys.append(spec.key)
        scale = spec.scale
        value = getattr(value, name)
    return ConfigError(message, key=".".join(keys), value=_yaml_value(value, scale))


def _is_real(v: object) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _is_int(v: object) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _validate(obj: object) -> None:
    """Check every spec'd field of a dataclass instance (types, finiteness and rules).

    Raises
    ------
    ConfigError
        With the YAML key relative to ``obj`` and the value in YAML units.
    """
    tables: dict[str, list[tuple[str, _Spec]]] = {}
    nullable = {f.name for f in dataclasses.fields(obj) if f.default is None}  # type: ignore[arg-type]
    for name, spec in _specs(type(obj)):
        value = getattr(obj, name)
        if value is None and name in nullable:
            continue  # an optional field whose default None means "derive it"
        if spec.kind == "column":
            tables.setdefault(spec.key, []).append((name, spec))
            continue
        msg = _type_problem(spec, value)
        if msg is None and spec.rule is not None and not spec.rule.ok(value):
            msg = spec.rule.text
        if msg is not None:
            raise ConfigError(msg, key=spec.key, value=_yaml_value(value, spec.scale))
    for key, cols in tables.items():
        cols.sort(key=lambda c: c[1].column)
        columns = [getattr(obj, name) for name, _ in cols]
        if not all(isinstance(c, tuple) for c in columns):
            raise ConfigError("table columns must be tuples of floats", key=key)
        n = len(columns[0])
        if n < 2 or any(len(c) != n for c in columns):
            raise ConfigError("table columns must have equal length >= 2", key=key)
        for j, ((_, spec), column) in enumerate(zip(cols, columns, strict=True)):
            for i, v in enumerate(column):
                if not (_is_real(v) and math.isfinite(v)):
                    raise ConfigError("must be a finite number", key=f"{key}[{i}][{j}]", value=v)
                if spec.rule is not None and not spec.rule.ok(v):
                    raise ConfigError(
                        spec.rule.text, key=f"{key}[{i}][{j}]", value=_yaml_value(v, spec.scale)
                    )
        first = columns[0]
        for i in range(1, n):
            if not first[i] > first[i - 1]:
                raise ConfigError(
                    "first column must be stored strictly ascending",
                    key=f"{key}[{i}][0]",
                    value=_yaml_value(first[i], cols[0][1].scale),
                )


def _type_problem(spec: _Spec, value: object) -> str | None:
    if spec.kind == "float":
        if not _is_real(value):
            return f"must be a number, got {_type_name(value)}"
        if not math.isfinite(value):  # type: ignore[arg-type]
            return "must be a finite number"
    elif spec.kind == "int" and not _is_int(value):
        return f"must be an integer, got {_type_name(value)}"
    elif spec.kind == "str" and not isinstance(value, str):
        return f"must be a string, got {_type_name(value)}"
    elif spec.kind in ("enum", "section", "custom") and not isinstance(value, spec.target):
        return f"must be a {spec.target.__name__}, got {_type_name(value)}"
    return None


def _type_name(value: object) -> str:
    if value is None:
        return "null (empty value)"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list | tuple):
        return "a list"
    if isinstance(value, Mapping):
        return "a mapping"
    return type(value).__name__


# --------------------------------------------------------------------------------------------
# Loader
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Ctx:
    """Where we are: the file and the dotted key path."""

    file: str
    path: str = ""

    def at(self, key: object) -> _Ctx:
        if isinstance(key, int):
            return _Ctx(self.file, f"{self.path}[{key}]")
        return _Ctx(self.file, f"{self.path}.{key}" if self.path else str(key))

    def error(self, message: str, value: object = None) -> ConfigError:
        return ConfigError(message, file=self.file, key=self.path or None, value=value)


def _number(raw: object, ctx: _Ctx) -> float:
    """A YAML scalar -> finite float (bools rejected; '0.8e9'-style strings accepted)."""
    if _is_real(raw):
        try:
            value = float(raw)  # type: ignore[arg-type]
        except OverflowError as err:
            raise ctx.error("number too large", raw) from err
    elif isinstance(raw, str) and _FLOAT_STR.match(raw):
        value = float(raw)
    else:
        raise ctx.error(f"must be a number, got {_type_name(raw)}", raw)
    if not math.isfinite(value):
        raise ctx.error("must be a finite number", raw)
    return value


def _to_si(value: float, scale: float) -> float:
    """``value * scale`` computed exactly on the shortest decimal forms, then rounded once.

    So ``50 cm^3`` becomes exactly the float ``50e-6`` (a plain float product gives
    ``4.9999999999999996e-05``) and SI values compare equal to their decimal literals.
    """
    if scale == 1.0:
        return value
    return float(decimal.Decimal(repr(value)) * decimal.Decimal(repr(scale)))


def _check_rule(rule: _Rule | None, si: object, raw: object, ctx: _Ctx) -> None:
    if rule is not None and not rule.ok(si):
        raise ctx.error(rule.text, raw)


def _suggest(key: object, allowed: Iterable[str]) -> str:
    """``"; did you mean 'x'?"`` for the closest allowed name (case does not count), or ``""``."""
    if not isinstance(key, str | int | float) or isinstance(key, bool):
        return ""  # a list or a mapping is no misspelt name (and its str() may be huge)
    key = str(key)[:_NAME_CHARS]
    allowed = list(allowed)
    by_lower = {a.lower(): a for a in allowed}
    close = difflib.get_close_matches(key.lower(), list(by_lower), n=1)
    return f"; did you mean '{by_lower[close[0]]}'?" if close else ""


def _name(key: object) -> str:
    """A key of a file as a message shows it: at most :data:`_NAME_CHARS` characters."""
    text = str(key) if isinstance(key, str | int | float) else excerpt(key)
    return text if len(text) <= _NAME_CHARS else text[: _NAME_CHARS - 3] + "..."


def _convert(spec: _Spec, raw: object, ctx: _Ctx) -> Any:
    """One YAML value -> the field value (SI), with type and rule checks."""
    if spec.kind == "float":
        value: Any = _to_si(_number(raw, ctx), spec.scale)
    elif spec.kind == "int":
        if not _is_int(raw):
            raise ctx.error(f"must be an integer, got {_type_name(raw)}", raw)
        value = int(raw)  # type: ignore[call-overload]
    elif spec.kind == "str":
        if not isinstance(raw, str):
            raise ctx.error(f"must be a string, got {_type_name(raw)}", raw)
        value = raw
    elif spec.kind == "enum":
        allowed = [m.value for m in spec.target]
        if raw not in allowed:
            raise ctx.error(
                f"must be one of {', '.join(map(str, allowed))}{_suggest(raw, allowed)}", raw
            )
        value = spec.target(raw)
    elif spec.kind == "section":
        return _build(spec.target, raw, ctx)
    elif spec.kind == "custom":
        return spec.target.from_yaml(raw, ctx)
    else:  # pragma: no cover - programming error
        raise TypeError(f"unknown field kind {spec.kind!r}")
    _check_rule(spec.rule, value, raw, ctx)
    return value


def _table(raw: object, cols: list[_Spec], ctx: _Ctx) -> list[tuple[float, ...]]:
    """A list of rows -> one tuple per column (SI), rows stored ascending by column 0."""
    ncols = len(cols)
    label = cols[0].label
    if not isinstance(raw, list) or len(raw) < 2:
        raise ctx.error(f"must be a list of at least 2 rows {label}", raw)
    rows: list[tuple[float, ...]] = []
    for i, row in enumerate(raw):
        rctx = ctx.at(i)
        if not isinstance(row, list) or len(row) != ncols:
            raise rctx.error(f"each row must be a list of exactly {ncols} numbers {label}", row)
        values = []
        for j, (spec, item) in enumerate(zip(cols, row, strict=True)):
            si = _to_si(_number(item, rctx.at(j)), spec.scale)
            _check_rule(spec.rule, si, item, rctx.at(j))
            values.append(si)
        rows.append(tuple(values))
    first = [r[0] for r in rows]
    descending = not cols[0].increasing and first[1] < first[0]
    for i in range(1, len(rows)):
        ok = first[i] < first[i - 1] if descending else first[i] > first[i - 1]
        if not ok:
            how = "increasing" if cols[0].increasing else "monotone (all rows rising or falling)"
            raise ctx.at(i).at(0).error(f"first column must be strictly {how}", raw[i][0])
    if descending:
        rows.reverse()
    return [tuple(r[j] for r in rows) for j in range(ncols)]


def _build(cls: type[_T], raw: object, ctx: _Ctx, **extra: Any) -> _T:
    """Convert and check a YAML mapping into the dataclass ``cls`` using its field specs."""
    specs = _specs(cls)
    allowed = list(dict.fromkeys(s.key for _, s in specs))
    if not isinstance(raw, Mapping):
        raise ctx.error(
            f"must be a mapping with the keys {', '.join(allowed)}, got {_type_name(raw)}", raw
        )
    for key in raw:
        if key not in allowed:
            raise ctx.at(str(key)).error(
                f"unknown key '{_name(key)}'{_suggest(key, allowed)}; allowed keys: "
                f"{', '.join(allowed)}",
                raw[key],
            )
    kwargs: dict[str, Any] = {}
    for name, spec in specs:
        if spec.key not in raw:
            if spec.optional:
                continue
            raise ctx.at(spec.key).error("missing required key")
        if spec.kind == "column":
            if spec.column == 0:
                cols = sorted(
                    ((n, s) for n, s in specs if s.key == spec.key), key=lambda c: c[1].column
                )
                columns = _table(raw[spec.key], [s for _, s in cols], ctx.at(spec.key))
                kwargs.update(zip([n for n, _ in cols], columns, strict=True))
            continue
        kwargs[name] = _convert(spec, raw[spec.key], ctx.at(spec.key))
    try:
        return cls(**kwargs, **extra)
    except ConfigError as err:
        if err.file is not None:
            raise
        key = err.key if not ctx.path else f"{ctx.path}.{err.key}" if err.key else ctx.path
        raise ConfigError(err.message, file=ctx.file, key=key, value=err.value) from err
    except ArithmeticError as err:  # a cross-field check of absurd values: D_s_mm: 1e300
        raise ctx.error(
            f"the values are outside any usable range: a quantity derived from them "
            f"cannot be computed ({type(err).__name__}: {err})"
        ) from err


class _TooLarge(yaml.YAMLError):
    """A YAML document over :data:`MAX_YAML_NODES` nodes with its aliases expanded."""


def _expanded_size(root: yaml.Node, limit: int) -> int:
    """The number of nodes of ``root`` with every alias expanded, counted on the composed
    graph (an alias is the same node object as its anchor) with each distinct node's size
    computed once, so a bomb costs no more than its text; stops above ``limit``.

    Raises
    ------
    _TooLarge
        Above ``limit``, or on an alias inside its own anchor (a recursive structure).
    """
    sizes: dict[int, int] = {}
    open_: set[int] = set()

    def size(node: yaml.Node) -> int:
        known = sizes.get(id(node))
        if known is not None:
            return known
        if id(node) in open_:
            raise _TooLarge(f"an alias refers to its own anchor{_at(node)}: recursive structure")
        open_.add(id(node))
        n = 1
        if isinstance(node, yaml.SequenceNode):
            for child in node.value:
                n += size(child)
                if n > limit:
                    break
        elif isinstance(node, yaml.MappingNode):
            for key, value in node.value:
                n += size(key) + size(value)
                if n > limit:
                    break
        open_.discard(id(node))
        if n > limit:
            raise _TooLarge(
                f"the YAML nodes{_at(node)} expand to more than {limit} with their aliases "
                f"(*name) resolved: a config needs a few hundred"
            )
        sizes[id(node)] = n
        return n

    return size(root)


def _at(node: yaml.Node) -> str:
    mark = node.start_mark
    return f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""


class _StrictLoader(yaml.SafeLoader):
    """yaml.SafeLoader that refuses duplicate keys (PyYAML silently keeps the last one) and a
    document of more than :data:`MAX_YAML_NODES` nodes with its aliases expanded (checked on
    the composed nodes, before any Python object is built)."""

    def compose_document(self) -> yaml.Node | None:
        node = super().compose_document()
        if node is not None:
            _expanded_size(node, MAX_YAML_NODES)
        return node

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=deep)
            try:
                duplicate = key in seen
                seen.add(key)
            except TypeError:  # unhashable key: let SafeLoader report it
                continue
            if duplicate:
                raise yaml.constructor.ConstructorError(
                    "while constructing a mapping",
                    node.start_mark,
                    f"found duplicate key {key!r}",
                    key_node.start_mark,
                )
        return super().construct_mapping(node, deep=deep)


def yaml_problem(err: yaml.YAMLError) -> str:
    """A PyYAML error as one line: what is wrong and where (PyYAML's own text spans lines)."""
    if isinstance(err, yaml.MarkedYAMLError):
        parts = [p for p in (err.context, err.problem) if p]
        mark = err.problem_mark or err.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        text = ": ".join(parts) or type(err).__name__
        return " ".join(f"{text}{where}".split())
    return " ".join(str(err).split()) or type(err).__name__


def read_yaml(path: Path) -> Any:
    """The one reading of a configuration file: its YAML document, bounded.

    The file may hold at most :data:`MAX_YAML_BYTES` bytes (refused before parsing) and
    :data:`MAX_YAML_NODES` nodes with its aliases expanded; duplicate keys are refused, and
    only plain YAML (a ``yaml.SafeLoader``) is read. Every problem is one ConfigError that
    names the file, never with more than an excerpt of a value.

    Raises
    ------
    ConfigError
        The file cannot be read, is too large, is no valid YAML or holds too many nodes.
    """
    file = str(path)
    try:
        with open(path, "rb") as f:
            blob = f.read(MAX_YAML_BYTES + 1)
        if len(blob) > MAX_YAML_BYTES:
            raise ConfigError(
                f"the file is larger than {MAX_YAML_BYTES // 1024} KiB, the most a config "
                f"may be (the shipped ones are below 6 kB)",
                file=file,
            )
        text = blob.decode("utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"cannot read the file: {err}", file=file) from err
    try:
        return yaml.load(text, Loader=_StrictLoader)  # a SafeLoader subclass
    except _TooLarge as err:
        raise ConfigError(f"too large: {err}", file=file) from err
    except yaml.YAMLError as err:
        raise ConfigError(f"YAML syntax error: {yaml_problem(err)}", file=file) from err
    except ValueError as err:  # PyYAML's timestamp constructor: "2020-13-45" is no date
        raise ConfigError(f"invalid YAML value: {err}", file=file) from err
    except RecursionError as err:  # PyYAML composes nested collections recursively
        raise ConfigError("the YAML collections are nested too deeply", file=file) from err


def _read_yaml(path: Path) -> dict[str, Any]:
    """Read a YAML file whose top level must be a mapping.

    At most :data:`MAX_YAML_BYTES` bytes and :data:`MAX_YAML_NODES` nodes with the aliases
    expanded (:class:`_StrictLoader`); duplicate keys refused.
    """
    data = read_yaml(path)
    if not isinstance(data, dict):
        raise ConfigError(
            f"the file must hold a mapping of keys to values, got {_type_name(data)}",
            file=str(path),
        )
    return data


def _merge(cls: type, base: Mapping[Any, Any], overrides: Mapping[Any, Any]) -> dict[Any, Any]:
    """Merge YAML-keyed ``overrides`` over ``base`` for the dataclass ``cls``.

    Nested sections (``pump``, ``mpc``, ...) merge key by key; any other value, including the
    ``switchover`` mapping and tables, is replaced as a whole (so ``{"switchover": {"time_s":
    0.5}}`` changes the kind instead of adding a second one).
    """
    specs = {spec.key: spec for _, spec in _specs(cls)}
    merged = dict(base)
    for key, value in overrides.items():
        spec, old = specs.get(key), merged.get(key)
        if (
            spec is not None
            and spec.kind == "section"
            and isinstance(value, Mapping)
            and isinstance(old, Mapping)
        ):
            merged[key] = _merge(spec.target, old, value)
        else:
            merged[key] = value
    return merged


def _load(
    cls: type[_T],
    path: Path,
    overrides: Mapping[str, Any] | None,
    raw: dict[str, Any] | None = None,
) -> _T:
    """Read the file ``path`` (unless ``raw`` is given), merge ``overrides``, build ``cls``."""
    if raw is None:
        raw = _read_yaml(path)
    label = str(path)
    if overrides:
        if not isinstance(overrides, Mapping):
            raise ConfigError(
                f"overrides must be a mapping, got {_type_name(overrides)}", file=label
            )
        raw = _merge(cls, raw, overrides)
        label = f"{path} (with overrides)"
    return _build(cls, raw, _Ctx(label), source=str(path))
