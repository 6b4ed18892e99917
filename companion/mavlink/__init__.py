"""The companion's MAVLink layer: state assembly, setpoint adapters, link budget, session and mission."""
