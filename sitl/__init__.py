"""The simulated world: the slung-load plant and an autopilot stand-in that speaks MAVLink.

Nothing here imports `companion`; the two sides talk only MAVLink.
"""
