"""Physical parameters of the quadrotor with a cable-suspended payload.

One definition for both sides: the SITL's world (`slungload.plant`) and the
companion's model (`slungload.model`) each hold an instance, and they may
differ (model mismatch studies).  The gains derived from them for the flat
chain (K, K6, a) are `slungload.flatness.flat_gains`.

The 3D world (`slungload.plant3d`) takes `PhysicalParams3D`, with its own
parameter array: the planar array and its layout are unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Layout of the parameter array that the numeric kernels take.
P_M, P_MC, P_L, P_G, P_I = 0, 1, 2, 3, 4
# Layout of the 3D kernels' array (`PhysicalParams3D.as_array`): M, m_c, l, g at the planar indices, then the
# principal inertias and the payload's drag coefficient.
P3_JX, P3_JY, P3_JZ, P3_CDL = 4, 5, 6, 7


class _Weight:
    """What the masses and gravity give (M, m_c, g)."""

    M: float
    m_c: float
    g: float

    @property
    def total_mass(self) -> float:
        return self.M + self.m_c

    @property
    def hover_thrust(self) -> float:
        """Equilibrium thrust (M + m_c) g [N]."""
        return (self.M + self.m_c) * self.g


@dataclass(frozen=True)
class PhysicalParams(_Weight):
    """Masses, cable length, gravity and pitch inertia (Table I of the paper), SI units."""

    M: float  # quadrotor mass [kg]
    m_c: float  # payload mass [kg]
    l: float  # cable length [m]
    g: float  # gravity [m/s^2]
    I_theta: float  # pitch inertia of the quadrotor [kg m^2]

    def as_array(self) -> np.ndarray:
        return np.array([self.M, self.m_c, self.l, self.g, self.I_theta], dtype=np.float64)


TABLE_I = PhysicalParams(M=0.5, m_c=0.2, l=0.3, g=9.8, I_theta=0.1)


@dataclass(frozen=True)
class PhysicalParams3D(_Weight):
    """The rigid-body vehicle of the 3D world: masses, cable, gravity, J = diag(Jx, Jy, Jz) (FRD), SI units.

    Jy is the pitch inertia, the planar model's I_theta (`from_planar`, `planar`).  `cd_L` is the payload's
    quadratic drag coefficient 1/2 rho C_d A [kg/m]: drag -cd_L |v_rel| v_rel with v_rel the payload's velocity
    relative to the wind; 0 (no drag) by default.
    """

    M: float  # quadrotor mass [kg]
    m_c: float  # payload mass [kg]
    l: float  # cable length [m]
    g: float  # gravity [m/s^2]
    J: tuple[float, float, float]  # principal inertias about body x (roll), y (pitch), z (yaw) [kg m^2]
    cd_L: float = 0.0  # payload drag coefficient 1/2 rho C_d A [kg/m]

    def __post_init__(self):
        if len(self.J) != 3 or not all(j > 0 for j in self.J):
            raise ValueError(f"J must be three positive inertias [Jx, Jy, Jz], got {self.J}")
        if self.cd_L < 0:
            raise ValueError(f"cd_L must be >= 0, got {self.cd_L}")

    @classmethod
    def from_planar(cls, p: PhysicalParams, J: tuple[float, float, float] | None = None,
                    cd_L: float = 0.0) -> PhysicalParams3D:
        """The 3D vehicle of a planar one: J defaults to I_theta about all three axes; a given Jy must be I_theta."""
        if J is None:
            J = (p.I_theta, p.I_theta, p.I_theta)
        elif J[1] != p.I_theta:
            raise ValueError(f"Jy ({J[1]}) is the pitch inertia and must equal I_theta ({p.I_theta})")
        return cls(M=p.M, m_c=p.m_c, l=p.l, g=p.g, J=tuple(float(j) for j in J), cd_L=cd_L)

    def planar(self) -> PhysicalParams:
        """The x-z restriction: the planar vehicle with I_theta = Jy."""
        return PhysicalParams(M=self.M, m_c=self.m_c, l=self.l, g=self.g, I_theta=self.J[1])

    def as_array(self) -> np.ndarray:
        return np.array([self.M, self.m_c, self.l, self.g, *self.J, self.cd_L], dtype=np.float64)
