"""MAVSDK-Python (PyPI `mavsdk` >= 4.1, the C++ MAVSDK through ctypes: no mavsdk_server, no gRPC port) as a
standard client of the SITL, against both personalities, as a new user would fly it: connect, telemetry,
health, arm, takeoff, offboard (PX4: started after one setpoint), a velocity and a position target, hold,
RTL, land.

Real time (`--clock realtime --speed 2`), the MAVLink link on loopback only: the SITL `udpout:127.0.0.1:P`,
MAVSDK `udpin://127.0.0.1:P`.  Every wait has a generous wall-clock deadline and asserts an outcome, never a
timing.  COM_OF_LOSS_T is 2 s of autopilot time (1 s of wall time at speed 2) so that a loaded machine that
delays MAVSDK's 20 Hz setpoint thread does not trip the offboard failsafe.
"""

import contextlib
import socket
import time
from pathlib import Path

import pytest
from mavsdk import ComponentType, Configuration, Mavsdk  # the test extra
from mavsdk.plugins.action import Action, ActionError
from mavsdk.plugins.offboard import Offboard, PositionNedYaw, VelocityNedYaw
from mavsdk.plugins.telemetry import FlightMode, LandedState, Telemetry

from sitl.harness import SitlProcess, write_config

HOME = (47.397742, 8.545594, 488.0)  # [sitl.home]'s defaults
DEADLINE = 40.0  # [s] of wall time for any one outcome


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(cond, what: str, timeout: float = DEADLINE):
    """Poll `cond()` until it gives a truthy value (returned), or fail naming `what`."""
    end = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > end:
            raise AssertionError(f"{what}: not within {timeout:g} s of wall time")
        time.sleep(0.1)


@contextlib.contextmanager
def flight(tmp_path, personality: str):
    """A landed SITL of `personality` in real time and a MAVSDK system on it; both stopped on every path (the
    SITL by its pid)."""
    port = free_port()
    sitl = (f'[sitl]\npersonality = "{personality}"\nstart = "landed"\nlockstep_rate_hz = 100.0\n'
            # ArduPilot streams only what it is asked for (SRn_* parameters); MAVSDK asks for nothing.
            'streams_at_boot = true\n'
            '[sitl.failsafe]\noffboard_loss_s = 2.0\n')
    cfg = write_config(Path(tmp_path) / "scenario.toml", "paper", sitl)
    with SitlProcess(["--config", cfg, "--mavlink", f"udpout:127.0.0.1:{port}", "--clock", "realtime",
                      "--speed", "2"]) as proc:
        with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as m:
            m.add_any_connection(f"udpin://127.0.0.1:{port}")
            system = m.first_autopilot(DEADLINE)
            assert system is not None, proc.stderr()
            yield Telemetry(system), Action(system), Offboard(system)


def healthy(tel):
    h = tel.health()
    return h.is_global_position_ok and h.is_home_position_ok and h.is_local_position_ok and h.is_armable


def check_telemetry_on_the_ground(tel):
    pos = tel.position()
    assert pos.latitude_deg == pytest.approx(HOME[0], abs=1e-7)
    assert pos.longitude_deg == pytest.approx(HOME[1], abs=1e-7)
    assert pos.relative_altitude_m == pytest.approx(0.0, abs=0.01)
    assert pos.absolute_altitude_m > HOME[2]  # the vehicle sits above its payload on the ground
    home = tel.home()
    assert home.latitude_deg == pytest.approx(HOME[0], abs=1e-7)
    att = tel.attitude_euler()
    assert abs(att.roll_deg) < 1e-6 and abs(att.pitch_deg) < 1e-6
    bat = tel.battery()
    assert bat.voltage_v == pytest.approx(16.8, abs=0.05) and bat.remaining_percent == pytest.approx(100.0, abs=1)
    assert tel.landed_state() == LandedState.ON_GROUND


