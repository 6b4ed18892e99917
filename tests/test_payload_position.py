"""The payload's position reports (a second MAVLink system, as ArduPilot's SITL slung payload sends them) fused
by the companion's 3D swing estimator: the geodetic map, the offset to the vehicle, and a lockstep flight; and a
cable sensor's DEBUG_VECT fused by the same estimator."""

import math
import os

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.mavlink.state import StateAssembler
from slungload import frames
from tests.test_flight3d import DEMO3D
from tests.test_real_link import fly

ORIGIN = (47.397742, 8.545594, 488.0)


def test_the_geodetic_map_round_trips_and_has_the_earths_scale():
    n, e, d = 123.4, -56.7, -8.9
    lat, lon, alt = frames.geodetic_from_ned(*ORIGIN, n, e, d)
    # One degree of latitude is 111.3 km on the WGS-84 equatorial radius; longitude shrinks with cos(lat).
    assert (lat - ORIGIN[0]) * 111319.49 == pytest.approx(n, rel=1e-6)
    assert (lon - ORIGIN[1]) * 111319.49 * math.cos(math.radians(ORIGIN[0])) == pytest.approx(e, rel=1e-6)
    assert alt == pytest.approx(ORIGIN[2] + 8.9)
    assert frames.ned_from_geodetic(*ORIGIN, lat, lon, alt) == pytest.approx((n, e, d), abs=1e-9)


class _Recorder:
    """Stands in for the swing estimator: what it was given."""

    def __init__(self):
        self.positions = []

    def fuse_velocity(self, t, v):
        return True

    def fuse_payload_position(self, t, r):
        self.positions.append((t, r))
        return True


def _lpos(t_ms, p, v):
    return mavlink.MAVLink_local_position_ned_message(t_ms, *p, *v)


def _report(t_ms, p_ned):
    lat, lon, alt = frames.geodetic_from_ned(*ORIGIN, *p_ned)
    return mavlink.MAVLink_global_position_int_message(t_ms, round(lat * 1e7), round(lon * 1e7), round(alt * 1e3),
                                                       0, 0, 0, 0, 0)


def test_a_report_is_the_payload_relative_to_the_vehicle_at_its_time():
    a = StateAssembler(world3d=True, swing=_Recorder())
    origin = mavlink.MAVLink_gps_global_origin_message(round(ORIGIN[0] * 1e7), round(ORIGIN[1] * 1e7),
                                                       round(ORIGIN[2] * 1e3))
    assert not a.on_payload_position(_report(1000, (1.0, 2.0, -3.0)))  # no origin yet: dropped
    a.on_message(origin, 0.0)
    a.on_message(_lpos(980, (1.0, 2.0, -3.3), (0.5, -1.0, 0.0)), 0.0)
    a.on_message(_lpos(1500, (9.0, 9.0, 9.0), (0.0, 0.0, 0.0)), 0.0)
    # The payload 0.2 m North and 0.3 m below the vehicle at 1.0 s; the vehicle then 20 ms on from its sample.
    vehicle = (1.0 + 0.5 * 0.02, 2.0 - 1.0 * 0.02, -3.3)
    assert a.on_payload_position(_report(1000, (vehicle[0] + 0.2, vehicle[1], vehicle[2] + 0.3)))
    (t, r), = a.swing.positions
    assert t == 1.0
    assert r == pytest.approx((0.2, 0.0, 0.3), abs=6e-3)  # lat/lon in 1e-7 degrees: 1.1 cm steps
    assert not a.on_payload_position(_report(1200, (0.0, 0.0, 0.0)))  # no vehicle position within 0.1 s
    assert a.payload_reports == {"fused": 1, "dropped": 2}


def test_the_companion_fuses_the_payload_systems_reports_in_flight(tmp_path):
    # demo3d without a cable sensor, the payload reporting its position at ArduPilot's 5 Hz as system 2.
    sets = ("sitl.payload_position.enabled=true", "estimator.payload_system_id=2")
    r, summary = fly(DEMO3D, tmp_path, *sets, duration=3.0)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = summary["payload_reports"]
    # Reports come from the world's start; the one or two before GPS_GLOBAL_ORIGIN has come are dropped.
    assert rep["fused"] >= 12 and rep["dropped"] <= 2, rep
    assert summary["session_counts"]["payload_position"] == rep["fused"] + rep["dropped"]
    assert summary["session_counts"]["GPS_GLOBAL_ORIGIN"] >= 1


def test_the_imu_estimator_fuses_a_cable_sensor_when_the_autopilot_streams_one(tmp_path):
    # demo3d's estimator is the IMU's; with the SITL's cable sensor on, the companion asks for DEBUG_VECT too
    # (it used to turn it off) and fuses it.  Without it the angle's 1-sigma is 1.39 mrad after 2 s of this
    # flight; the sensor's 250 Hz samples (1 mrad noise) take it to 0.34 mrad.
    r, summary = fly(DEMO3D, tmp_path, "sitl.payload_sensor.enabled=true", duration=3.0)
    assert r.returncode == 0, r.stderr[-2000:]
    assert summary["session_counts"]["DEBUG_VECT"] >= 2 * 250 * 2.5  # PAYLOAD and PAYLOAD_R at 250 Hz
    log = np.genfromtxt(tmp_path / "log.csv", delimiter=",", names=True)
    late = log["t"] > 2.0
    assert np.max(log["alpha_sigma"][late]) < 7e-4 and np.max(log["alpha_e_sigma"][late]) < 7e-4
