"""TOML configuration: read, validate every key, and build the scenario objects.

A bad config fails before anything runs, with a message that names the key
(``companion.errors.ConfigError``).  The schema, with units, is documented in
docs/configuration.md and in the shipped files under configs/.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slungload.params import PhysicalParams

from companion.controllers import (
    Channel, Controller, LqrController, LqrSettings, SlidingModeController, SlidingModeSettings, paper_settings,
)
from companion.controllers.gains import surface_coefficients
from companion.controllers.sliding import SWITCHING
from companion.errors import ConfigError
from companion.references import Hold, Reference, Signal, Sinusoid, Transport

_MISSING = object()


class Section:
    """A TOML table being validated: typed getters that name the key, and a check for unknown keys."""

    def __init__(self, data, path: str):
        if not isinstance(data, dict):
            raise ConfigError(path, f"expected a table, got {type(data).__name__}")
        self.data = data
        self.path = path
        self._used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default=_MISSING):
        self._used.add(name)
        if name not in self.data:
            if default is _MISSING:
                raise ConfigError(self.key(name), "missing required key")
            return default
        return self.data[name]

    def number(self, name: str, default=_MISSING, *, positive=False, nonneg=False, lo=None, hi=None) -> float:
        v = self.raw(name, default)
        if name not in self.data:
            return v  # defaults are trusted
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(self.key(name), f"expected a number, got {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise ConfigError(self.key(name), f"must be finite, got {v}")
        if positive and v <= 0:
            raise ConfigError(self.key(name), f"must be positive, got {v}")
        if nonneg and v < 0:
            raise ConfigError(self.key(name), f"must be >= 0, got {v}")
        if lo is not None and v < lo:
            raise ConfigError(self.key(name), f"must be >= {lo}, got {v}")
        if hi is not None and v > hi:
            raise ConfigError(self.key(name), f"must be <= {hi}, got {v}")
        return v

    def integer(self, name: str, default=_MISSING, *, lo=None, hi=None) -> int:
        v = self.raw(name, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(self.key(name), f"expected an integer, got {v!r}")
        if lo is not None and v < lo:
            raise ConfigError(self.key(name), f"must be >= {lo}, got {v}")
        if hi is not None and v > hi:
            raise ConfigError(self.key(name), f"must be <= {hi}, got {v}")
        return v

    def boolean(self, name: str, default=_MISSING) -> bool:
        v = self.raw(name, default)
        if not isinstance(v, bool):
            raise ConfigError(self.key(name), f"expected true or false, got {v!r}")
        return v

    def string(self, name: str, default=_MISSING, choices=None) -> str:
        v = self.raw(name, default)
        if not isinstance(v, str):
            raise ConfigError(self.key(name), f"expected a string, got {v!r}")
        if choices is not None and v not in choices:
            raise ConfigError(self.key(name), f"must be one of {', '.join(choices)}; got {v!r}")
        return v

    def numbers(self, name: str, length=None, default=_MISSING) -> list[float]:
        v = self.raw(name, default)
        if not isinstance(v, list):
            raise ConfigError(self.key(name), f"expected a list of numbers, got {v!r}")
        if length is not None and len(v) != length:
            raise ConfigError(self.key(name), f"expected {length} numbers, got {len(v)}")
        for x in v:
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                raise ConfigError(self.key(name), f"expected finite numbers, got {x!r}")
        return [float(x) for x in v]

    def table(self, name: str, required=True) -> "Section | None":
        v = self.raw(name, _MISSING if required else None)
        return None if v is None else Section(v, self.key(name))

    def tables(self, name: str) -> list["Section"]:
        v = self.raw(name, [])
        if not isinstance(v, list):
            raise ConfigError(self.key(name), "expected an array of tables ([[...]])")
        return [Section(item, f"{self.key(name)}[{i}]") for i, item in enumerate(v)]

    def done(self) -> None:
        unknown = sorted(set(self.data) - self._used)
        if unknown:
            raise ConfigError(self.key(unknown[0]), "unknown key" + (
                f" (also unknown: {', '.join(unknown[1:])})" if len(unknown) > 1 else ""))


@dataclass(frozen=True)
class Limits:
    u1_max: float  # maximum total thrust [N]
    tau_max: float  # maximum |pitch torque| [N m]


@dataclass(frozen=True)
class Disturbance:
    """One disturbance source added to the plant's physical inputs."""

    channel: str  # d_x [m/s^6], d_z [m/s^2], fx [N], fz [N], tau [N m]
    kind: str  # uniform | constant | gust
    start: float  # [s]
    stop: float  # [s], inf for none
    low: float = 0.0
    high: float = 0.0
    hold: float = 0.1  # [s] how long each uniform sample is held
    seed: int = 0
    value: float = 0.0  # constant level, or gust peak
    duration: float = 1.0  # gust length [s]


