"""Physical parameters of the quadrotor with a cable-suspended payload.

One definition for both sides: the SITL's world (`slungload.plant`) and the
companion's model (`slungload.model`) each hold an instance, and they may
differ (model mismatch studies).
"""

from __future__ import annotations

import math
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

    @property
    def K(self) -> float:
        """F^(4) = K (theta - alpha) with K = g^2 (M + m_c) / (M l) [m/s^4/rad]."""
        return self.g**2 * (self.M + self.m_c) / (self.M * self.l)

    @property
    def K6(self) -> float:
        """Torque gain of the flat chain F^(6) = K6 tau - a F^(4): K6 = g^2 (M + m_c) / (M l I_theta)."""
        return self.K / self.I_theta

    @property
    def a(self) -> float:
        """Coefficient of the known term -a F^(4): a = g (M + m_c) / (M l) [1/s^2]."""
        return self.g * (self.M + self.m_c) / (self.M * self.l)

    @property
    def swing_omega(self) -> float:
        """Payload swing frequency with the vehicle attitude held, sqrt(a) [rad/s]."""
        return math.sqrt(self.a)


TABLE_I = PhysicalParams(M=0.5, m_c=0.2, l=0.3, g=9.8, I_theta=0.1)
