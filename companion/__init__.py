"""The vehicle's brain: model, flatness maps, controllers, MAVLink session, telemetry and CLI."""