@dataclass(frozen=True)
class ControllerSpec:
    type: str  # paper | improved | lqr
    rate_hz: float
    sliding: SlidingModeSettings | None = None
    lqr: LqrSettings | None = None


@dataclass
class Scenario:
    """Everything the closed loop needs, validated."""

    path: str
    name: str
    model: PhysicalParams  # the controller's model
    limits: Limits  # the controller's idea of the actuator limits
    plant: PhysicalParams  # the world
    plant_limits: Limits
    plant_rate_hz: float
    controller: ControllerSpec
    reference: Reference
    initial_mode: str  # on_reference | state
    initial_state: np.ndarray | None
    disturbances: list[Disturbance]
    duration: float
    raw: dict = field(repr=False, default_factory=dict)  # sections owned by other modules (sitl, mission, ...)

    @property
    def disturbance_start(self) -> float:
        return min((d.start for d in self.disturbances), default=math.inf)

    def build_controller(self) -> Controller:
        c = self.controller
        if c.type == "lqr":
            return LqrController(c.lqr, self.model, c.rate_hz, self.limits.u1_max, self.limits.tau_max)
        return SlidingModeController(c.sliding, self.model, c.rate_hz, self.limits.u1_max, self.limits.tau_max,
                                     name=c.type)


PARAM_KEYS = ("M", "m_c", "l", "g", "I_theta")
# Sections that other parts of the product validate (sitl, companion run, telemetry).
OTHER_SECTIONS: dict[str, object] = {}


def _params(sec: Section, base: PhysicalParams | None) -> PhysicalParams:
    vals = {}
    for k in PARAM_KEYS:
        default = _MISSING if base is None else getattr(base, k)
        vals[k] = sec.number(k, default, positive=True)
    return PhysicalParams(**vals)


def _limits(sec: Section, base: Limits | None) -> Limits:
    return Limits(
        u1_max=sec.number("u1_max", _MISSING if base is None else base.u1_max, positive=True),
        tau_max=sec.number("tau_max", _MISSING if base is None else base.tau_max, positive=True),
    )


def _signal(sec: Section) -> Signal:
    kind = sec.string("kind", choices=("sinusoid", "hold", "transport"))
    if kind == "sinusoid":
        sig = Sinusoid(offset=sec.number("offset", 0.0), amplitude=sec.number("amplitude"),
                       period=sec.number("period", positive=True), phase=sec.number("phase", 0.0))
    elif kind == "hold":
        sig = Hold(value=sec.number("value"))
    else:
        sig = Transport(start=sec.number("start"), end=sec.number("end"), t_start=sec.number("t_start", nonneg=True),
                        duration=sec.number("duration", positive=True))
    sec.done()
    return sig


def _channel(sec: Section, order: int, compensate_default: bool) -> Channel:
    integral = sec.boolean("integral", False)
    surface = surface_coefficients(sec.data, "gains", "poles", order + int(integral), sec.path)
    sec.raw("gains", None), sec.raw("poles", None)
    switching = sec.string("switching", choices=tuple(SWITCHING))
    ch = Channel(
        surface=tuple(surface), integral=integral, switching=switching,
        rho=sec.number("rho", 0.0 if switching == "super_twisting" else _MISSING, nonneg=True),
        phi=sec.number("phi", 1.0 if switching != "boundary" else _MISSING, positive=True),
        k1=sec.number("k1", 0.0 if switching != "super_twisting" else _MISSING, nonneg=True),
        k2=sec.number("k2", 0.0 if switching != "super_twisting" else _MISSING, nonneg=True),
        q=sec.number("q", 0.0, nonneg=True),
        compensate=sec.boolean("compensate", compensate_default),
        **({"observer": sec.number("observer", 0.0, nonneg=True)} if order == 5 else {}),
    )
    sec.done()
    return ch


