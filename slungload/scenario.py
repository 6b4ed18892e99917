"""The scenario's world, shared by the offline simulator and the SITL.

What the world needs from a config: the plant's parameters and limits (which
default to the controller's model in [vehicle], and may differ: model
mismatch), its integration rate, the references (to start on them), the
initial state, the disturbances as physical inputs, and the duration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slungload import flatness
from slungload.io.config import MISSING, Section, check_top_level, read_document
from slungload.errors import ConfigError
from slungload.params import PhysicalParams
from slungload.references import REF_F, REF_Z, Hold, Reference, Signal, Sinusoid, Transport

PARAM_KEYS = ("M", "m_c", "l", "g", "I_theta")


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


@dataclass
class World:
    """The simulated world of a scenario, validated."""

    path: str
    name: str
    model: PhysicalParams  # the controller's model ([vehicle]); the plant defaults to it
    limits: Limits  # the controller's idea of the actuator limits
    plant: PhysicalParams
    plant_limits: Limits
    plant_rate_hz: float
    reference: Reference
    initial_mode: str  # on_reference | state
    initial_state_given: np.ndarray | None
    disturbances: list[Disturbance] = field(default_factory=list)
    duration: float = 100.0

    @property
    def disturbance_start(self) -> float:
        return min((d.start for d in self.disturbances), default=math.inf)

    def initial_state(self) -> np.ndarray:
        """The configured state, or the one consistent with the flat reference at t = 0 (world's parameters)."""
        if self.initial_mode == "state":
            return np.array(self.initial_state_given, dtype=float)
        r = self.reference.sample(0.0)
        return flatness.state(r[REF_F:REF_F + 6], r[REF_Z], r[REF_Z + 1], self.plant)

    def disturbance_table(self, t: np.ndarray) -> np.ndarray:
        """Physical disturbance inputs [fx N, fz N, tau N m] at the times `t`, held until the next time."""
        return disturbance_table(self.disturbances, self.plant, np.asarray(t, dtype=float))


def disturbance_table(disturbances, plant: PhysicalParams, t: np.ndarray) -> np.ndarray:
    out = np.zeros((t.size, 3))
    for d in disturbances:
        active = (t >= d.start) & (t < d.stop)
        if d.kind == "uniform":
            # Sample k holds over [start + k hold, start + (k + 1) hold): the same values whatever the times asked.
            k = np.floor((t - d.start) / d.hold + 1e-9).astype(np.int64)
            n = int(k.max()) + 1 if t.size and k.max() >= 0 else 1
            values = np.random.default_rng(d.seed).uniform(d.low, d.high, max(n, 1))
            sig = values[np.clip(k, 0, values.size - 1)]
        elif d.kind == "constant":
            sig = np.full(t.size, d.value)
        else:  # gust: 1 - cos bump of peak `value` over `duration`
            phase = np.clip((t - d.start) / d.duration, 0.0, 1.0)
            sig = d.value * 0.5 * (1.0 - np.cos(2.0 * math.pi * phase))
        sig = np.where(active, sig, 0.0)
        if d.channel == "d_x":  # the paper's F^(6) channel, through the pitch torque
            # tau = d_x / K6, K6 rounded as K / I_theta: the shipped results were computed so (flat_gains' K6
            # differs from it in the last bit for Table I).
            out[:, 2] += sig / (flatness.flat_gains(plant.as_array())[0] / plant.I_theta)
        elif d.channel == "d_z":  # the paper's altitude channel, as a vertical force on the body
            out[:, 1] += plant.total_mass * sig
        else:
            out[:, {"fx": 0, "fz": 1, "tau": 2}[d.channel]] += sig
    return out


def _params(sec: Section, base: PhysicalParams | None) -> PhysicalParams:
    vals = {}
    for k in PARAM_KEYS:
        default = MISSING if base is None else getattr(base, k)
        vals[k] = sec.number(k, default, positive=True)
    return PhysicalParams(**vals)


def _limits(sec: Section, base: Limits | None) -> Limits:
    return Limits(
        u1_max=sec.number("u1_max", MISSING if base is None else base.u1_max, positive=True),
        tau_max=sec.number("tau_max", MISSING if base is None else base.tau_max, positive=True),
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


def parse_world(data: dict, path: str = "<config>") -> World:
    """Validate the world's sections of a scenario document (and that no top-level key is unknown)."""
    check_top_level(data)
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

    rsec = top.table("reference")
    reference = Reference(F=_signal(rsec.table("F")), z=_signal(rsec.table("z")))
    rsec.done()

    isec = top.table("initial", required=False) or Section({}, "initial")
    mode = isec.string("mode", "on_reference", choices=("on_reference", "state"))
    given = np.array(isec.numbers("state", 8)) if mode == "state" else None
    isec.done()

    disturbances = [_disturbance(d) for d in top.tables("disturbance")]

    ssec = top.table("simulation", required=False) or Section({}, "simulation")
    duration = ssec.number("duration", 100.0, positive=True)
    ssec.done()
    return World(path=path, name=name, model=model, limits=limits, plant=plant, plant_limits=plant_limits,
                 plant_rate_hz=plant_rate, reference=reference, initial_mode=mode, initial_state_given=given,
                 disturbances=disturbances, duration=duration)


def load_world(path: str | Path) -> World:
    return parse_world(read_document(path), str(path))
