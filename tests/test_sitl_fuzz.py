"""Hostile input, in process: every message of the dialect with hostile fields against a SITL that must outlive it.

A real-time `Server` runs in this process on a fake wall clock (it moves only when the SITL waits) and an
in-memory datagram link (`sitl.harness.memory_link`), so a run is deterministic for its seed and takes no
wall time of its own (the runner is `benchmarks.fuzz.fuzz_sitl`, the generator `slungload.io.fuzz.Hostile`).
Each period a batch of datagrams comes in: every message class of pymavlink's dialect (each at least once,
most several times) with hostile fields (NaN, inf, the float32 extremes, integer extremes, random bytes in
strings and arrays, out-of-range enums, random and wrong target ids, random source ids), MAVLink 1 frames,
frames with a bad checksum, truncated frames and random bytes; the messages the SITL handles come more
often, with values near what they mean (commands, modes, parameter names, setpoints, RC).  Meanwhile a
companion flies, among the hostile messages: a hover setpoint every period, and every 3 s it arms, takes
off and engages again (the hostile mode changes undo it), so the vehicle flies through the fuzz.
Asserted: no crash, no internal error (`SIM_CNT_INTERNAL`), a finite state after every step, a heartbeat at
every whole second of autopilot time, and a SITL that still answers when the fuzzing stops.
"""

import pytest

from benchmarks.fuzz import fuzz_sitl
from slungload.io.dialect import mavlink as m

SEED = 9
RATE_HZ = 100.0  # the SITL's period: fewer steps per simulated second, the same handlers
FUZZ_S = 12.0  # autopilot time under fuzz, then a clean second
HANDLED_REPEATS = 400  # each message type the SITL handles is sent this many times more than the others
ROUNDS = 10  # every message type of the dialect, this many times


@pytest.mark.parametrize("personality,start", [("px4", "airborne"), ("ardupilot", "landed"), ("px4", "landed"),
                                               ("ardupilot", "airborne")])
def test_every_dialect_message_with_hostile_fields(tmp_path, personality, start):
    run = fuzz_sitl(tmp_path, personality, start, SEED, ROUNDS, HANDLED_REPEATS, FUZZ_S, RATE_HZ)

    assert not run.crash, run.crash
    first = run.events.find("internal error")
    assert run.internal_errors == 0, run.events[first:first + 3000]  # the first one, with its traceback
    assert run.left == 0 and run.sent_types == {c.msgname for c in m.mavlink_map.values()}  # the whole dialect
    assert run.rx_messages > 0.8 * run.n_sent  # most arrived whole
    assert run.crc_errors > 0 and run.bad_frames > 0
    assert run.non_finite_from is None, f"state not finite from t = {run.non_finite_from:g} s"
    # A heartbeat at boot, then at every whole second of autopilot time (and those the fuzz requested).
    assert run.t_us >= (FUZZ_S + 0.9) * 1e6
    assert run.heartbeat_every_second
    # Still answering: the parameter (0 internal errors) and the requested heartbeat with its ACK.
    pv = [g for g in run.answers if g.get_type() == "PARAM_VALUE" and g.param_id == "SIM_CNT_INTERNAL"]
    acks = [g for g in run.answers if g.get_type() == "COMMAND_ACK" and g.command == m.MAV_CMD_REQUEST_MESSAGE]
    assert pv and pv[0].param_value == 0.0
    assert acks and acks[0].result == m.MAV_RESULT_ACCEPTED
    assert any(g.get_type() == "HEARTBEAT" for g in run.answers)