def _controller(sec: Section, plant_rate: float) -> ControllerSpec:
    ctype = sec.string("type", choices=("paper", "improved", "lqr"))
    rate = sec.number("rate_hz", positive=True)
    ratio = plant_rate / rate
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ConfigError(sec.key("rate_hz"),
                          f"controller rate {rate:g} Hz must divide the plant rate {plant_rate:g} Hz")
    spec = None
    for other in ("paper", "improved", "lqr"):
        if other != ctype and sec.has(other):
            sec.raw(other)  # a table for another controller type is allowed (users switch `type`), but validated
            _controller_table(Section(sec.data[other], sec.key(other)), other)
    sub = sec.table(ctype)
    spec = _controller_table(sub, ctype)
    sec.done()
    return ControllerSpec(type=ctype, rate_hz=rate, **spec)


def _controller_table(sub: Section, ctype: str) -> dict:
    if ctype == "paper":
        lam = sub.number("lambda", positive=True)
        gammas = surface_coefficients(sub.data, "sigma_gains", "sigma_poles", 5, sub.path)
        sub.raw("sigma_gains", None), sub.raw("sigma_poles", None)
        out = {"sliding": paper_settings(lam, sub.number("rho", positive=True), sub.number("rho1", positive=True),
                                         gammas)}
    elif ctype == "improved":
        out = {"sliding": SlidingModeSettings(altitude=_channel(sub.table("altitude"), 1, True),
                                              flat=_channel(sub.table("flat"), 5, True))}
    else:
        out = {"lqr": LqrSettings(q=tuple(sub.numbers("q", 10)), r=tuple(sub.numbers("r", 2)))}
    sub.done()
    return out


def _disturbance(sec: Section) -> Disturbance:
    channel = sec.string("channel", choices=("d_x", "d_z", "fx", "fz", "tau"))
    kind = sec.string("kind", choices=("uniform", "constant", "gust"))
    start = sec.number("start", 0.0, nonneg=True)
    stop = sec.number("stop", math.inf)
    if stop <= start:
        raise ConfigError(sec.key("stop"), f"must be after start ({start} s)")
    kw = {}
    if kind == "uniform":
        kw["low"] = sec.number("low")
        kw["high"] = sec.number("high")
        if kw["high"] < kw["low"]:
            raise ConfigError(sec.key("high"), "must be >= low")
        kw["hold"] = sec.number("hold", positive=True)
        kw["seed"] = sec.integer("seed", lo=0)
    else:
        kw["value"] = sec.number("value")
        if kind == "gust":
            kw["duration"] = sec.number("duration", positive=True)
    sec.done()
    return Disturbance(channel=channel, kind=kind, start=start, stop=stop, **kw)


def parse(data: dict, path: str = "<config>") -> Scenario:
    """Validate a parsed TOML document and build the scenario."""
    top = Section(data, "")
    name = top.string("name", Path(path).stem)
    vsec = top.table("vehicle")
    model = _params(vsec, None)
    limits = _limits(vsec, None)
    vsec.done()

    psec = top.table("plant", required=False) or Section({}, "plant")
    plant = _params(psec, model)
    plant_limits = _limits(psec, limits)
    plant_rate = psec.number("rate_hz", 2000.0, positive=True)
    psec.done()

    controller = _controller(top.table("controller"), plant_rate)

    rsec = top.table("reference")
    reference = Reference(F=_signal(rsec.table("F")), z=_signal(rsec.table("z")))
    rsec.done()

    isec = top.table("initial", required=False) or Section({}, "initial")
    mode = isec.string("mode", "on_reference", choices=("on_reference", "state"))
    initial_state = np.array(isec.numbers("state", 8)) if mode == "state" else None
    isec.done()

    disturbances = [_disturbance(d) for d in top.tables("disturbance")]

    ssec = top.table("simulation", required=False) or Section({}, "simulation")
    duration = ssec.number("duration", 100.0, positive=True)
    ssec.done()

    raw = {}
    for sect, validate in OTHER_SECTIONS.items():
        if top.has(sect):
            raw[sect] = top.raw(sect)
            validate(Section(raw[sect], sect))
    top.done()
    return Scenario(path=path, name=name, model=model, limits=limits, plant=plant, plant_limits=plant_limits,
                    plant_rate_hz=plant_rate, controller=controller, reference=reference, initial_mode=mode,
                    initial_state=initial_state, disturbances=disturbances, duration=duration, raw=raw)


def load(path: str | Path) -> Scenario:
    """Read and validate a TOML config file."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError("", f"cannot read config {p}: {exc.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("", f"{p}: not valid TOML: {exc}") from None
    return parse(data, str(p))