def take_off(tel, act):
    wait_for(lambda: healthy(tel), "health: global and home position ok, armable")
    act.arm()
    wait_for(tel.armed, "armed")
    act.takeoff()
    # MAVSDK's takeoff altitude: PX4 MIS_TAKEOFF_ALT (2.5 m), ArduPilot 2 m (NAV_TAKEOFF param7).
    wait_for(lambda: tel.position().relative_altitude_m > 1.5, "takeoff above 1.5 m")
    wait_for(lambda: tel.landed_state() == LandedState.IN_AIR, "in air")


def fly_velocity_then_position(tel, off):
    """Offboard started right after the first setpoint; a velocity north, then a position target."""
    lat0 = tel.position().latitude_deg
    off.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0))
    off.start()  # one setpoint newer than COM_OF_LOSS_T is enough (PX4 >= 1.14)
    wait_for(lambda: tel.velocity_ned().north_m_s > 0.8, "flying north at the velocity target")
    assert tel.position().latitude_deg > lat0
    off.set_position_ned(PositionNedYaw(0.0, 0.0, -3.0, 0.0))

    def there():
        p = tel.position_velocity_ned().position
        return abs(p.north_m) < 0.2 and abs(p.down_m + 3.0) < 0.2
    wait_for(there, "at the position target (0, 0, -3)")
    off.stop()


def test_px4_mavsdk_flight(tmp_path):
    with flight(tmp_path, "px4") as (tel, act, off):
        wait_for(lambda: healthy(tel), "health")
        check_telemetry_on_the_ground(tel)
        take_off(tel, act)
        wait_for(lambda: tel.flight_mode() == FlightMode.HOLD, "hold after the takeoff")
        fly_velocity_then_position(tel, off)
        wait_for(lambda: tel.flight_mode() == FlightMode.HOLD, "hold after offboard.stop()")
        assert tel.battery().remaining_percent < 100.0  # it drained in flight
        act.return_to_launch()
        wait_for(lambda: tel.flight_mode() == FlightMode.RETURN_TO_LAUNCH, "RTL")
        wait_for(lambda: not tel.armed(), "landed and disarmed after RTL", timeout=60.0)
        # PX4: on disarm after an automatic landing the mode goes to hold, so a client can arm again.
        wait_for(lambda: tel.flight_mode() == FlightMode.HOLD, "hold after the landing")
        assert tel.position().latitude_deg == pytest.approx(HOME[0], abs=2e-6)  # home, within 0.2 m
        act.arm()
        wait_for(tel.armed, "armed again")
        act.land()  # on the ground: AUTO.LAND, then disarmed after COM_DISARM_LAND
        wait_for(lambda: tel.flight_mode() == FlightMode.LAND, "land")
        wait_for(lambda: not tel.armed(), "disarmed after land")


def test_ardupilot_mavsdk_flight(tmp_path):
    with flight(tmp_path, "ardupilot") as (tel, act, off):
        wait_for(lambda: healthy(tel), "health")
        check_telemetry_on_the_ground(tel)
        take_off(tel, act)  # armed in STABILIZE, MAVSDK switches to GUIDED for the takeoff
        fly_velocity_then_position(tel, off)  # GUIDED
        act.hold()  # MAVSDK's hold is ArduCopter's BRAKE
        wait_for(lambda: tel.flight_mode() == FlightMode.HOLD, "hold")
        act.land()
        wait_for(lambda: tel.flight_mode() == FlightMode.LAND, "land")
        wait_for(lambda: tel.velocity_ned().down_m_s > 0.3, "descending in LAND")
        act.return_to_launch()  # from LAND in flight
        wait_for(lambda: tel.flight_mode() == FlightMode.RETURN_TO_LAUNCH, "RTL")
        wait_for(lambda: not tel.armed(), "landed and disarmed after RTL", timeout=60.0)
        assert tel.landed_state() == LandedState.ON_GROUND
        # ArduCopter stays in RTL after landing; MAVSDK's arm switches to BRAKE first, which is not armable.
        with pytest.raises(ActionError):
            act.arm()
        assert not tel.armed()
