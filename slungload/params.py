"""Physical parameters of the quadrotor with a cable-suspended payload.

One definition for both sides: the SITL's world (`slungload.plant`) and the
companion's model (`slungload.model`) each hold an instance, and they may
differ (model mismatch studies).  The gains derived from them for the flat
chain (K, K6, a) are `slungload.flatness.flat_gains`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Layout of the parameter array that the numeric kernels take.
P_M, P_MC, P_L, P_G, P_I = 0, 1, 2, 3, 4


@dataclass(frozen=True)
class PhysicalParams:
    """Masses, cable length, gravity and pitch inertia (Table I of the paper), SI units."""

    M: float  # quadrotor mass [kg]
    m_c: float  # payload mass [kg]
    l: float  # cable length [m]
    g: float  # gravity [m/s^2]
    I_theta: float  # pitch inertia of the quadrotor [kg m^2]

    def as_array(self) -> np.ndarray:
        return np.array([self.M, self.m_c, self.l, self.g, self.I_theta], dtype=np.float64)

    @property
    def total_mass(self) -> float:
        return self.M + self.m_c

    @property
    def hover_thrust(self) -> float:
        """Equilibrium thrust (M + m_c) g [N]."""
        return (self.M + self.m_c) * self.g


TABLE_I = PhysicalParams(M=0.5, m_c=0.2, l=0.3, g=9.8, I_theta=0.1)
