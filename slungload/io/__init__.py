"""Shared I/O: endpoints and the loopback policy, MAVLink links, tlogs, config loading, telemetry encoding and sending.

Both `companion/` and `sitl/` build on this layer; it builds on the pure core (`slungload.*`) and never
the other way round.
"""
