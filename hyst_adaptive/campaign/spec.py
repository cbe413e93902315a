"""The campaign spec: a base scenario, the axes swept over it, how they combine (docs/campaigns.md).

An axis is a path into the scenario's resolved dict (``Scenario.to_dict``), such as
``faults[1].stuck``, ``plant.theta[0]``, ``controller.robust.dead_zone``,
``controller.sign.mode`` or ``communication.faults[0].delay``, with either grid values (a list
of scalars: numbers, strings, true/false or null, or ``grid: {start, stop, num}``) or a random
distribution (``random: {low, high}``, optionally ``log: true``). Grid axes combine by
``product`` (default; ``zip`` groups tie some of them together inside the product) or ``zip``
(all of them side by side); random axes are drawn ``samples`` times (seeded) and enter as one
joint axis. Each grid value is checked by the scenario's own rules (``Scenario.from_dict``) when
the spec is loaded, and every row is a scenario validated the same way before anything runs; a
refusal names the axis and value, or the row, its axis values and the scenario field.
"""
from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hyst_adaptive.core.config import ConfigError, Scenario, check_keys, load_scenario, yaml_load

__all__ = ["Axis", "CampaignSpec", "load_campaign", "parse_path", "get_path", "set_path",
           "format_values", "show_value", "MAX_ROWS", "DEFAULT_BATCH_SIZE", "COMBINE_MODES",
           "AXIS_KINDS"]

#: a campaign larger than this is refused (the spec, its rows and the summary live in memory)
MAX_ROWS = 1_000_000
#: runs per batch (the unit of work and of resume); measured in docs/results.md
DEFAULT_BATCH_SIZE = 256
COMBINE_MODES = ("product", "zip")
#: what an axis's column holds (results.rows_table): numbers (null allowed), true/false, text
AXIS_KINDS = ("number", "bool", "string")
SPEC_FIELDS = {"name", "description", "scenario", "axes", "combine", "zip", "samples", "seed",
               "batch_size", "set", "band"}
AXIS_FIELDS = {"path", "name", "values", "grid", "random"}

_TOKEN = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)|\[(-?[0-9]+)\]|(\.)")


def parse_path(path: str, where: str) -> list:
    """``faults[1].stuck`` -> ['faults', 1, 'stuck']; ConfigError naming ``where`` if malformed."""
    if not isinstance(path, str) or not path.strip():
        raise ConfigError(f"{where}: a path must be a non-empty string such as "
                          f"'faults[0].stuck', got {path!r}")
    out, pos, want_name = [], 0, True
    s = path.strip()
    while pos < len(s):
        m = _TOKEN.match(s, pos)
        if m is None:
            raise ConfigError(f"{where}: cannot parse path {path!r} at character {pos + 1} "
                              f"(write e.g. 'plant.theta[0]' or 'faults[1].stuck')")
        name, index, dot = m.groups()
        if name is not None:
            if not want_name:
                raise ConfigError(f"{where}: cannot parse path {path!r}: a '.' is missing "
                                  f"before {name!r}")
            out.append(name)
            want_name = False
        elif index is not None:
            if not out:
                raise ConfigError(f"{where}: path {path!r} must start with a field name")
            out.append(int(index))
        else:
            if want_name:
                raise ConfigError(f"{where}: cannot parse path {path!r}: empty field name")
            want_name = True
        pos = m.end()
    if want_name:
        raise ConfigError(f"{where}: path {path!r} ends with '.'")
    return out


def _describe(tokens) -> str:
    s = ""
    for t in tokens:
        s += f"[{t}]" if isinstance(t, int) else (("." if s else "") + t)
    return s


