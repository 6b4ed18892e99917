"""Smooth references with exact derivatives for the flat output F and the altitude z.

A reference sample is a float64 array of length ``REF_SIZE``::

    [F_d, F_d', ..., F_d^(6),  z_d, z_d', z_d'', z_d^(3)]

(the flat output needs its 6th derivative, the altitude law its 2nd).  Signals
are evaluated exactly, vectorized over time, so the simulator can tabulate a
whole run before its loop starts.

The 3D world's reference (`Reference3D`) has a flat output per horizontal axis
(F_n, the planar F, and F_e), the altitude and the yaw; its sample, length
``REF3_SIZE``, carries what the 3D cascade uses::

    [F_n .. F_n^(5),  F_e .. F_e^(5),  z_d, z_d', z_d'',  yaw_d, yaw_d']

A rest-to-rest transport in any direction is a `Transport` on F_n and one on
F_e with the same `t_start` and `duration`: both follow the same smoothstep, so
the payload moves on the straight line between the two points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.polynomial import Polynomial

F_ORDER = 6  # highest derivative of F_d a reference carries
Z_ORDER = 3  # highest derivative of z_d a reference carries
REF_F = 0  # index of F_d in a sample; F_d^(k) is at REF_F + k
REF_Z = F_ORDER + 1  # index of z_d in a sample; z_d^(k) is at REF_Z + k
REF_SIZE = REF_Z + Z_ORDER + 1

# The 3D sample (`Reference3D`): first index of each signal; each carries its derivatives after it.
F3_ORDER, Z3_ORDER, YAW3_ORDER = 5, 2, 1
REF3_FN = 0
REF3_FE = REF3_FN + F3_ORDER + 1
REF3_Z = REF3_FE + F3_ORDER + 1
REF3_YAW = REF3_Z + Z3_ORDER + 1
REF3_SIZE = REF3_YAW + YAW3_ORDER + 1


class Signal(Protocol):
    def derivatives(self, t, order: int) -> np.ndarray:
        """Array of shape (order + 1, *shape(t)): the signal and its first `order` derivatives."""


@dataclass(frozen=True)
class Hold:
    """A constant value."""

    value: float

    def derivatives(self, t, order: int) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        out = np.zeros((order + 1,) + t.shape)
        out[0] = self.value
        return out


@dataclass(frozen=True)
class Sinusoid:
    """offset + amplitude * sin(2 pi t / period + phase)."""

    offset: float
    amplitude: float
    period: float
    phase: float = 0.0

    def derivatives(self, t, order: int) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        w = 2.0 * math.pi / self.period
        arg = w * t + self.phase
        out = np.empty((order + 1,) + t.shape)
        for k in range(order + 1):
            # d^k/dt^k sin(arg) = w^k sin(arg + k pi/2)
            out[k] = self.amplitude * w**k * np.sin(arg + k * math.pi / 2.0)
        out[0] += self.offset
        return out


def _smoothstep(n: int) -> Polynomial:
    """Polynomial S on [0, 1] with S(0) = 0, S(1) = 1 and derivatives 1..n zero at both ends (degree 2n+1)."""
    coef = np.zeros(2 * n + 2)
    for k in range(n + 1):
        coef[n + 1 + k] = (-1) ** k * math.comb(n + k, k) * math.comb(2 * n + 1, n - k)
    return Polynomial(coef)


@dataclass(frozen=True)
class Transport:
    """Rest-to-rest move from `start` to `end`, beginning at `t_start`, lasting `duration`.

    The profile is the degree-13 smoothstep: derivatives 1 to 6 vanish at both
    ends, so F^(6) is continuous and a 6th-order chain can follow it exactly.
    """

    start: float
    end: float
    t_start: float
    duration: float

    def derivatives(self, t, order: int) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        tau = np.clip((t - self.t_start) / self.duration, 0.0, 1.0)
        inside = (t > self.t_start) & (t < self.t_start + self.duration)
        poly = _smoothstep(F_ORDER)
        out = np.empty((order + 1,) + t.shape)
        span = self.end - self.start
        out[0] = self.start + span * poly(tau)
        for k in range(1, order + 1):
            poly = poly.deriv()
            out[k] = np.where(inside, span * poly(tau) / self.duration**k, 0.0)
        return out


@dataclass(frozen=True)
class Reference:
    """References for the flat output F (horizontal) and the altitude z."""

    F: Signal
    z: Signal

    def layout(self) -> tuple:
        """(first index, signal, highest derivative) of each signal in a sample."""
        return (REF_F, self.F, F_ORDER), (REF_Z, self.z, Z_ORDER)

    def table(self, t) -> np.ndarray:
        """Samples at the times `t` (1-D), shape (len(t), REF_SIZE)."""
        return _tabulate(self.layout(), REF_SIZE, t)

    def sample(self, t: float) -> np.ndarray:
        """One sample at time `t`, shape (REF_SIZE,)."""
        return self.table([t])[0]


def _tabulate(layout, size: int, t) -> np.ndarray:
    t = np.atleast_1d(np.asarray(t, dtype=float))
    out = np.empty((t.size, size))
    for first, signal, order in layout:
        out[:, first:first + order + 1] = signal.derivatives(t, order).T
    return out


@dataclass(frozen=True)
class Reference3D:
    """References of the 3D world: the flat outputs F_n (North, the planar F) and F_e (East) [m], the altitude z
    (up) [m] and the yaw [rad] (ZYX, of the body x axis from North)."""

    F_n: Signal
    F_e: Signal
    z: Signal
    yaw: Signal

    def layout(self) -> tuple:
        """(first index, signal, highest derivative) of each signal in a sample."""
        return ((REF3_FN, self.F_n, F3_ORDER), (REF3_FE, self.F_e, F3_ORDER), (REF3_Z, self.z, Z3_ORDER),
                (REF3_YAW, self.yaw, YAW3_ORDER))

    def table(self, t) -> np.ndarray:
        """Samples at the times `t` (1-D), shape (len(t), REF3_SIZE)."""
        return _tabulate(self.layout(), REF3_SIZE, t)

    def sample(self, t: float) -> np.ndarray:
        """One sample at time `t`, shape (REF3_SIZE,)."""
        return self.table([t])[0]

    def planar(self) -> Reference:
        """The North channel's reference: F = F_n and z (what the planar world flies)."""
        return Reference(F=self.F_n, z=self.z)


class GridReference:
    """A reference tabulated on the control grid t = k / rate: a control loop samples it by lookup.

    Times off the grid (or past its end) are computed exactly, so lookups are
    an optimisation, never an approximation.
    """

    def __init__(self, reference: Reference | Reference3D, rate_hz: float, duration: float):
        self.reference = reference
        self.rate_hz = float(rate_hz)
        n = int(math.ceil(duration * rate_hz)) + 2
        self._table = reference.table(np.arange(n) / self.rate_hz)

    def sample(self, t: float) -> np.ndarray:
        x = t * self.rate_hz
        k = int(round(x))
        if 0 <= k < self._table.shape[0] and abs(x - k) < 1e-6:
            return self._table[k]
        return self.reference.sample(t)
