"""Scenario files: find them, read them through `extends`, apply overrides, validate them, show them.

A scenario is named by a path or by a shipped name (``paper``, the files of
configs/ installed as the package `slungload.configs`).  A file may
``extends = "paper.toml"`` another (relative to itself, else a shipped name)
and state only what differs: tables merge key by key, arrays (``[[disturbance]]``
too) are replaced whole, a table that changes its ``kind`` replaces the base's,
and ``name`` is not inherited (it defaults to the file's stem).  Overrides
(``--set KEY=VALUE``, `apply_overrides`) change the resolved document, never the TOML text; the whole document is validated
afterwards against `slungload.io.schema`, and the first error becomes one
`ConfigError` line naming the key path (with a "did you mean" for unknown
keys).

This module imports pydantic only when it validates, so a parser that adds
``--set`` stays cheap.
"""

from __future__ import annotations

import argparse
import copy
import difflib
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from slungload.errors import ConfigError

SHIPPED_PACKAGE = "slungload.configs"


# ------------------------------------------------------------------------------------------------ finding files

def shipped_dir() -> Path:
    """The directory of the shipped configs (configs/ of a checkout, slungload/configs/ when installed)."""
    return Path(str(resources.files(SHIPPED_PACKAGE)))


def shipped_names() -> list[str]:
    return sorted(p.stem for p in shipped_dir().glob("*.toml"))


def locate(source: str | Path, relative_to: Path | None = None) -> Path:
    """The file `source` names: a path (relative to `relative_to`'s directory if given), else a shipped name."""
    p = Path(source)
    candidate = relative_to.parent / p if relative_to is not None and not p.is_absolute() else p
    if candidate.is_file():
        return candidate
    if p.parent == Path("."):  # a bare name: paper or paper.toml
        shipped = shipped_dir() / (p.name if p.suffix == ".toml" else f"{p.name}.toml")
        if shipped.is_file():
            return shipped
    raise ConfigError("", f"cannot read config {source}: no such file, and not a shipped config "
                          f"({', '.join(shipped_names())})")


def read_document(source: str | Path) -> dict:
    """The document `source` names, with its `extends` chain resolved and its `name` set (default: the stem)."""
    path = locate(source)
    doc = _resolve(path, ())
    doc.setdefault("name", path.stem)
    return doc


def _resolve(path: Path, chain: tuple[Path, ...]) -> dict:
    here = path.resolve()
    if here in chain:
        raise ConfigError("extends", "cycle: " + " -> ".join(str(p) for p in (*chain, here)))
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError("", f"cannot read config {path}: {exc.strerror}") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("", f"{path}: not valid TOML: {exc}") from None
    base = doc.pop("extends", None)
    if base is None:
        return doc
    if not isinstance(base, str):
        raise ConfigError("extends", f"expected a file name or a shipped config name, got {base!r} in {path}")
    parent = _resolve(locate(base, relative_to=path), (*chain, here))
    parent.pop("name", None)  # a name belongs to its file
    return merge(parent, doc)


def merge(base: dict, over: dict) -> dict:
    """`base` with `over` on top: tables merge key by key, anything else (arrays too) is replaced whole.

    A table that changes its `kind` (a reference signal) is replaced whole too: its keys belong to the kind.
    """
    out = dict(base)
    for key, value in over.items():
        old = out.get(key)
        if isinstance(value, dict) and isinstance(old, dict) and value.get("kind", old.get("kind")) == old.get("kind"):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


# --------------------------------------------------------------------------------------------------- overrides

_SEGMENT = re.compile(r"^(?P<name>[A-Za-z0-9_-]+)(?:\[(?P<index>[0-9]+)\])?$")