def _walk(d, tokens, path: str, where: str):
    """The container holding the last token, after checking that every step exists."""
    cur = d
    for k, tok in enumerate(tokens[:-1] + [tokens[-1]]):
        here = _describe(tokens[:k]) or "the scenario"
        last = k == len(tokens) - 1
        if isinstance(tok, int):
            if not isinstance(cur, list):
                raise ConfigError(f"{where}: path {path!r}: {here} is not a list, it cannot "
                                  f"take the index [{tok}]")
            if not 0 <= tok < len(cur):
                raise ConfigError(f"{where}: path {path!r}: index [{tok}] is out of range "
                                  f"({here} has {len(cur)} entries)")
        else:
            if not isinstance(cur, dict):
                raise ConfigError(f"{where}: path {path!r}: {here} is not a mapping, it has no "
                                  f"field {tok!r}")
            if tok not in cur:
                known = ", ".join(sorted(map(str, cur)))
                raise ConfigError(f"{where}: path {path!r}: {here} has no field {tok!r} "
                                  f"(fields: {known})")
        if last:
            return cur
        cur = cur[tok]
    return cur


def get_path(d: dict, tokens, path: str = "", where: str = "path"):
    return _walk(d, tokens, path or _describe(tokens), where)[tokens[-1]]


def set_path(d: dict, tokens, value, path: str = "", where: str = "path",
             whole: bool = False) -> None:
    """Set the field at ``tokens`` in ``d`` (which must exist in the resolved scenario); an
    axis sets one value, ``set`` (``whole``) may also replace a list or a section."""
    holder = _walk(d, tokens, path or _describe(tokens), where)
    old = holder[tokens[-1]]
    if isinstance(old, (dict, list)) and not whole:
        raise ConfigError(f"{where}: path {path!r} is a whole {type(old).__name__}; an axis sets "
                          f"one scalar field (e.g. {path}[0] or {path}.<field>)")
    holder[tokens[-1]] = value


