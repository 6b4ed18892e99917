"""Shared foundations of the companion and the SITL.

Both `companion/` (the vehicle's brain) and `sitl/` (the simulated world) import
this package; neither imports the other.  It holds only what both sides of the
MAVLink link must agree on: the optional JIT switch for numeric kernels, the
frame conversion between the paper frame and MAVLink NED/FRD, and the MAVLink
contract (payload-angle message, setpoint normalization).
"""
