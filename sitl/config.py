"""The SITL's `[sitl]` section, validated: every error names its key (docs/sitl.md lists them, with units).

The world (plant, references, disturbances) comes from the shared sections
through `slungload.scenario`; this module adds the autopilot stand-in's own
settings.  Settings that the parameter protocol may edit live in mutable
dataclasses so a PARAM_SET changes the running SITL.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from slungload.io.config import Section, read_document
from slungload.errors import ConfigError
from slungload.scenario import World, parse_world
from slungload.io.telemetry import TelemetryConfig, config_from_document

PERSONALITIES = ("px4", "ardupilot")
STARTS = ("landed", "airborne")
# Streamed messages and their [sitl.streams] keys; the state set is sent in this order, PAYLOAD last.
STATE_STREAMS = ("local_position_ned", "attitude", "attitude_quaternion", "highres_imu", "payload")
OTHER_STREAMS = ("sys_status", "system_time")
STREAM_KEYS = OTHER_STREAMS + STATE_STREAMS
DEFAULT_STREAM_HZ = {"local_position_ned": 50.0, "attitude": 50.0, "attitude_quaternion": 50.0, "highres_imu": 50.0,
                     "payload": 50.0, "sys_status": 1.0, "system_time": 1.0}


@dataclass
class Failsafe:
    offboard_loss_s: float = 1.0  # PX4 COM_OF_LOSS_T
    hold_before_land_s: float = 5.0  # PX4 COM_FAIL_ACT_T: hold this long after the loss, then land
    guided_timeout_s: float = 3.0  # ArduPilot GUID_TIMEOUT
    disarm_after_land_s: float = 2.0  # PX4 COM_DISARM_LAND / ArduPilot DISARM_DELAY after a landing
    disarm_preflight_s: float = 10.0  # PX4 COM_DISARM_PRFLT: armed on the ground without taking off


@dataclass
class Inner:
    attitude_bandwidth: float = 6.5  # [rad/s] attitude loop (PX4 MC_PITCH_P, ArduPilot ATC_ANG_PIT_P)
    rate_bandwidth: float = 40.0  # [rad/s] rate loop
    max_rate: float = math.radians(220.0)  # [rad/s] pitch-rate limit (PX4 MC_PITCHRATE_MAX)
    max_tilt: float = math.radians(35.0)  # [rad] tilt limit of the internal position controller


@dataclass
class Hold:
    horizontal_bandwidth: float = 1.0  # [rad/s] internal position controller, x
    vertical_bandwidth: float = 2.0  # [rad/s] internal position controller, z
    takeoff_altitude: float = 2.5  # [m] above the ground (PX4 MIS_TAKEOFF_ALT)
    takeoff_speed: float = 1.0  # [m/s] (PX4 MPC_TKO_SPEED)
    land_speed: float = 0.5  # [m/s] (PX4 MPC_LAND_SPEED, ArduPilot LAND_SPEED)
    climb_speed_up: float = 2.5  # [m/s] ArduPilot WPNAV_SPEED_UP: climb rate at thrust 1 (GUID_OPTIONS bit 3 clear)
    climb_speed_down: float = 1.5  # [m/s] ArduPilot WPNAV_SPEED_DN: descent rate at thrust 0
    guid_options: int = 0  # ArduPilot GUID_OPTIONS (bit 3 = 8: SET_ATTITUDE_TARGET thrust is thrust)


@dataclass
class Noise:
    seed: int = 0
    position: float = 0.0  # [m] standard deviations of white noise added to what is sent
    velocity: float = 0.0  # [m/s]
    attitude: float = 0.0  # [rad]
    rate: float = 0.0  # [rad/s]
    accel: float = 0.0  # [m/s^2]
    payload_angle: float = 0.0  # [rad]
    payload_rate: float = 0.0  # [rad/s]
    delay_s: float = 0.0  # [s] measurement latency (sent samples are this old; time fields carry the sample time)

    @property
    def any(self) -> bool:
        return any(v > 0 for v in (self.position, self.velocity, self.attitude, self.rate, self.accel,
                                   self.payload_angle, self.payload_rate))


@dataclass
class CrashLimits:
    tilt_max: float = 1.2  # [rad] |theta| beyond this in flight is a crash
    touchdown_speed_max: float = 1.5  # [m/s] descent speed at ground contact beyond this is a crash
    tension_min: float = 0.0  # [N] cable tension below this (slack cable) is reported as a limit exceeded


@dataclass
class SitlSettings:
    personality: str = "px4"
    start: str = "landed"
    lockstep_rate_hz: float = 250.0
    sysid: int = 1
    compid: int = 1
    estimator_warmup_s: float = 0.5  # [s] of autopilot time before arming is allowed
    streams_at_boot: bool = True
    streams: dict = field(default_factory=lambda: dict(DEFAULT_STREAM_HZ))  # [Hz], 0 = off
    failsafe: Failsafe = field(default_factory=Failsafe)
    inner: Inner = field(default_factory=Inner)
    hold: Hold = field(default_factory=Hold)
    noise: Noise = field(default_factory=Noise)
    limits: CrashLimits = field(default_factory=CrashLimits)


@dataclass
class SitlConfig:
    world: World
    settings: SitlSettings
    controller_rate_hz: float | None  # [controller].rate_hz of the file, if any
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)  # [telemetry]: where the truth goes


def _sub(sec: Section, name: str) -> Section:
    return sec.table(name, required=False) or Section({}, sec.key(name))


def parse_settings(data: dict, world: World) -> tuple[SitlSettings, float | None]:
    """Validate `[sitl]` of a scenario document; the lockstep rate must divide the plant rate."""
    top = Section(data, "")
    ctrl = data.get("controller")
    ctrl_rate = None
    if isinstance(ctrl, dict) and isinstance(ctrl.get("rate_hz"), (int, float)) and not isinstance(
            ctrl.get("rate_hz"), bool) and ctrl["rate_hz"] > 0:
        ctrl_rate = float(ctrl["rate_hz"])
    sec = top.table("sitl", required=False) or Section({}, "sitl")
    s = SitlSettings()
    s.personality = sec.string("personality", "px4", choices=PERSONALITIES)
    s.start = sec.string("start", "landed", choices=STARTS)
    s.lockstep_rate_hz = sec.number("lockstep_rate_hz", ctrl_rate if ctrl_rate else 250.0, positive=True)
    s.sysid = sec.integer("sysid", 1, lo=1, hi=255)
    s.compid = sec.integer("compid", 1, lo=1, hi=255)
    s.estimator_warmup_s = sec.number("estimator_warmup_s", 0.5, nonneg=True, hi=600.0)
    s.streams_at_boot = sec.boolean("streams_at_boot", s.personality == "px4")

    st = _sub(sec, "streams")
    for k in STREAM_KEYS:
        s.streams[k] = st.number(k, DEFAULT_STREAM_HZ[k], nonneg=True, hi=10000.0)
    st.done()

    fs = _sub(sec, "failsafe")
    f = s.failsafe
    f.offboard_loss_s = fs.number("offboard_loss_s", f.offboard_loss_s, positive=True, hi=60.0)
    f.hold_before_land_s = fs.number("hold_before_land_s", f.hold_before_land_s, nonneg=True, hi=600.0)
    f.guided_timeout_s = fs.number("guided_timeout_s", f.guided_timeout_s, lo=0.1, hi=60.0)
    f.disarm_after_land_s = fs.number("disarm_after_land_s", f.disarm_after_land_s, nonneg=True, hi=600.0)
    f.disarm_preflight_s = fs.number("disarm_preflight_s", f.disarm_preflight_s, nonneg=True, hi=600.0)
    fs.done()

    ins = _sub(sec, "inner")
    i = s.inner
    i.attitude_bandwidth = ins.number("attitude_bandwidth", i.attitude_bandwidth, positive=True, hi=100.0)
    i.rate_bandwidth = ins.number("rate_bandwidth", i.rate_bandwidth, positive=True, hi=1000.0)
    i.max_rate = ins.number("max_rate", i.max_rate, positive=True, hi=50.0)
    i.max_tilt = ins.number("max_tilt", i.max_tilt, positive=True, hi=1.4)
    ins.done()

    hs = _sub(sec, "hold")
    h = s.hold
    h.horizontal_bandwidth = hs.number("horizontal_bandwidth", h.horizontal_bandwidth, positive=True, hi=10.0)
    h.vertical_bandwidth = hs.number("vertical_bandwidth", h.vertical_bandwidth, positive=True, hi=20.0)
    h.takeoff_altitude = hs.number("takeoff_altitude", h.takeoff_altitude, positive=True, hi=100.0)
    h.takeoff_speed = hs.number("takeoff_speed", h.takeoff_speed, positive=True, hi=10.0)
    h.land_speed = hs.number("land_speed", h.land_speed, positive=True, hi=5.0)
    h.climb_speed_up = hs.number("climb_speed_up", h.climb_speed_up, positive=True, hi=20.0)
    h.climb_speed_down = hs.number("climb_speed_down", h.climb_speed_down, positive=True, hi=20.0)
    h.guid_options = hs.integer("guid_options", h.guid_options, lo=0, hi=2**31 - 1)
    hs.done()

    ns = _sub(sec, "noise")
    n = s.noise
    n.seed = ns.integer("seed", 0, lo=0)
    for k in ("position", "velocity", "attitude", "rate", "accel", "payload_angle", "payload_rate"):
        setattr(n, k, ns.number(k, 0.0, nonneg=True, hi=100.0))
    n.delay_s = ns.number("delay_s", 0.0, nonneg=True, hi=1.0)
    ns.done()

    ls = _sub(sec, "limits")
    c = s.limits
    c.tilt_max = ls.number("tilt_max", c.tilt_max, positive=True, hi=math.pi)
    c.touchdown_speed_max = ls.number("touchdown_speed_max", c.touchdown_speed_max, positive=True, hi=100.0)
    c.tension_min = ls.number("tension_min", c.tension_min, hi=1000.0)
    ls.done()
    sec.done()

    check_rate(s.lockstep_rate_hz, world.plant_rate_hz, "sitl.lockstep_rate_hz")
    return s, ctrl_rate


def check_rate(rate_hz: float, plant_rate_hz: float, key: str) -> int:
    """Plant steps per lockstep period; the period must be a whole number of plant steps."""
    n = plant_rate_hz / rate_hz
    if round(n) < 1 or abs(n - round(n)) > 1e-9 * n:
        raise ConfigError(key, f"must divide plant.rate_hz ({plant_rate_hz:g} Hz), got {rate_hz:g} Hz")
    return int(round(n))


def load(path) -> SitlConfig:
    data = read_document(path)
    world = parse_world(data, str(path))
    settings, ctrl_rate = parse_settings(data, world)
    telemetry = config_from_document(data)
    return SitlConfig(world=world, settings=settings, controller_rate_hz=ctrl_rate, telemetry=telemetry)
