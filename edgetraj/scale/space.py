"""A sweep's search space: which config fields a sweep varies, over what, and what it fixes.

A space is a TOML file (docs/sweep.md; the paper's own is `spaces/paper.toml`):

    [space."model.lstm_layers"]      # one parameter per config field ...
    choice = [1, 2, 3, 4]
    [space."train.lr"]
    loguniform = [1e-4, 3e-3]
    [space.input]                    # ... or one that sets several fields together
    fields = ["data.image_width", "data.image_height"]
    choice = [[64, 48], [128, 96]]
    [fixed]                          # fields every trial shares
    "train.epochs" = 3

Kinds: `choice = [...]` (any field), `int = [low, high]` (inclusive), `uniform = [low, high]`
and `loguniform = [low, high]` (float fields), with an optional `step` for int and uniform.
Everything is checked when the file is read, before Ray starts: an unknown field, an empty
range or a value the config refuses is one line naming the file and the parameter.

Only the standard library and edgetraj.config: optuna is imported by `distributions()`.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import tomllib
from dataclasses import dataclass
from pathlib import Path

from edgetraj.config import Config, apply_dict, validate
from edgetraj.errors import EdgetrajError, describe_os_error

SPACES_DIR = Path(__file__).resolve().parent / "spaces"
KINDS = ("choice", "int", "uniform", "loguniform")
_KEYS = set(KINDS) | {"fields", "step"}
# How many combinations of the other parameters' values a value that is invalid on its own
# is tried with (model.prior = cca is valid only with an odometry parameter at true).
MAX_COMBINATIONS = 10_000


@dataclass(frozen=True)
class Param:
    name: str                 # its key under [space]: a field, or a name of its own
    fields: tuple[str, ...]   # the "section.field"s it sets
    kind: str                 # one of KINDS
    values: tuple             # choice: the choices; otherwise (low, high)
    step: float | None = None

    def decode(self, drawn) -> dict:
        """The "section.field" -> value this parameter sets for a value the searcher drew
        (a choice that is a list travels as its JSON text: optuna's choices are scalars)."""
        value = json.loads(drawn) if isinstance(drawn, str) and drawn in self.encoded_lists() \
            else drawn
        if len(self.fields) == 1:
            return {self.fields[0]: value}
        return dict(zip(self.fields, value, strict=True))

    def candidates(self) -> list:
        """The values to check before the sweep: every choice, or both ends of a range."""
        return list(self.values)

    def encoded_lists(self) -> set[str]:
        return {json.dumps(v) for v in self.values if isinstance(v, list)} \
            if self.kind == "choice" else set()


@dataclass(frozen=True)
class Space:
    source: str                       # the file it came from ("paper" for the shipped one)
    params: tuple[Param, ...]
    fixed: dict                       # "section.field" -> value

    def config(self, drawn: dict | None = None) -> Config:
        """The trial config: the defaults, then [fixed], then the drawn parameters."""
        cfg = Config()
        values = dict(self.fixed)
        for p in self.params:
            if drawn is not None and p.name in drawn:
                values |= p.decode(drawn[p.name])
        apply_dict(cfg, _nested(values), self.source)
        validate(cfg)
        return cfg

    def with_fixed(self, values: dict) -> Space:
        """This space with `values` fixed (and no longer searched)."""
        params = tuple(p for p in self.params if not set(p.fields) & set(values))
        return dataclasses.replace(self, params=params, fixed=self.fixed | values)

    def distributions(self) -> dict:
        """The parameters as optuna distributions, for Ray Tune's OptunaSearch."""
        from optuna.distributions import (
            CategoricalDistribution,
            FloatDistribution,
            IntDistribution,
        )

        out = {}
        for p in self.params:
            if p.kind == "choice":
                out[p.name] = CategoricalDistribution(
                    [json.dumps(v) if isinstance(v, list) else v for v in p.values])
            elif p.kind == "int":
                out[p.name] = IntDistribution(*p.values, step=int(p.step or 1))
            else:
                out[p.name] = FloatDistribution(*p.values, log=p.kind == "loguniform",
                                                step=p.step)
        return out

    def encode_point(self, point: dict) -> dict:
        """Parameter values given by hand (a sweep's first trials) as the searcher draws
        them, each checked to be one of the space's: its name known, a choice or in range."""
        by_name = {p.name: p for p in self.params}
        out = {}
        for name, value in point.items():
            p = by_name.get(name)
            if p is None:
                raise EdgetrajError(f"first trial {point}: {name!r} is not a parameter of "
                                    f"{self.source} ({', '.join(by_name)})")
            inside = value in p.values if p.kind == "choice" else \
                isinstance(value, int | float) and p.values[0] <= value <= p.values[1]
            if not inside:
                raise EdgetrajError(f"first trial {point}: {name} = {value!r} is outside "
                                    f"the space ({p.kind} {list(p.values)})")
            out[name] = json.dumps(value) if isinstance(value, list) else value
        return out

    def max_of(self, field: str) -> int | float:
        """The largest value a trial can give `field` (e.g. train.epochs, for ASHA)."""
        for p in self.params:
            if field in p.fields:
                i = p.fields.index(field)
                return max(v[i] if len(p.fields) > 1 else v for v in p.values)
        section, name = field.split(".")
        return getattr(getattr(self.config(), section), name)

    def to_dict(self) -> dict:
        return {"source": self.source, "fixed": self.fixed,
                "params": [dataclasses.asdict(p) for p in self.params]}


def _nested(values: dict) -> dict:
    """{"model.lstm_layers": 2} -> {"model": {"lstm_layers": 2}} (apply_dict's shape)."""
    out: dict = {}
    for key, value in values.items():
        section, name = key.split(".", 1)
        out.setdefault(section, {})[name] = value
    return out


def load_space(spec: str | Path) -> Space:
    """A shipped space by name (`paper`) or a space TOML file, checked whole."""
    text = str(spec)
    path = Path(text)
    if path.suffix != ".toml" and not path.exists():
        path = SPACES_DIR / f"{text}.toml"
        if not path.is_file():
            shipped = ", ".join(sorted(p.stem for p in SPACES_DIR.glob("*.toml")))
            raise EdgetrajError(f"--space: unknown space {text!r}; shipped: {shipped} (or "
                                "pass a .toml file)")
    source = path.stem if path.parent == SPACES_DIR else str(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as e:  # missing, a folder, unreadable: the path and the OS's reason
        raise EdgetrajError(f"--space: {describe_os_error(e)}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise EdgetrajError(f"{path}: not a valid TOML space file ({e})") from None
    return parse_space(data, source)


def parse_space(data: dict, source: str) -> Space:
    unknown = set(data) - {"space", "fixed", "description"}
    if unknown:
        raise EdgetrajError(f"{source}: unknown table [{sorted(unknown)[0]}] (expected "
                            "[space.\"section.field\"] tables and [fixed])")
    fixed = data.get("fixed", {})
    if not isinstance(fixed, dict):
        raise EdgetrajError(f"{source}: [fixed] must be a table")
    for key in fixed:
        _field_default(key, f"{source}: [fixed]")
    _check_config(Space(source, (), dict(fixed)), f"{source}: [fixed]")
    entries = data.get("space", {})
    if not isinstance(entries, dict) or not entries:
        raise EdgetrajError(f"{source}: no parameters (add [space.\"section.field\"] tables)")
    params = tuple(_param(name, entry, source) for name, entry in entries.items())
    space = Space(source, params, dict(fixed))
    seen: dict[str, str] = {}
    for p in params:
        for f in p.fields:
            if f in fixed or f in seen:
                raise EdgetrajError(f"{source}: {f} is set twice ([space.\"{p.name}\"] and "
                                    f"{'[fixed]' if f in fixed else seen[f]})")
            seen[f] = f"[space.\"{p.name}\"]"
        for value in p.candidates():
            _check_value(space, p, value)
    return space


def _check_value(space: Space, param: Param, value) -> None:
    """Refuse a value of `param` that no combination of the other parameters' values (every
    choice, both ends of a range) makes a valid config: one that is valid only with some of
    them passes, and a trial that draws an invalid combination fails with its reason."""
    try:
        space.config({param.name: value})
        return
    except EdgetrajError as e:
        alone = e
    others = [q for q in space.params if q is not param]
    combos = itertools.product(*(q.candidates() for q in others))
    for combo in itertools.islice(combos, MAX_COMBINATIONS):
        drawn = {q.name: v for q, v in zip(others, combo, strict=True)} | {param.name: value}
        try:
            space.config(drawn)
            return
        except EdgetrajError:
            continue
    _refuse(space, f"{space.source}: [space.\"{param.name}\"] {value!r}", alone)


def _check_config(space: Space, where: str) -> None:
    try:
        space.config()
    except EdgetrajError as e:
        _refuse(space, where, e)


def _refuse(space: Space, where: str, e: EdgetrajError):
    reason = str(e).removeprefix(f"{space.source}: ").removeprefix("config: ")
    raise EdgetrajError(f"{where}: {reason}") from None


def _field_default(key: str, where: str):
    """The default value of config field "section.field" (its type decides what fits)."""
    section, _, name = str(key).partition(".")
    defaults = Config().to_dict()
    if section not in defaults or name not in defaults[section]:
        raise EdgetrajError(f"{where}: unknown field {key!r} (fields are section.field, "
                            "e.g. model.lstm_layers)")
    return defaults[section][name]


def _param(name: str, entry, source: str) -> Param:
    where = f"{source}: [space.\"{name}\"]"
    if not isinstance(entry, dict):
        raise EdgetrajError(f"{where}: must be a table (e.g. choice = [1, 2])")
    extra = set(entry) - _KEYS
    kinds = [k for k in KINDS if k in entry]
    if extra:
        raise EdgetrajError(f"{where}: unknown key {sorted(extra)[0]!r} (expected one of "
                            f"{', '.join(KINDS)}, and fields or step)")
    if len(kinds) != 1:
        raise EdgetrajError(f"{where}: needs exactly one of {', '.join(KINDS)}")
    kind = kinds[0]
    fields = entry.get("fields", [name])
    if not isinstance(fields, list) or not fields or not all(isinstance(f, str) for f in fields):
        raise EdgetrajError(f"{where}: fields must be a list of section.field names")
    defaults = [_field_default(f, where) for f in fields]
    values, step = entry[kind], entry.get("step")
    if not isinstance(values, list) or not values:
        raise EdgetrajError(f"{where}: {kind} is empty (give a list of values)")
    if kind == "choice":
        if len(fields) > 1 and not all(isinstance(v, list) and len(v) == len(fields)
                                       for v in values):
            raise EdgetrajError(f"{where}: each choice must be a list of {len(fields)} values "
                                f"(one per field: {', '.join(fields)})")
        if step is not None:
            raise EdgetrajError(f"{where}: step applies to int and uniform, not choice")
        return Param(name, tuple(fields), kind, tuple(values))
    return _range_param(name, where, tuple(fields), defaults[0], kind, values, step)


def _range_param(name: str, where: str, fields: tuple, default, kind: str, values: list,
                 step) -> Param:
    if len(fields) > 1:
        raise EdgetrajError(f"{where}: a parameter of several fields must be a choice")
    number = (int, float)
    if len(values) != 2 or not all(isinstance(v, number) and not isinstance(v, bool)
                                   for v in values):
        raise EdgetrajError(f"{where}: {kind} must be [low, high]")
    low, high = values
    if not low < high:
        raise EdgetrajError(f"{where}: empty range {kind} = [{low}, {high}] (low must be "
                            "below high)")
    if isinstance(default, bool) or not isinstance(default, number):
        raise EdgetrajError(f"{where}: {fields[0]} is not a number: use choice = [...]")
    if kind == "int" and not all(isinstance(v, int) for v in values):
        raise EdgetrajError(f"{where}: int needs integer ends, got [{low}, {high}]")
    if kind != "int" and isinstance(default, int):
        raise EdgetrajError(f"{where}: {fields[0]} is an integer field: use int = "
                            f"[{int(low)}, {int(high)}]")
    if kind == "loguniform" and low <= 0:
        raise EdgetrajError(f"{where}: loguniform needs low > 0, got {low}")
    if step is not None:
        if kind == "loguniform" or not isinstance(step, number) or isinstance(step, bool) \
                or step <= 0 or (kind == "int" and not isinstance(step, int)):
            raise EdgetrajError(f"{where}: step must be a positive number (int: an integer), "
                                "and loguniform takes none")
        if abs(round((high - low) / step) * step - (high - low)) > 1e-9 * max(1, abs(high)):
            raise EdgetrajError(f"{where}: step {step} does not divide [{low}, {high}]")
    return Param(name, fields, kind, (low, high), step)


def config_toml(cfg: Config, header: str = "") -> str:
    """`cfg` as a TOML config file that `edgetraj train --config` (load_config) reads back
    to the same values: every field, [data], [model] and [train]."""
    lines = [f"# {line}".rstrip() for line in header.splitlines()]
    for section, values in cfg.to_dict().items():
        lines += ["", f"[{section}]"]
        lines += [f"{name} = {_toml_value(v)}" for name, v in values.items()]
    return "\n".join(lines).lstrip("\n") + "\n"


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)  # repr round-trips a float exactly; TOML reads 1e-05 as a float
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    return "[" + ", ".join(_toml_value(x) for x in v) + "]"
