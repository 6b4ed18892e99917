"""The companion's `[mavlink]` and `[mission]` config sections (validated, units documented in docs/mavlink.md)."""

from __future__ import annotations

from dataclasses import dataclass

from slungload.io.config import Section

SETPOINTS = ("actuator", "rates", "attitude")


@dataclass(frozen=True)
class MavlinkSettings:
    system_id: int = 1  # our MAVLink system id: the vehicle's (a companion is a component of it)
    component_id: int = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
    target_system: int = 0  # the autopilot's system id; 0 = take it from the first heartbeat
    target_component: int = 1  # MAV_COMP_ID_AUTOPILOT1
    setpoint: str = "actuator"  # actuator | rates | attitude
    heartbeat_timeout_s: float = 10.0  # wait this long for the autopilot's first heartbeat
    link_lost_s: float = 2.0  # no message at all for this long: the link is lost
    stale_after_s: float = 0.2  # a state source older than this (real time) stops the controller [s]
    arm_timeout_s: float = 60.0  # keep retrying to arm this long (an estimator may take tens of seconds)
    command_timeout_s: float = 1.5  # wait this long for a COMMAND_ACK before retrying
    state_rate_hz: float = 0.0  # rate to request the state streams at; 0 = the controller rate
    hover_throttle: float = 0.0  # normalized hover thrust; 0 = read it from the autopilot (MPC_THR_HOVER/MOT_THST_HOVER)
    rate_loop_bandwidth: float = 0.0  # the autopilot's pitch-rate loop [rad/s]; 0 = read it from the autopilot
    attitude_loop_bandwidth: float = 0.0  # the autopilot's attitude loop [rad/s]; 0 = read it from the autopilot


@dataclass(frozen=True)
class MissionSettings:
    start: str = "auto"  # auto | ground | airborne: take off first, or engage from the autopilot's hold
    preroll_s: float = 1.5  # stream setpoints this long (autopilot time) before asking for OFFBOARD/GUIDED
    hold_before_s: float = 2.0  # after a takeoff, hold this long before engaging
    takeoff_timeout_s: float = 60.0
    on_complete: str = "land"  # hold | land
    on_error: str = "hold"  # hold | land
    land_timeout_s: float = 60.0
    duration_s: float = 0.0  # flight length; 0 = the scenario's simulation.duration


def parse_mavlink(sec: Section) -> MavlinkSettings:
    d = MavlinkSettings()
    out = MavlinkSettings(
        system_id=sec.integer("system_id", d.system_id, lo=1, hi=255),
        component_id=sec.integer("component_id", d.component_id, lo=1, hi=255),
        target_system=sec.integer("target_system", d.target_system, lo=0, hi=255),
        target_component=sec.integer("target_component", d.target_component, lo=0, hi=255),
        setpoint=sec.string("setpoint", d.setpoint, choices=SETPOINTS),
        heartbeat_timeout_s=sec.number("heartbeat_timeout_s", d.heartbeat_timeout_s, positive=True),
        link_lost_s=sec.number("link_lost_s", d.link_lost_s, positive=True),
        stale_after_s=sec.number("stale_after_s", d.stale_after_s, positive=True),
        arm_timeout_s=sec.number("arm_timeout_s", d.arm_timeout_s, positive=True),
        command_timeout_s=sec.number("command_timeout_s", d.command_timeout_s, positive=True),
        state_rate_hz=sec.number("state_rate_hz", d.state_rate_hz, nonneg=True),
        hover_throttle=sec.number("hover_throttle", d.hover_throttle, nonneg=True, hi=0.99),
        rate_loop_bandwidth=sec.number("rate_loop_bandwidth", d.rate_loop_bandwidth, nonneg=True),
        attitude_loop_bandwidth=sec.number("attitude_loop_bandwidth", d.attitude_loop_bandwidth, nonneg=True),
    )
    sec.done()
    return out


def parse_mission(sec: Section) -> MissionSettings:
    d = MissionSettings()
    out = MissionSettings(
        start=sec.string("start", d.start, choices=("auto", "ground", "airborne")),
        preroll_s=sec.number("preroll_s", d.preroll_s, lo=1.05),
        hold_before_s=sec.number("hold_before_s", d.hold_before_s, nonneg=True),
        takeoff_timeout_s=sec.number("takeoff_timeout_s", d.takeoff_timeout_s, positive=True),
        on_complete=sec.string("on_complete", d.on_complete, choices=("hold", "land")),
        on_error=sec.string("on_error", d.on_error, choices=("hold", "land")),
        land_timeout_s=sec.number("land_timeout_s", d.land_timeout_s, positive=True),
        duration_s=sec.number("duration_s", d.duration_s, nonneg=True),
    )
    sec.done()
    return out
