"""The scenario's world, shared by the offline simulator and the SITL.

What the world needs from a config: the plant's parameters and limits (which
default to the controller's model in [vehicle], and may differ: model
mismatch), its integration rate, the references (to start on them), the
initial state, the disturbances as physical inputs, and the duration.  The
config files are read and validated in `slungload.io.config`, which builds
the `World`; nothing here reads a file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from slungload import flatness, frames
from slungload.params import PhysicalParams, PhysicalParams3D
from slungload.references import (
    F3_ORDER, REF3_FE, REF3_FN, REF3_YAW, REF3_Z, REF_F, REF_Z, Reference, Reference3D,
)


@dataclass(frozen=True)
class Limits:
    u1_max: float  # maximum total thrust [N]
    tau_max: float  # maximum |pitch torque| [N m]


@dataclass(frozen=True)
class Disturbance:
    """One disturbance source added to the plant's physical inputs."""

    channel: str  # d_x [m/s^6], d_z [m/s^2], fx [N], fz [N], tau [N m], f_e [N] (3D world only)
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
    reference3d: Reference3D  # F_n (the planar F), F_e, z, yaw; F_e and yaw hold 0 in a planar world
    initial_mode: str  # on_reference | state
    initial_state_given: np.ndarray | None
    disturbances: list[Disturbance] = field(default_factory=list)
    duration: float = 100.0
    model_kind: str = "planar"  # [world] model: planar | 3d
    J: tuple[float, float, float] | None = None  # the plant's diag(Jx, Jy, Jz) [kg m^2]; None: I_theta on each axis

    @property
    def is_3d(self) -> bool:
        return self.model_kind == "3d"

    @property
    def plant3d(self) -> PhysicalParams3D:
        """The 3D world's vehicle: the plant's parameters with its J."""
        return PhysicalParams3D.from_planar(self.plant, self.J)

    @property
    def reference(self) -> Reference:
        """The planar reference: F (= F_n) and z."""
        return self.reference3d.planar()

    @property
    def disturbance_start(self) -> float:
        return min((d.start for d in self.disturbances), default=math.inf)

    def initial_state(self) -> np.ndarray:
        """The configured state, or the one consistent with the flat reference at t = 0 (world's parameters)."""
        if self.initial_mode == "state":
            return np.array(self.initial_state_given, dtype=float)
        r = self.reference.sample(0.0)
        return flatness.state(r[REF_F:REF_F + 6], r[REF_Z], r[REF_Z + 1], self.plant)

    def initial_state3d(self) -> np.ndarray:
        """The 3D state (`slungload.plant3d` layout) the world starts in: the configured planar state in the
        North-Down plane, or the one consistent with the 3D reference at t = 0, each horizontal axis through its
        flat map (`slungload.flatness`, the world's parameters) and the yaw at its reference."""
        if self.initial_mode == "state":
            return frames.state3d_from_planar(self.initial_state_given)
        r = self.reference3d.sample(0.0)
        z, zd = r[REF3_Z], r[REF3_Z + 1]
        north = flatness.state(r[REF3_FN:REF3_FN + F3_ORDER + 1], z, zd, self.plant)
        east = flatness.state(r[REF3_FE:REF3_FE + F3_ORDER + 1], z, zd, self.plant)
        return frames.state3d_from_channels(north, east, r[REF3_YAW], r[REF3_YAW + 1])

    def disturbance_table(self, t: np.ndarray) -> np.ndarray:
        """Physical disturbance inputs [fx N, fz N, tau N m] at the times `t`, held until the next time."""
        return disturbance_table(self.disturbances, self.plant, np.asarray(t, dtype=float))

    def disturbance_table3d(self, t: np.ndarray) -> np.ndarray:
        """The 3D world's disturbance inputs at the times `t`: columns (f_n, f_e, f_d) [N] on the vehicle, NED,
        and (tau_x, tau_y, tau_z) [N m] body FRD.  fx is f_n, f_e its own channel, fz = -f_d, and the planar
        torque channels (tau, d_x) act about body y: tau_y = -tau."""
        t = np.asarray(t, dtype=float)
        planar = disturbance_table(self.disturbances, self.plant, t)
        out = np.zeros((t.size, 6))
        out[:, 0] = planar[:, 0]
        out[:, 2] = -planar[:, 1]
        out[:, 4] = -planar[:, 2]
        for d in self.disturbances:
            if d.channel == "f_e":
                out[:, 1] += disturbance_signal(d, t)
        return out


def disturbance_table(disturbances, plant: PhysicalParams, t: np.ndarray) -> np.ndarray:
    """The planar channels' inputs [fx N, fz N, tau N m] at the times `t` (f_e, out of the plane, is not one)."""
    out = np.zeros((t.size, 3))
    for d in disturbances:
        if d.channel == "f_e":
            continue
        sig = disturbance_signal(d, t)
        column, how, scale = disturbance_input(d, plant)
        out[:, column] += sig / scale if how == DIVIDE else scale * sig if how == MULTIPLY else sig
    return out


# How a source's signal becomes a physical input (`disturbance_input`): as it is, divided or multiplied by a scale.
AS_IS, DIVIDE, MULTIPLY = 0, 1, 2


def disturbance_input(d: Disturbance, plant: PhysicalParams) -> tuple[int, int, float]:
    """(column of [fx, fz, tau], AS_IS | DIVIDE | MULTIPLY, scale): where and how source `d` acts on `plant`."""
    if d.channel == "d_x":  # the paper's F^(6) channel, through the pitch torque
        # tau = d_x / K6, K6 rounded as K / I_theta: the shipped results were computed so (flat_gains' K6
        # differs from it in the last bit for Table I).
        return 2, DIVIDE, flatness.flat_gains(plant.as_array())[0] / plant.I_theta
    if d.channel == "d_z":  # the paper's altitude channel, as a vertical force on the body
        return 1, MULTIPLY, plant.total_mass
    return {"fx": 0, "fz": 1, "tau": 2}[d.channel], AS_IS, 1.0


def disturbance_signal(d: Disturbance, t: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """One source's signal at the times `t`, in its channel's units, 0 outside [start, stop); into `out` (a
    contiguous float64 array of t's size) when given, which is returned."""
    active = (t >= d.start) & (t < d.stop)
    if d.kind == "uniform":
        # Sample k holds over [start + k hold, start + (k + 1) hold): the same values whatever the times asked.
        k = np.floor((t - d.start) / d.hold + 1e-9).astype(np.int64)
        n = int(k.max()) + 1 if t.size and k.max() >= 0 else 1
        values = np.random.default_rng(d.seed).uniform(d.low, d.high, max(n, 1))
        k = np.clip(k, 0, values.size - 1)
        sig = values[k] if out is None else np.take(values, k, out=out)
    elif d.kind == "constant":
        sig = np.full(t.size, d.value)
    else:  # gust: 1 - cos bump of peak `value` over `duration`
        phase = np.clip((t - d.start) / d.duration, 0.0, 1.0)
        sig = d.value * 0.5 * (1.0 - np.cos(2.0 * math.pi * phase))
    if out is None:
        return np.where(active, sig, 0.0)
    if sig is not out:
        out[:] = sig
    out[~active] = 0.0
    return out
