"""How PX4 and ArduPilot (Copter) name and number their flight modes, and what each mode does here.

PX4 packs ``custom_mode`` as main mode in bits 16-23 and sub mode in bits
24-31 (pymavlink's ``px4_map`` agrees); ArduCopter sends its mode number.
Each supported mode maps to one behaviour of `sitl.vehicle`:

    hold      hold the position where the mode was entered (PX4 AUTO.LOITER, POSCTL; ArduPilot LOITER, BRAKE)
    takeoff   climb to the takeoff altitude, then hold (PX4 AUTO.TAKEOFF)
    land      descend at the land speed, disarm on the ground (AUTO.LAND, LAND)
    rtl       return above home at the current altitude, then land (AUTO.RTL, RTL)
    offboard  follow the companion's setpoints (PX4 OFFBOARD)
    guided    hold, takeoff on command, or follow attitude setpoints (ArduPilot GUIDED)
    manual    motors idle: armable on the ground only, there is no RC (ArduPilot STABILIZE)

ArduPilot modes also say what ArduCopter checks before entering or arming in
them: whether they need a position estimate (`needs_position`: refused
before the estimator is ready) and how the pilot's throttle stick is read
(`stick`: "manual", throttle stick = throttle, must be at its minimum to
arm; "climb", stick = climb rate, must not be above mid-stick; None, not
read, as in GUIDED when armed from a ground station).  PX4 modes check
neither here.
"""

from __future__ import annotations

from dataclasses import dataclass

from slungload.io.dialect import mavlink

PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7,
            "RATTITUDE": 8}
PX4_AUTO_SUB = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6}

AP_COPTER = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "CIRCLE": 7,
             "LAND": 9, "DRIFT": 11, "SPORT": 13, "FLIP": 14, "AUTOTUNE": 15, "POSHOLD": 16, "BRAKE": 17,
             "THROW": 18, "AVOID_ADSB": 19, "GUIDED_NOGPS": 20, "SMART_RTL": 21}

AUTO_FLAGS = (mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
              | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED)
MANUAL_FLAGS = mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


@dataclass(frozen=True)
class Mode:
    name: str  # as the ground stations show it
    custom_mode: int
    kind: str  # behaviour, see the module docstring
    flags: int  # base_mode flags besides CUSTOM_MODE_ENABLED and SAFETY_ARMED
    armable: bool
    needs_position: bool = False
    stick: str | None = None  # None | "manual" | "climb", see the module docstring


@dataclass(frozen=True)
class Personality:
    name: str
    autopilot: int  # MAV_AUTOPILOT_*
    modes: tuple  # supported Mode objects
    known: dict  # custom_mode -> name of every mode the real autopilot has (for refusal messages)
    boot_mode: str  # mode at boot on the ground
    hold_mode: str  # mode of an airborne start, and of a failsafe hold
    engage_mode: str  # mode in which the companion's setpoints fly the vehicle

    def by_name(self, name: str) -> Mode:
        for m in self.modes:
            if m.name == name:
                return m
        raise KeyError(name)

    def by_custom(self, custom_mode: int) -> Mode | None:
        for m in self.modes:
            if m.custom_mode == custom_mode:
                return m
        return None

    def custom_from_command(self, param2: float, param3: float) -> int:
        """custom_mode of MAV_CMD_DO_SET_MODE (param1 base mode, param2 main/custom mode, param3 sub mode)."""
        if self.name == "px4":
            return px4_custom_mode(int(param2), int(param3))
        return int(param2)

    def describe(self, custom_mode: int) -> str:
        if self.name == "px4":
            main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
            return self.known.get(custom_mode, f"main {main} sub {sub}")
        return self.known.get(custom_mode, f"mode {custom_mode}")


def _px4() -> Personality:
    def m(name, main, sub, kind, flags, armable):
        return Mode(name, px4_custom_mode(main, sub), kind, flags, armable)

    modes = (
        m("POSCTL", 3, 0, "hold", MANUAL_FLAGS, True),
        m("AUTO.LOITER", 4, 3, "hold", AUTO_FLAGS, True),
        m("AUTO.TAKEOFF", 4, 2, "takeoff", AUTO_FLAGS, True),
        m("AUTO.LAND", 4, 6, "land", AUTO_FLAGS, False),
        m("AUTO.RTL", 4, 5, "rtl", AUTO_FLAGS, False),
        m("OFFBOARD", 6, 0, "offboard", AUTO_FLAGS, True),
    )
    known = {px4_custom_mode(v): k for k, v in PX4_MAIN.items() if k != "AUTO"}
    known.update({px4_custom_mode(4, v): f"AUTO.{k}" for k, v in PX4_AUTO_SUB.items()})
    return Personality("px4", mavlink.MAV_AUTOPILOT_PX4, modes, known, boot_mode="AUTO.LOITER",
                       hold_mode="AUTO.LOITER", engage_mode="OFFBOARD")


def _ardupilot() -> Personality:
    guided = mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | MANUAL_FLAGS
    modes = (
        Mode("STABILIZE", 0, "manual", MANUAL_FLAGS, True, stick="manual"),
        Mode("GUIDED", 4, "guided", guided, True, needs_position=True),
        Mode("LOITER", 5, "hold", MANUAL_FLAGS, True, needs_position=True, stick="climb"),
        Mode("RTL", 6, "rtl", guided, False, needs_position=True),
        Mode("LAND", 9, "land", guided, False),
        Mode("BRAKE", 17, "hold", guided, False, needs_position=True),
    )
    return Personality("ardupilot", mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, modes, {v: k for k, v in AP_COPTER.items()},
                       boot_mode="STABILIZE", hold_mode="LOITER", engage_mode="GUIDED")


PERSONALITIES = {"px4": _px4(), "ardupilot": _ardupilot()}