def apply_overrides(doc: dict, overrides, share: bool = False) -> dict:
    """A copy of `doc` with `overrides` set: a mapping (or pairs) of dotted keys to values.

    ``{"controller.type": "lqr", "disturbance[0].seed": 3}``; missing tables are created.  With `share`, only
    the tables and arrays on the overrides' paths are copied, the rest is shared with `doc` (a study's
    thousands of samples; neither document may be changed afterwards).
    """
    out = dict(doc) if share else copy.deepcopy(doc)
    items = overrides.items() if isinstance(overrides, dict) else (overrides or ())
    for key, value in items:
        node = out
        parts = key.split(".")
        for depth, part in enumerate(parts):
            m = _SEGMENT.match(part)
            if m is None:
                raise ConfigError(key, "not a key path (table.key, array[index].key)")
            name, index, last = m["name"], m["index"], depth == len(parts) - 1
            if not isinstance(node, dict):
                raise ConfigError(".".join(parts[:depth]), f"is not a table, cannot set {key}")
            if index is None:
                if last:
                    node[name] = value
                else:
                    node = _own(node, name, share) if name in node else node.setdefault(name, {})
                continue
            items_ = _own(node, name, share) if name in node else None
            if not isinstance(items_, list) or int(index) >= len(items_):
                count = len(items_) if isinstance(items_, list) else 0
                raise ConfigError(".".join((*parts[:depth], part)), f"no such element (the array has {count})")
            if last:
                items_[int(index)] = value
            else:
                node = _own(items_, int(index), share)
    return out


def _own(container, at, share: bool):
    """`container[at]`, first replaced by a shallow copy of it when `share` (so that the shared original stays)."""
    child = container[at]
    if share and isinstance(child, (dict, list)):
        child = container[at] = type(child)(child) if type(child) in (dict, list) else copy.copy(child)
    return child


