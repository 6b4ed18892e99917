"""The controller interface: ``update(t, state, reference) -> Command``.

Every controller is a pure object (no I/O) around a numeric *kernel* with the
signature ``kernel(cp, p, mem, t, state, ref, work, out)``:

* ``cp``    controller parameters (float64 array, layout per controller),
* ``p``     model parameters (`slungload.params.PhysicalParams.as_array`),
* ``mem``   the controller's internal state (integrators), updated in place,
* ``state`` the paper-frame state, ``ref`` a reference sample
  (`slungload.references`), ``work`` scratch, ``out`` the command and
  diagnostics (layout ``OUT_*`` below).

The offline simulator calls kernels directly (compiled when numba is present);
the MAVLink loop calls `Controller.update`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slungload.params import PhysicalParams

# Layout of a kernel's output array.
OUT_U1, OUT_TAU, OUT_S, OUT_SIGMA, OUT_EF, OUT_EZ, OUT_SAT_U1, OUT_SAT_TAU = range(8)
OUT_THETA_SP, OUT_Q_SP = 8, 9  # attitude-level controllers (cascade): pitch setpoint [rad], rate feedforward [rad/s]
OUT_SIZE = 10
MEM_SIZE = 12
WORK_SIZE = 16

# Slots of `mem` shared by every kernel.
MEM_INIT, MEM_T_PREV, MEM_SAT = 0, 1, 2


@dataclass(frozen=True)
class Command:
    """A control command with the diagnostics that explain it."""

    u1: float  # total thrust [N], within [0, u1_max]
    tau: float  # pitch torque [N m], within [-tau_max, tau_max]
    s: float  # altitude sliding variable [m/s] (nan where the controller has none)
    sigma: float  # flat-output sliding variable [m/s^5] (nan where none)
    e_F: float  # flat-output error F - F_d [m]
    e_z: float  # altitude error z - z_d [m]
    sat_u1: bool  # thrust was clipped to its limits
    sat_tau: bool  # torque was clipped to its limits


class Controller:
    """A kernel with its parameters and memory."""

    name = "controller"

    def __init__(self, kernel, cp: np.ndarray, model: PhysicalParams, rate_hz: float, u1_max: float, tau_max: float):
        self.kernel = kernel
        self.cp = np.ascontiguousarray(cp, dtype=np.float64)
        self.model = model
        self.p = model.as_array()
        self.rate_hz = float(rate_hz)
        self.u1_max = float(u1_max)
        self.tau_max = float(tau_max)
        self.mem = np.zeros(MEM_SIZE)
        self._work = np.zeros(WORK_SIZE)
        self._out = np.zeros(OUT_SIZE)

    def reset(self) -> None:
        self.mem[:] = 0.0

    def compute(self, t: float, state: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """The hot-path form of `update`: float64 arrays in, the kernel's output array out (reused; OUT_* layout)."""
        self.kernel(self.cp, self.p, self.mem, t, state, reference, self._work, self._out)
        return self._out

    def update(self, t: float, state, reference) -> Command:
        s = np.asarray(state, dtype=np.float64)
        ref = np.asarray(reference, dtype=np.float64)
        self.kernel(self.cp, self.p, self.mem, float(t), s, ref, self._work, self._out)
        return command_from(self._out)


def command_from(o: np.ndarray) -> Command:
    """The `Command` of a kernel output array."""
    return Command(
        u1=float(o[OUT_U1]), tau=float(o[OUT_TAU]), s=float(o[OUT_S]), sigma=float(o[OUT_SIGMA]),
        e_F=float(o[OUT_EF]), e_z=float(o[OUT_EZ]), sat_u1=bool(o[OUT_SAT_U1]), sat_tau=bool(o[OUT_SAT_TAU]),
    )
