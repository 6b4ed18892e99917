"""How a flight ends: `Outcome`, whose values are the exit codes of `companion run` (docs/mavlink.md, "Exit codes").

Its own module so that both `companion.mission` (which returns it) and `companion.mavlink.flight` (which
decides it) import it without importing each other.
"""

from __future__ import annotations

import enum


class Outcome(enum.Enum):
    """How a flight ended; the value is the exit code of `companion run`.

    The codes are the `exit_code`s of the `CompanionError`s that end a flight (tests/test_companion_e2e.py
    checks that each has its outcome; 6-12 are the verdicts of companion.mavlink.watchdog) and of an
    interruption (companion.mavlink.flight.EXIT_INTERRUPTED).  summary.json carries the name and the code.
    """

    COMPLETED = 0  # flown and left as `mission.on_complete` says
    ERROR = 1  # stale state, a refused setpoint, an unsupported autopilot, GUID_OPTIONS...
    INVALID = 2  # a bad value found once the link was open
    LINK_LOST = 3  # nothing received for `link_lost_s`
    REFUSED = 4  # the autopilot refused (arming, a mode)
    TIMEOUT = 5  # a wait ran out (no heartbeat, no ACK, takeoff, landing)
    CRASHED = 6  # the autopilot says so (STATUSTEXT, EMERGENCY), disarmed in flight, tilt or ground impact
    FAILSAFE = 7  # the autopilot went into its own failsafe (left to it: no mode request)
    TAKEN_OVER = 8  # someone else changed the mode: streaming stopped at once, no mode request
    SETPOINTS_IGNORED = 9  # the autopilot does not fly what it is sent (refusals, the vehicle's response)
    IMPLAUSIBLE_STATE = 10  # outside the [watchdog] envelope (angles, rates, speed, position, jumps, quaternion)
    CLOCK_ANOMALY = 11  # the autopilot clock went backwards, wrapped, jumped ahead or stalled
    DEGRADED = 12  # missed periods, latency or message loss beyond [watchdog] bounds, after a warning
    INTERRUPTED = 130  # Ctrl-C or SIGTERM, after asking for `mission.on_error`

    @property
    def exit_code(self) -> int:
        return self.value