def _num(v, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{where}: must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise ConfigError(f"{where}: {v!r} is not finite")
    return v


def _scalar(v, where: str):
    """An axis value: a number (ints stay ints: an actuator index), a string, true/false or
    null. Which of them a field takes is the scenario's rule (checked per value, see
    CampaignSpec); a list or a mapping is never one field's value."""
    if v is None or isinstance(v, (bool, str, int)):
        return v
    if isinstance(v, float):
        return _num(v, where)
    raise ConfigError(f"{where}: an axis value must be a scalar (a number, a string, true/false "
                      f"or null), got {v!r}")


def show_value(v, quote: bool = False) -> str:
    """An axis value as the messages and the summary show it (YAML spelling; ``quote``: a
    string in quotes, told apart from a number)."""
    if isinstance(v, str) and quote:
        return repr(v)
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def format_values(values: dict) -> str:
    """``u_stuck = -8, mode = sat``: one row's axis values."""
    return ", ".join(f"{k} = {show_value(v)}" for k, v in values.items())


def _value_key(v):
    """A hashable key telling axis values apart (1 and 1.0 are one value, True is not 1)."""
    return (type(v).__name__ if isinstance(v, (bool, str)) or v is None else "number", v)


@dataclass
class Axis:
    """One swept field: ``path`` into the scenario, grid ``values`` or a ``random`` draw."""

    path: str
    name: str = ""
    values: list | None = None
    random: dict | None = None
    index: int = 0

    def __post_init__(self):
        w = f"axes[{self.index}]"
        self.tokens = parse_path(self.path, f"{w}.path")
        self.name = self.name or self.path
        if not isinstance(self.name, str):
            raise ConfigError(f"{w}.name: must be a string, got {self.name!r}")
        if (self.values is None) == (self.random is None):
            raise ConfigError(f"{w}: give exactly one of 'values' (a list), 'grid' "
                              f"({{start, stop, num}}) or 'random' ({{low, high}})")
        if self.values is not None:
            if not isinstance(self.values, list) or not self.values:
                raise ConfigError(f"{w}.values: must be a non-empty list of scalars (numbers, "
                                  f"strings, true/false or null)")
            self.values = [_scalar(v, f"{w}.values[{k}]") for k, v in enumerate(self.values)]
        else:
            r = self.random
            if not isinstance(r, dict):
                raise ConfigError(f"{w}.random: must be a mapping {{low, high[, log]}}")
            unknown = set(r) - {"low", "high", "log"}
            if unknown or not {"low", "high"} <= set(r):
                raise ConfigError(f"{w}.random: needs low and high (and optionally log), got "
                                  f"{', '.join(sorted(map(str, r)))}")
            lo, hi = _num(r["low"], f"{w}.random.low"), _num(r["high"], f"{w}.random.high")
            if not lo < hi:
                raise ConfigError(f"{w}.random: low = {lo:g} must be below high = {hi:g}")
            log = r.get("log", False)
            if not isinstance(log, bool):
                raise ConfigError(f"{w}.random.log: must be true or false, got {log!r}")
            if log and lo <= 0:
                raise ConfigError(f"{w}.random.low: a log-uniform draw needs low > 0, got {lo:g}")
            self.random = {"low": lo, "high": hi, "log": log}

    @classmethod
    def from_dict(cls, d, index: int) -> "Axis":
        w = f"axes[{index}]"
        if not isinstance(d, dict):
            raise ConfigError(f"{w}: must be a mapping with a path and values/grid/random")
        check_keys(d, AXIS_FIELDS, w, {"path"})
        given = [k for k in ("values", "grid", "random") if k in d]
        if len(given) != 1:
            raise ConfigError(f"{w}: give exactly one of values, grid or random, got "
                              f"{', '.join(given) or 'none'}")
        values = d.get("values")
        if "grid" in d:
            g = d["grid"]
            if not isinstance(g, dict) or set(g) != {"start", "stop", "num"}:
                raise ConfigError(f"{w}.grid: must be {{start, stop, num}}, got {g!r}")
            a, b = _num(g["start"], f"{w}.grid.start"), _num(g["stop"], f"{w}.grid.stop")
            num = g["num"]
            if isinstance(num, bool) or not isinstance(num, int) or num < 1:
                raise ConfigError(f"{w}.grid.num: must be an integer >= 1, got {num!r}")
            values = [float(v) for v in np.linspace(a, b, num)]
        return cls(path=d["path"], name=d.get("name", ""), values=values,
                   random=d.get("random"), index=index)

    @property
    def kind(self) -> str:
        """What its column holds (AXIS_KINDS): ``number`` (random axes, numbers with or without
        null), ``bool`` (true/false, null allowed), ``string`` otherwise (text, or a mix such as
        an expression field given as 0.1 and 'sin(t)')."""
        if self.values is None:
            return "number"
        given = [v for v in self.values if v is not None]
        if given and all(isinstance(v, bool) for v in given):
            return "bool"
        if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in given):
            return "number"
        return "string"

    def to_dict(self) -> dict:
        out = {"path": self.path, "name": self.name}
        if self.values is not None:
            out["values"] = list(self.values)
        else:
            out["random"] = dict(self.random)
        return out


