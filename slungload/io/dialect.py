"""The one MAVLink dialect both sides build messages with and read constants from, and the wire constants
that pymavlink does not define.

pymavlink picks its wire protocol (MAVLink 1 or 2) when it is first imported, from MAVLINK20: this module
sets it before importing, so import MAVLink through here (`from slungload.io.dialect import mavlink`).
`mavlink` is the dialect that `mavutil` connections parse with (ardupilotmega, a superset of common).
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402

mavlink = mavutil.mavlink

# ArduPilot GUID_OPTIONS bit 3: in GUIDED, SET_ATTITUDE_TARGET thrust is thrust, not a climb rate.
GUID_OPTIONS_THRUST = 8

# MAV_SEVERITY -> the telemetry schema's severity names (docs/telemetry.md).
TELEMETRY_SEVERITY = {
    mavlink.MAV_SEVERITY_EMERGENCY: "critical", mavlink.MAV_SEVERITY_ALERT: "critical",
    mavlink.MAV_SEVERITY_CRITICAL: "critical", mavlink.MAV_SEVERITY_ERROR: "error",
    mavlink.MAV_SEVERITY_WARNING: "warning", mavlink.MAV_SEVERITY_NOTICE: "notice",
    mavlink.MAV_SEVERITY_INFO: "info", mavlink.MAV_SEVERITY_DEBUG: "debug",
}


def telemetry_severity(severity: int) -> str:
    """The telemetry severity name of a MAV_SEVERITY (unknown values read as info)."""
    return TELEMETRY_SEVERITY.get(severity, "info")
