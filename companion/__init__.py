"""The companion: the flight runtime (mission, MAVLink session, controllers, telemetry publisher), with ground
tools in `companion.ground` and study tools in `companion.studies` (companion/README.md)."""
