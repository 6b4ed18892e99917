"""The payload's swing from the IMU: the cable angle and its rate without a cable sensor.

No real autopilot reports a cable angle, but its accelerometer feels the cable's pull. With f the vehicle's
specific force (what an accelerometer reads: acceleration minus gravity), in the paper frame, b1 the body's
forward axis, b3 its thrust axis, c the unit cable vector (vehicle to payload) and delta = theta - alpha:

* the payload, seen from the accelerating vehicle (no force on the payload but gravity and the tension;
  exact whatever acts on the vehicle)::

      alphadd = (f_b3 sin(delta) + f_b1 cos(delta)) / l           the pendulum driven by the measured f
      T       = m_c (l alphad^2 - f . c) = m_c (l alphad^2 - f_b1 sin(delta) + f_b3 cos(delta))

* the vehicle: ``M f = u1 b3 + T c + F``, F a force on the body (wind, the paper's d_x and d_z), so across
  the thrust axis ``M f_b1 = T sin(delta) + M b`` with ``b = F . b1 / M``; with T from above::

      f_b1 = ((m_c / M) (l alphad^2 + f_b3 cos(delta)) sin(delta) + b) / (1 + (m_c / M) sin^2(delta))

The thrust need not be known. `SwingEstimator` is an extended Kalman filter on (alpha, alphad, b): the
pendulum propagated with the measured specific force, the cross-axis reading as the measurement, b a random
walk; the pitch theta from the attitude; one update per IMU sample, into arrays made once. Without b a
steady force on the body would read as cable pull (hovering against a force tilts the vehicle, its
accelerometer then reads -g sin(theta) across the thrust axis while the payload hangs still). Linearized at
hover an accelerometer noise of s m/s^2 is an angle noise of ``M s / (m_c g)`` per sample, which the
pendulum model filters. What spoils it (de Angelis and Giulietti, Drones 2023, 7(11), 654): a force on the
payload (its drag in wind), which the model does not know; `process_noise` is what the filter allows for it.
Pure math: the companion feeds it HIGHRES_IMU (companion/mavlink/state.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from slungload.params import P_L, P_M, P_MC


@dataclass
class SwingEstimate:
    alpha: float  # cable angle [rad], paper frame
    alphad: float  # its rate [rad/s]
    bias: float  # a force on the body across the thrust axis, over M [m/s^2]
    sigma_alpha: float  # 1-sigma uncertainty of alpha [rad]
    sigma_alphad: float  # [rad/s]


class SwingEstimator:
    """EKF on (alpha, alphad, b): `update(t, theta, f_b1, f_b3)` per IMU sample (times in s, forces in m/s^2).

    `accel_noise` [m/s^2]: the accelerometer's 1-sigma noise; `process_noise` [rad/s^2 per sqrt(Hz)]:
    unmodelled angular acceleration of the cable; `bias_noise` [m/s^2 per sqrt(s)]: how fast a force on the
    body may change.
    """

    def __init__(self, model_p, accel_noise: float, process_noise: float, bias_noise: float,
                 max_dt: float = 0.1):
        self.M, self.mc, self.l = float(model_p[P_M]), float(model_p[P_MC]), float(model_p[P_L])
        self.sf = float(accel_noise)
        self.q = float(process_noise) ** 2
        self.qb = float(bias_noise) ** 2
        self.max_dt = max_dt
        self.t = None
        self.x = np.zeros(3)
        self.P = np.zeros((3, 3))
        # Scratch, so that an update allocates no array: the transition, the noise, the products, the Jacobian.
        self._F = np.eye(3)
        self._Q = np.zeros((3, 3))
        self._FP = np.zeros((3, 3))
        self._KPH = np.zeros((3, 3))
        self._H, self._PH, self._K, self._xe = np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)

    def acceleration(self, alpha: float, theta: float, f_b1: float, f_b3: float) -> float:
        d = theta - alpha
        return (f_b3 * math.sin(d) + f_b1 * math.cos(d)) / self.l

    def measurement(self, x, theta: float, f_b3: float) -> float:
        """f_b1 for the state x = (alpha, alphad, b)."""
        d = theta - x[0]
        s = math.sin(d)
        k = self.mc / self.M
        return (k * (self.l * x[1] * x[1] + f_b3 * math.cos(d)) * s + x[2]) / (1.0 + k * s * s)

    def _start(self, t, theta, f_b1, f_b3) -> None:
        # At rest, no force on the body: f_b1 = (m_c / M) f_b3 delta.
        self.t = t
        g = max(f_b3, 1.0)
        self.x[:] = (theta - math.asin(max(-1.0, min(1.0, self.M * f_b1 / (self.mc * g)))), 0.0, 0.0)
        self.P[:] = np.diag([0.1 ** 2, 0.5 ** 2, (0.2 * g) ** 2])

    def update(self, t: float, theta: float, f_b1: float, f_b3: float) -> SwingEstimate:
        if self.t is None or not 0.0 < t - self.t <= self.max_dt:
            self._start(t, theta, f_b1, f_b3)  # the first sample, or after a gap: start from the measurement
            return self.estimate()
        dt = t - self.t
        self.t = t
        x, P = self.x, self.P
        # Predict: the pendulum under the measured specific force (midpoint rule); b holds.
        a, ad = x[0], x[1]
        acc0 = self.acceleration(a, theta, f_b1, f_b3)
        am, adm = a + 0.5 * dt * ad, ad + 0.5 * dt * acc0
        accm = self.acceleration(am, theta, f_b1, f_b3)
        x[0], x[1] = a + dt * adm, ad + dt * accm
        da = -(f_b3 * math.cos(theta - am) - f_b1 * math.sin(theta - am)) / self.l  # d alphadd / d alpha
        F, Q = self._F, self._Q
        F[0, 0] = F[1, 1] = 1.0 + 0.5 * dt * dt * da
        F[0, 1], F[1, 0] = dt, dt * da
        # Unmodelled angular acceleration (white, density q) and the accelerometer's noise, which drives the
        # pendulum too (held over the sample, through 1 / l): G G^T times that, G = (dt^2 / 2, dt).
        g0, g1 = 0.5 * dt * dt, dt
        w = self.q / dt + (self.sf / self.l) ** 2
        Q[0, 0], Q[0, 1], Q[1, 0], Q[1, 1] = g0 * g0 * w, g0 * g1 * w, g1 * g0 * w, g1 * g1 * w
        Q[2, 2] = self.qb * dt
        np.matmul(F, P, out=self._FP)
        np.matmul(self._FP, F.T, out=P)
        P += Q
        # Update on the cross-axis reading.
        h0 = self.measurement(x, theta, f_b3)
        H, xe, PH, K = self._H, self._xe, self._PH, self._K
        for i, e in enumerate((1e-7, 1e-6, 1e-6)):
            xe[:] = x
            xe[i] += e
            H[i] = (self.measurement(xe, theta, f_b3) - h0) / e
        np.matmul(P, H, out=PH)
        S = H @ PH + self.sf * self.sf
        np.divide(PH, S, out=K)
        innovation = f_b1 - h0
        x[0] += K[0] * innovation
        x[1] += K[1] * innovation
        x[2] += K[2] * innovation
        P -= np.outer(K, PH, out=self._KPH)
        return self.estimate()

    def estimate(self) -> SwingEstimate:
        x, P = self.x, self.P
        return SwingEstimate(float(x[0]), float(x[1]), float(x[2]), math.sqrt(max(P[0, 0], 0.0)),
                             math.sqrt(max(P[1, 1], 0.0)))
