"""The swing estimator: its equations against the planar plant, and the filter against the plant's truth."""

import math

import numpy as np
import pytest

from companion.config import load
from companion.estimation.swing import SwingEstimator
from slungload import frames
from slungload.plant import Plant, accel_and_tension, derivatives

SCN = load("paper")
P = SCN.model
PA = P.as_array()


def imu(s, u1, tau, fx, fz):
    """(f_b1, f_b3) the accelerometer reads at state `s` under the inputs (and a force on the body)."""
    out = np.zeros(3)
    accel_and_tension(s, u1, tau, fx, fz, 0.0, SCN.plant.as_array(), np.zeros(8), out)
    fxb, _, fzb = frames.specific_force_frd(out[0], out[1], s[4], P.g)
    return fxb, -fzb, out


def test_the_equations_are_the_plants():
    est = SwingEstimator(PA, 0.02, 0.1, 0.05)
    rng = np.random.default_rng(1)
    for _ in range(200):
        s = np.array([0, 0.3, 2, 0.1, *rng.uniform(-0.4, 0.4, 4)])
        u1, tau, fx, fz = rng.uniform(3, 15), rng.uniform(-0.2, 0.2), rng.uniform(-1, 1), rng.uniform(-1, 1)
        f1, f3, _ = imu(s, u1, tau, fx, fz)
        d = np.zeros(8)
        derivatives(s, u1, tau, fx, fz, 0.0, SCN.plant.as_array(), d)
        # The pendulum under the measured specific force, whatever pushes the vehicle.
        assert est.acceleration(s[6], s[4], f1, f3) == pytest.approx(d[7], abs=1e-12)
        # The cross-axis reading: the cable's pull plus the body force's share across the thrust axis.
        b = (fx * math.cos(s[4]) - fz * math.sin(s[4])) / P.M
        assert est.measurement(np.array([s[6], s[7], b]), s[4], f3) == pytest.approx(f1, abs=1e-12)


@pytest.mark.parametrize("force", [0.0, 0.2])
def test_the_filter_tracks_the_swing_with_a_noisy_imu(force):
    rng = np.random.default_rng(0)
    plant = Plant(SCN.plant, 1000.0, 20.0, 1.0, np.array([0, 0, 2, 0, 0.0, 0, 0.05, 0]))
    est = SwingEstimator(PA, 0.02, 0.1, 0.05)
    err, bias = [], []
    for k in range(15000):
        t, s = k * 1e-3, plant.state
        th_sp = 0.05 * math.sin(math.pi * t) + (0.02 if force else 0.0)  # swings the payload
        tau = P.I_theta * 40 * (8 * (th_sp - s[4]) - s[5])
        u1 = P.hover_thrust * (1 + 2 * (2.0 - s[2]) - 0.5 * s[3]) / math.cos(s[4])
        if k % 4 == 0:  # a 250 Hz IMU: 0.02 m/s^2 and 1 mrad of noise
            f1, f3, _ = imu(s, u1, tau, force, 0.0)
            e = est.update(t, s[4] + rng.normal(0, 1e-3), f1 + rng.normal(0, 0.02), f3 + rng.normal(0, 0.02))
            if t > 3.0:
                err.append(e.alpha - s[6])
                bias.append(e.bias - force * math.cos(s[4]) / P.M)
        plant.step(u1, tau, force, 0.0, 0.0, n=1)
    assert math.sqrt(np.mean(np.square(err))) < 2e-3  # issue 11's target is 5e-3 rad
    assert abs(np.mean(bias)) < 0.02  # the force on the body is found, not read as cable pull
    assert 0.05 > e.sigma_alpha > math.sqrt(np.mean(np.square(err)))  # its uncertainty covers its error