def parse_override(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` -> (key, value); VALUE is read as a TOML value (``500``, ``true``, ``[1, 2]``), else a string."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE (e.g. controller.type=lqr), got {text!r}")
    try:
        return key, tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        return key, value.strip()


def add_set_argument(parser) -> None:
    """The repeatable ``--set KEY=VALUE`` of every program that takes a scenario (into ``args.overrides``)."""
    parser.add_argument("--set", dest="overrides", action="append", default=[], type=parse_override,
                        metavar="KEY=VALUE", help="override a config key after `extends`, before validation, "
                        "e.g. --set controller.type=lqr (VALUE is a TOML value, else a string); repeatable")


# -------------------------------------------------------------------------------------------------- validation

@dataclass(frozen=True)
class Resolved:
    """A scenario as read: where from, the document after extends and overrides, and its validated model."""

    path: str
    document: dict
    config: object  # slungload.io.schema.ScenarioConfig


def load(source: str | Path, overrides=None) -> Resolved:
    """Read `source` (a path or a shipped name), apply `overrides`, validate the whole scenario."""
    path = locate(source)
    doc = apply_overrides(read_document(path), overrides)
    return Resolved(str(path), doc, validate(doc, str(path)))


def validate(doc: dict, path: str = "<config>"):
    """The `ScenarioConfig` of a document (`name` defaults to the stem of `path`); errors name the key."""
    from pydantic import ValidationError

    from slungload.io.schema import ScenarioConfig

    try:
        return ScenarioConfig.model_validate({"name": Path(path).stem, **doc})
    except ValidationError as exc:
        raise config_error(exc, ScenarioConfig) from None


def config_error(exc, root) -> ConfigError:
    """The first error of a pydantic `ValidationError` as one line naming its key path; unknown keys first."""
    errors = sorted(exc.errors(), key=lambda e: e["type"] != "extra_forbidden")
    err = errors[0]
    key, parent = _key_path(root, err["loc"])
    kind, ctx, got = err["type"], err.get("ctx") or {}, err.get("input")
    if kind == "extra_forbidden":
        name = str(err["loc"][-1])
        known = _keys(parent) if parent is not None else []
        close = difflib.get_close_matches(name, known, n=1)
        what = "unknown section" if len(err["loc"]) == 1 else "unknown key"
        hint = f"did you mean {close[0]}?" if close else f"known: {', '.join(known)}"
        return ConfigError(key, f"{what} ({hint})")
    if kind in ("union_tag_invalid", "union_tag_not_found"):
        key = f"{key}.kind"
        if kind == "union_tag_not_found":
            return ConfigError(key, "missing required key")
        return ConfigError(key, f"must be one of {ctx['expected_tags'].replace(chr(39), '')}; got {ctx['tag']!r}")
    if kind == "value_error":
        cause = ctx.get("error")
        field = getattr(cause, "field", None)
        return ConfigError(f"{key}.{field}" if key and field else field or key, str(cause))
    return ConfigError(key, _message(kind, ctx, got, err["msg"]))


def _message(kind: str, ctx: dict, got, default: str) -> str:
    if kind == "missing":
        return "missing required key"
    if kind == "greater_than":
        return f"must be positive, got {got}" if ctx["gt"] == 0 else f"must be > {ctx['gt']:g}, got {got}"
    bound = {"greater_than_equal": (">=", "ge"), "less_than_equal": ("<=", "le"), "less_than": ("<", "lt")}
    if kind in bound:
        op, name = bound[kind]
        return f"must be {op} {ctx[name]:g}, got {got}"
    if kind == "finite_number":
        return f"must be finite, got {got}"
    if kind == "literal_error":
        choices = [c.strip(" '") for c in re.split(r",| or ", ctx["expected"]) if c.strip(" '")]
        close = difflib.get_close_matches(str(got), choices, n=1) if isinstance(got, str) else []
        return f"must be one of {', '.join(choices)}; got {got!r}" + (f" (did you mean {close[0]}?)" if close else "")
    if kind in ("too_short", "too_long"):
        return f"expected {ctx.get('min_length', ctx.get('max_length'))} values, got {ctx['actual_length']}"
    expected = {"float_type": "a number", "int_type": "an integer", "int_from_float": "an integer",
                "bool_type": "true or false", "string_type": "a string", "list_type": "a list",
                "model_type": "a table", "model_attributes_type": "a table", "dict_type": "a table"}
    if kind in expected:
        return f"expected {expected[kind]}, got {got!r}"
    return default


def _unwrap(tp):
    while True:
        origin = typing.get_origin(tp)
        if origin is typing.Annotated:
            tp = typing.get_args(tp)[0]
        elif origin in (typing.Union, types.UnionType):
            members = [a for a in typing.get_args(tp) if a is not type(None)]
            if len(members) != 1:
                return tp
            tp = members[0]
        else:
            return tp


def _is_model(tp) -> bool:
    return isinstance(tp, type) and hasattr(tp, "model_fields")


def _keys(model) -> list[str]:
    return [f.alias or name for name, f in model.model_fields.items()]


def _key_path(root, loc) -> tuple[str, type | None]:
    """The TOML key path of a pydantic error location, and the model holding its last key.

    Locations carry the tag of a discriminated union (``reference.F.sinusoid.period``); keys do not.
    """
    tp, key, parent = root, "", None
    for item in loc:
        tp = _unwrap(tp)
        if isinstance(item, int):
            key += f"[{item}]"
            tp = typing.get_args(tp)[0] if typing.get_origin(tp) is list else None
        elif _is_model(tp):
            parent = tp
            field = next((f for n, f in tp.model_fields.items() if (f.alias or n) == item), None)
            key = f"{key}.{item}" if key else str(item)
            tp = field.annotation if field is not None else None
        elif typing.get_origin(tp) in (typing.Union, types.UnionType):
            tp = next((m for m in typing.get_args(tp) if _is_model(m) and "kind" in m.model_fields
                       and item in typing.get_args(m.model_fields["kind"].annotation)), None)
        else:
            key = f"{key}.{item}" if key else str(item)
            tp = None
    return key, parent


def world(resolved: Resolved):
    """The `slungload.scenario.World` of a validated scenario: the plant defaults to the controller's model."""
    import numpy as np

    from slungload.params import PhysicalParams
    from slungload.references import Hold, Reference3D, Sinusoid, Transport
    from slungload.scenario import Disturbance, Limits, World

    cfg = resolved.config
    v, p = cfg.vehicle, cfg.plant
    params = ("M", "m_c", "l", "g", "I_theta")
    model = PhysicalParams(**{k: getattr(v, k) for k in params})
    plant = PhysicalParams(**{k: getattr(v, k) if getattr(p, k) is None else getattr(p, k) for k in params})
    limits = Limits(u1_max=v.u1_max, tau_max=v.tau_max)
    plant_limits = Limits(u1_max=v.u1_max if p.u1_max is None else p.u1_max,
                          tau_max=v.tau_max if p.tau_max is None else p.tau_max)
    signals = {"sinusoid": Sinusoid, "hold": Hold, "transport": Transport}

    def signal(s):
        return signals[s.kind](**s.model_dump(exclude={"kind"}))

    disturbances = [Disturbance(**d.model_dump(exclude={"stop"}), stop=math.inf if d.stop is None else d.stop)
                    for d in cfg.disturbance]
    given = np.array(cfg.initial.state) if cfg.initial.mode == "state" else None
    return World(path=resolved.path, name=cfg.name, model=model, limits=limits, plant=plant,
                 plant_limits=plant_limits, plant_rate_hz=p.rate_hz,
                 reference3d=Reference3D(F_n=signal(cfg.reference.F), F_e=signal(cfg.reference.F_e),
                                         z=signal(cfg.reference.z), yaw=signal(cfg.reference.yaw)),
                 initial_mode=cfg.initial.mode, initial_state_given=given, disturbances=disturbances,
                 duration=cfg.simulation.duration, model_kind=cfg.world.model, J=p.inertia(v))


# ---------------------------------------------------------------------------------------------------- showing

def write_resolved(source: str | Path, overrides, path: Path) -> Path:
    """Validate `source` with `overrides` and write it to `path` as one self-contained file (no extends)."""
    text = render(load(source, overrides).config)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def render(config) -> str:
    """The validated scenario as TOML, one ``key = value  # unit, meaning`` line per leaf (defaults included)."""
    lines = [f"# {config.name}: the resolved scenario (after extends and overrides, defaults filled in); SI units"]
    _render_table(config, "", lines, array=False)
    return "\n".join(lines) + "\n"


def _render_table(model, prefix: str, lines: list, array: bool) -> None:
    from slungload.io.schema import unit

    cls, leaves, tables = type(model), [], []
    for name, field in cls.model_fields.items():
        key, value = field.alias or name, getattr(model, name)
        meaning = ", ".join(s for s in (unit(cls, name), field.description or "") if s)
        if _is_model(type(value)):
            tables.append((key, [value], False))
        elif isinstance(value, list) and value and _is_model(type(value[0])):
            tables.append((key, value, True))
        elif isinstance(value, dict) and value and _is_model(type(next(iter(value.values())))):
            tables.extend((f"{key}.{k}", [v], False) for k, v in value.items())  # [sitl.faults.links.1]
        elif isinstance(value, list) and not value and key == "disturbance":
            leaves.append(f"# {key}: none")
        elif value is None:
            if key != "extends":
                leaves.append(f"# {key} not set: {meaning}")
        else:
            leaves.append(f"{f'{key} = {_toml_value(value)}':<36}  # {meaning}".rstrip(" #"))
    if prefix and (leaves or array):
        lines.append("")
        lines.append(f"[[{prefix}]]" if array else f"[{prefix}]")
    lines.extend(leaves)
    for key, items, is_array in tables:
        for item in items:
            _render_table(item, f"{prefix}.{key}" if prefix else key, lines, is_array)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return str(v)
