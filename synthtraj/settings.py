"""One home per setting: the config dataclasses (GeneratorConfig, ChainConfig, ModelConfig, TrainConfig ...)
declare each field with `setting(...)`: its default, one-line help and range or choices. From that one
declaration come the range checks (`check`), the click options of the commands that expose a field
(`options`), the TOML files of `--config` (`load_toml`) and `--print-config` (`to_toml`), and presets.

A range is written as an interval, e.g. "[1, 20]", "(0, 30]", "[0, inf)": brackets are closed ends,
parentheses open ones.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import MISSING, fields, replace
from pathlib import Path
from typing import Any

import tomllib

from synthtraj.errors import SynthtrajError

_INTERVAL = re.compile(r"^([\[(])\s*([^,\s]+)\s*,\s*([^\]\)\s]+)\s*([\])])$")


def setting(default: Any = MISSING, help: str = "", *, range: str | None = None,
            choices: tuple | None = None, type: type | None = None, flag: str | None = None,
            factory: Any = MISSING) -> Any:
    """A dataclass field with its help, range ("[lo, hi]", open ends with parentheses) or choices, its value
    type where the default does not say it (None), and its command-line flag where not `--name-with-dashes`
    (`--no-name` for a switch that is on by default)."""
    meta = {"help": help, "range": range, "choices": choices, "type": type, "flag": flag}
    if range is not None:
        parse_range(range)  # a typo fails at import
    if factory is not MISSING:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def parse_range(text: str) -> tuple[float, float, bool, bool]:
    """"(0, 30]" -> (0.0, 30.0, low end open, high end open)."""
    m = _INTERVAL.match(text)
    if m is None:
        raise ValueError(f"range {text!r} is not an interval like [0, 1] or (0, inf)")
    return _number(m[2]), _number(m[3]), m[1] == "(", m[4] == ")"


def _number(text: str) -> float:
    """An interval end: an int where it is one (exact comparisons of 64-bit seeds), else a float (inf)."""
    try:
        return int(text)
    except ValueError:
        return float(text)


def in_range(value: float, text: str) -> bool:
    """Whether `value` (finite) lies in the interval `text`."""
    lo, hi, lo_open, hi_open = parse_range(text)
    if not math.isfinite(value):
        return False
    return (value > lo if lo_open else value >= lo) and (value < hi if hi_open else value <= hi)


def default_of(cls: type, name: str) -> Any:
    """The default of field `name` of dataclass `cls` (a factory's value for lists)."""
    f = {f.name: f for f in fields(cls)}[name]
    return f.default_factory() if f.default is MISSING else f.default


def flag_of(f: dataclasses.Field) -> str:
    """The command-line flag of a field: its `flag`, else --no-name (a switch on by default) or --name."""
    if f.metadata.get("flag"):
        return f.metadata["flag"]
    dashed = f.name.replace("_", "-")
    return f"--no-{dashed}" if f.default is True else f"--{dashed}"


def value_type(f: dataclasses.Field) -> type:
    """bool, int, float, str, tuple or list: what a field holds (None-default fields say it in `type`)."""
    if f.metadata.get("type") is not None:
        return f.metadata["type"]
    default = f.default_factory() if f.default is MISSING else f.default
    return type(default)


def check(obj: Any, error: type[Exception] = SynthtrajError, cli: tuple[str, ...] = ()) -> None:
    """Raise `error` naming the setting (its flag where it is in `cli`, else its field name) for a value of
    the wrong type, outside its range or not one of its choices. None passes where the default is None."""
    for f in fields(obj):
        value, meta = getattr(obj, f.name), f.metadata
        name = flag_of(f) if f.name in cli else f.name
        if value is None and f.default is None:
            continue
        rng, choices = meta.get("range"), meta.get("choices")
        if rng is not None:
            number = isinstance(value, (int, float)) and not isinstance(value, bool)
            if value_type(f) is int and not (isinstance(value, int) and not isinstance(value, bool)):
                raise error(f"{name} must be an integer in {rng}, got {value!r}")
            if not number or not in_range(value, rng):
                raise error(f"{name} must be in {rng}, got {value!r}")
        if choices is not None and value not in choices:
            raise error(f"{name} must be one of {', '.join(map(str, choices))}, got {value!r}")


# ------------------------------------------------------------------------------------------ TOML files
def to_toml(tables: dict[str, dict[str, Any]]) -> str:
    """Flat TOML tables: [name] then key = value (bool, int, float, str, lists of those); None is left out."""
    lines: list[str] = []
    for table, values in tables.items():
        lines.append(f"[{table}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in values.items() if v is not None]
        lines.append("")
    return "\n".join(lines)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML for {v!r}")


def load_toml(path: Path, tables: tuple[str, ...]) -> dict[str, dict[str, Any]]:
    """The tables of a TOML file (each table optional); SynthtrajError naming the file for a file that is
    missing or not TOML, or a table not in `tables`."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise SynthtrajError(f"--config {path}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SynthtrajError(f"--config {path}: {getattr(e, 'strerror', None) or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise SynthtrajError(f"--config {path}: not TOML ({e})") from None
    unknown = [k for k in data if k not in tables or not isinstance(data[k], dict)]
    if unknown:
        raise SynthtrajError(f"--config {path}: unknown table or key {unknown[0]!r} (tables: "
                             f"{', '.join(tables)})")
    return {k: data.get(k, {}) for k in tables}


def apply(obj: Any, values: dict[str, Any], where: str, error: type[Exception] = SynthtrajError) -> Any:
    """`obj` with `values` (from a TOML table or a preset) in place: each key a field, each value of the
    field's type (an int where a float is wanted is converted; arrays become tuples or lists)."""
    by_name = {f.name: f for f in fields(obj)}
    out = {}
    for key, v in values.items():
        if key not in by_name:
            raise error(f"{where}: unknown setting {key!r}")
        want = value_type(by_name[key])
        if v is None and by_name[key].default is None:
            pass
        elif want is float and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        elif want in (tuple, list) and isinstance(v, (list, tuple)):
            v = want(v)
        elif not isinstance(v, want) or (want is int and isinstance(v, bool)):
            raise error(f"{where}: {key} must be {want.__name__}, got {v!r}")
        out[key] = v
    return replace(obj, **out)


def table(obj: Any) -> dict[str, Any]:
    """Every field of a config dataclass, for `to_toml` (tuples as lists)."""
    return {f.name: (list(v) if isinstance(v := getattr(obj, f.name), tuple) else v) for f in fields(obj)}


# ------------------------------------------------------------------------------------------ click options
def options(cls: type, names: tuple[str, ...], types: dict | None = None, short: dict | None = None):
    """A decorator adding one click option per field in `names` (in that order): flag, help, shown default and
    value type (`types` overrides it, e.g. a path type; `short` adds a short flag such as -o). List fields are
    repeatable. Range checks are the dataclass's (`check`), not click's. The parameter is the field's name."""
    import click

    by_name = {f.name: f for f in fields(cls)}

    def decorate(fn):
        for name in reversed(names):
            f = by_name[name]
            fn = _option(click, f, (types or {}).get(name), (short or {}).get(name))(fn)
        return fn

    return decorate


def _option(click, f: dataclasses.Field, typ, short: str | None):
    meta, flags = f.metadata, [flag_of(f)] if short is None else [short, flag_of(f)]
    default = f.default_factory() if f.default is MISSING else f.default
    kind = value_type(f)
    if kind is bool:
        text = f"Switch off: {meta['help']}" if default else meta["help"]
        return click.option(*flags, f.name, is_flag=True, flag_value=not default, default=default, help=text)
    extra = f" Range {meta['range']}." if meta.get("range") else ""
    shown = "" if default in (None, [], ()) else f" Default: {default}."
    if typ is None:
        typ = (click.Choice(list(meta["choices"])) if meta.get("choices") else
               {int: click.INT, float: click.FLOAT, str: click.STRING}.get(kind))
    return click.option(*flags, f.name, type=typ, default=None, multiple=kind is list,
                        help=f"{meta['help']}{extra}{shown}")


def config_options(presets: tuple[str, ...]):
    """--config FILE.toml, --print-config and --preset NAME, for `resolve`."""
    import click

    def decorate(fn):
        fn = click.option("--preset", type=click.Choice(list(presets)),
                          help="Start from a named recipe (paper: the seed paper's, as its text gives it) "
                               "instead of the defaults; --config and flags override it.")(fn)
        fn = click.option("--print-config", is_flag=True,
                          help="Write the effective settings as TOML to stdout and stop (a --config "
                               "file).")(fn)
        return click.option("--config", "config_file", type=click.Path(dir_okay=False), multiple=True,
                            help="TOML file of settings (tables as --print-config writes them; repeatable, "
                                 "later files win); flags override it.")(fn)

    return decorate


def given(ctx, names: tuple[str, ...]) -> dict[str, Any]:
    """The values of `names` set on the command line (not click defaults): they override config and preset.
    Paths become strings and repeated options lists, as the dataclasses hold them."""
    from click.core import ParameterSource

    out = {}
    for n in names:
        if ctx.get_parameter_source(n) not in (ParameterSource.COMMANDLINE, ParameterSource.ENVIRONMENT):
            continue
        v = ctx.params[n]
        if isinstance(v, tuple):
            if not v:
                continue
            v = [str(x) if isinstance(x, Path) else x for x in v]
        out[n] = str(v) if isinstance(v, Path) else v
    return out


def resolve(ctx, defaults: dict[str, Any], cli: dict[str, tuple[str, ...]],
            presets: dict[str, dict[str, dict]], error: type[Exception] = SynthtrajError) -> dict[str, Any]:
    """The effective config objects, per TOML table name: `defaults`, then the --preset's values, then the
    --config file's, then the flags in `cli` (table -> field names) given on the command line."""
    objs = dict(defaults)
    preset = ctx.params.get("preset")
    for name, values in (presets.get(preset, {}) if preset else {}).items():
        objs[name] = apply(objs[name], values, f"--preset {preset} [{name}]", error)
    for path in ctx.params.get("config_file") or ():
        for name, values in load_toml(Path(path), tuple(objs)).items():
            objs[name] = apply(objs[name], values, f"--config {path} [{name}]", error)
    for name, names in cli.items():
        objs[name] = apply(objs[name], given(ctx, names), "command line", error)
    return objs