@dataclass
class CampaignSpec:
    """A validated campaign: the base scenario (resolved dict), the axes and how they combine.

    ``rows()`` lists the axis values of every run; ``scenario_dict(values)`` the scenario of one
    row; ``validate()`` builds every row's Scenario (ConfigError naming the row, its axis values
    and the field on the first refusal). ``zip_groups`` (the spec's ``zip``) lists groups of
    grid axes, by name, tied together inside a ``product``."""

    scenario: dict
    axes: list
    name: str = "campaign"
    description: str = ""
    combine: str = "product"
    samples: int | None = None
    seed: int = 0
    batch_size: int = DEFAULT_BATCH_SIZE
    set: dict = field(default_factory=dict)
    band: float = 0.02
    #: where the base scenario came from (for campaign.json; the resolved dict is what runs)
    scenario_source: str = ""
    zip_groups: list = field(default_factory=list)

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ConfigError(f"name: must be a non-empty string, got {self.name!r}")
        if self.combine not in COMBINE_MODES:
            raise ConfigError(f"combine: must be one of {', '.join(COMBINE_MODES)}, got "
                              f"{self.combine!r}")
        if not isinstance(self.axes, list) or not self.axes:
            raise ConfigError("axes: a campaign needs at least one axis")
        self.axes = [a if isinstance(a, Axis) else Axis.from_dict(a, k)
                     for k, a in enumerate(self.axes)]
        names = [a.name for a in self.axes]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ConfigError(f"axes: two axes have the same name/path {dup[0]!r}")
        for bs_name, v in (("batch_size", self.batch_size), ("seed", self.seed)):
            if isinstance(v, bool) or not isinstance(v, int) or (v < 1 if bs_name ==
                                                                  "batch_size" else v < 0):
                raise ConfigError(f"{bs_name}: must be an integer "
                                  f"{'>= 1' if bs_name == 'batch_size' else '>= 0'}, got {v!r}")
        self.band = _num(self.band, "band")
        if self.band <= 0:
            raise ConfigError(f"band: the recovery band must be > 0, got {self.band:g}")
        rnd = [a for a in self.axes if a.random is not None]
        if rnd:
            if (isinstance(self.samples, bool) or not isinstance(self.samples, int)
                    or self.samples < 1):
                raise ConfigError(f"samples: random axes ({rnd[0].name}) need samples, an "
                                  f"integer >= 1, got {self.samples!r}")
        elif self.samples is not None:
            raise ConfigError("samples: only random axes are drawn; the grid axes here set the "
                              "number of runs (remove samples)")
        if not isinstance(self.set, dict):
            raise ConfigError("set: must be a mapping of path: value")
        # every path must exist in the resolved base scenario
        base = copy.deepcopy(self.scenario)
        for path, value in self.set.items():
            set_path(base, parse_path(path, f"set.{path}"), copy.deepcopy(value), path,
                     f"set.{path}", whole=True)
        try:
            Scenario.from_dict(base)
        except ConfigError as exc:
            raise ConfigError(f"set: the base scenario with these changes is refused: {exc}"
                              ) from None
        for a in self.axes:
            get_path(base, a.tokens, a.path, f"axes[{a.index}] ({a.name})")
            set_path(copy.deepcopy(base), a.tokens, 0.0, a.path, f"axes[{a.index}] ({a.name})")
        self._base = base
        self._factors = self._make_factors()
        count = self.row_count()
        if count > MAX_ROWS:
            raise ConfigError(f"axes: the campaign has {count:,} rows, more than {MAX_ROWS:,}")
        self._check_values()

    def _make_factors(self) -> list:
        """The axes as crossed factors, in row order (the first varies slowest): each factor is
        a list of grid axes taken side by side, and ``None`` stands for the random draws."""
        grid = [a for a in self.axes if a.values is not None]
        rnd = [a for a in self.axes if a.random is not None]
        groups = self.zip_groups
        if not isinstance(groups, list) or not all(isinstance(g, list) for g in groups):
            raise ConfigError("zip: must be a list of groups, each a list of axis names "
                              "(e.g. zip: [[u_stuck, t_f]])")
        if groups and self.combine == "zip":
            raise ConfigError("zip: combine: zip already ties every axis together; zip groups "
                              "tie some axes inside combine: product")
        if self.combine == "zip":
            lens = {len(a.values) for a in grid}
            if rnd:
                lens.add(self.samples)
            if len(lens) > 1:
                raise ConfigError(f"combine: zip needs axes of one length, got "
                                  + ", ".join(f"{a.name} {len(a.values)}" for a in grid)
                                  + (f", samples {self.samples}" if rnd else ""))
            return [grid + ([None] if rnd else [])]
        by_name = {a.name: a for a in self.axes}
        member: dict[str, int] = {}
        for k, g in enumerate(groups):
            w = f"zip[{k}]"
            if len(g) < 2:
                raise ConfigError(f"{w}: a zip group ties two or more axes, got {g!r}")
            for nm in g:
                if not isinstance(nm, str) or nm not in by_name:
                    raise ConfigError(f"{w}: {nm!r} is not an axis name (axes: "
                                      f"{', '.join(by_name)})")
                if by_name[nm].random is not None:
                    raise ConfigError(f"{w}: {nm} is a random axis; the random axes are drawn "
                                      f"together already (samples), a zip group ties grid axes")
                if nm in member:
                    where = "twice" if member[nm] == k else f"also in zip[{member[nm]}]"
                    raise ConfigError(f"{w}: axis {nm} is {where}; an axis is in one group")
                member[nm] = k
            lens = {len(by_name[nm].values) for nm in g}
            if len(lens) > 1:
                raise ConfigError(f"{w}: the axes of a zip group need one length, got "
                                  + ", ".join(f"{nm} {len(by_name[nm].values)}" for nm in g))
        factors, seen = [], set()
        for a in grid:                      # a group enters where its first axis is listed
            if a.name in member:
                k = member[a.name]
                if k not in seen:
                    seen.add(k)
                    factors.append([by_name[nm] for nm in groups[k]])
            else:
                factors.append([a])
        if rnd:
            factors.append([None])
        return factors

    def _factor_len(self, f: list) -> int:
        a = next((x for x in f if x is not None), None)
        return len(a.values) if a is not None else self.samples

    def _check_values(self) -> None:
        """Each grid value (a zip group's values together) set on the base scenario and checked
        by the scenario's rules, so that a value the field cannot take (a sign mode that does not
        exist, a string where a number goes, rho = 1.5) is named with its axis before any row is
        built. A value refused there only because of the base's other fields (which other axes
        change) is checked again in the first row that holds it; every row is validated in full
        later (plan_batches)."""
        seen = set()
        rows = None
        for f in self._factors:
            axes = [a for a in f if a is not None]
            if not axes:
                continue
            for j in range(len(axes[0].values)):
                vals = {a.name: a.values[j] for a in axes}
                key = tuple(_value_key(v) for v in vals.values())
                if (tuple(vals), key) in seen:
                    continue
                seen.add((tuple(vals), key))
                d = copy.deepcopy(self._base)
                for a in axes:
                    set_path(d, a.tokens, vals[a.name], a.path, f"axes[{a.index}] ({a.name})")
                try:
                    Scenario.from_dict(d)
                    continue
                except ConfigError as exc:
                    first_error = exc
                if rows is None:
                    rows = self.rows()
                row = next(r for r in rows if all(_value_key(r[nm]) == _value_key(v)
                                                  for nm, v in vals.items()))
                try:
                    Scenario.from_dict(self.scenario_dict(row))
                    continue
                except ConfigError:
                    pass
                if len(axes) == 1:
                    a = axes[0]
                    at = (f"axes[{a.index}] ({a.name}): value {show_value(vals[a.name], True)} "
                          f"(values[{j}])")
                else:
                    at = f"zipped axes ({', '.join(vals)}): entry {j} ({format_values(vals)})"
                raise ConfigError(f"{at}: {first_error}") from None

    # ------------------------------------------------------------------ rows
    def row_count(self) -> int:
        return math.prod(self._factor_len(f) for f in self._factors)

    def _random_draws(self) -> dict:
        rng = np.random.default_rng(self.seed)
        out = {}
        for a in self.axes:
            if a.random is None:
                continue
            lo, hi = a.random["low"], a.random["high"]
            if a.random["log"]:
                out[a.name] = np.exp(rng.uniform(math.log(lo), math.log(hi), self.samples))
            else:
                out[a.name] = rng.uniform(lo, hi, self.samples)
        return out

    def rows(self) -> list[dict]:
        """The axis values of every run, in row order (the first factor varies slowest; a zip
        group is one factor, where its first axis is listed; the random draws come last)."""
        draws = self._random_draws()
        entries = []
        for f in self._factors:
            n = self._factor_len(f)
            cols = []
            for a in f:
                if a is None:
                    cols += [(nm, [float(v) for v in draws[nm]]) for nm in draws]
                else:
                    cols.append((a.name, a.values))
            entries.append([{nm: vals[j] for nm, vals in cols} for j in range(n)])
        order = [a.name for a in self.axes]
        rows = []
        for combo in itertools.product(*entries):
            r = {}
            for part in combo:
                r.update(part)
            rows.append({nm: r[nm] for nm in order})
        return rows

    def scenario_dict(self, values: dict) -> dict:
        d = copy.deepcopy(self._base)
        for a in self.axes:
            set_path(d, a.tokens, values[a.name], a.path, f"axes[{a.index}] ({a.name})")
        return d

    def row_scenario(self, values: dict, row: int | None = None) -> Scenario:
        """The validated scenario of one row; ConfigError naming the row and the field."""
        try:
            return Scenario.from_dict(self.scenario_dict(values))
        except ConfigError as exc:
            shown = format_values(values)
            at = f"row {row} ({shown})" if row is not None else f"({shown})"
            raise ConfigError(f"{at}: {exc}") from None

    def validate(self, progress=None) -> list[Scenario]:
        """Every row's Scenario, or ConfigError on the first row the scenario rules refuse."""
        rows = self.rows()
        out = []
        for i, r in enumerate(rows):
            out.append(self.row_scenario(r, i))
            if progress is not None:
                progress(i + 1, len(rows))
        return out

    # ------------------------------------------------------------------ (de)serialise
    def to_dict(self) -> dict:
        return {"name": self.name, "description": self.description,
                "scenario": self.scenario, "scenario_source": self.scenario_source,
                "axes": [a.to_dict() for a in self.axes], "combine": self.combine,
                **({"zip": [list(g) for g in self.zip_groups]} if self.zip_groups else {}),
                "samples": self.samples, "seed": self.seed, "batch_size": self.batch_size,
                "set": dict(self.set), "band": self.band}

    def digest(self) -> str:
        """A hash of what decides the rows and their results (resume refuses a changed spec)."""
        d = self.to_dict()
        d.pop("description")
        d.pop("scenario_source")
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]

    @classmethod
    def from_dict(cls, d: dict, base_dir: Path | None = None) -> "CampaignSpec":
        """A spec mapping; ``scenario`` is a path (relative to ``base_dir``) or a mapping."""
        if not isinstance(d, dict):
            raise ConfigError("campaign: a spec must be a YAML mapping")
        unknown = set(d) - SPEC_FIELDS - {"scenario_source"}
        if unknown:
            raise ConfigError(f"campaign: unknown field(s) {', '.join(sorted(map(str, unknown)))}"
                              f" (allowed: {', '.join(sorted(SPEC_FIELDS))})")
        for req in ("scenario", "axes"):
            if req not in d:
                raise ConfigError(f"campaign: missing required field {req}")
        src = d["scenario"]
        source = d.get("scenario_source", "")
        if isinstance(src, str):
            p = Path(src)
            if not p.is_absolute() and base_dir is not None:
                cand = base_dir / p
                p = cand if cand.exists() or not p.exists() else p
            try:
                sc = load_scenario(p)
            except ConfigError as exc:
                raise ConfigError(f"scenario: {exc}") from None
            source = str(src)
        elif isinstance(src, dict):
            try:
                sc = Scenario.from_dict(src)
            except ConfigError as exc:
                raise ConfigError(f"scenario: {exc}") from None
        else:
            raise ConfigError(f"scenario: must be a scenario file path or a mapping, got {src!r}")
        kw = {k: d[k] for k in ("name", "description", "combine", "samples", "seed",
                                "batch_size", "band") if k in d and d[k] is not None}
        if "name" not in kw:
            kw["name"] = sc.name + "_campaign"
        return cls(scenario=sc.to_dict(), axes=d["axes"], set=d.get("set") or {},
                   scenario_source=source, zip_groups=d.get("zip") or [], **kw)


def load_campaign(path) -> CampaignSpec:
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read campaign spec {path}: {exc}") from None
    data = yaml_load(text, str(path))
    return CampaignSpec.from_dict(data, path.parent)
