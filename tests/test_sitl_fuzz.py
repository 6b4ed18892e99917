"""Hostile input, in process: every message of the dialect with hostile fields against a SITL that must outlive it.

A real-time `Server` runs in this process on a fake wall clock (it moves only when the SITL waits) and an
in-memory datagram link (`sitl.harness.memory_link`), so a run is deterministic for its seed and takes no
wall time of its own.  Each period a batch of datagrams comes in: every message class of pymavlink's dialect
(each at least once, most several times) with hostile fields (NaN, inf, the float32 extremes, integer
extremes, random bytes in strings and arrays, out-of-range enums, random and wrong target ids, random source
ids), MAVLink 1 frames, frames with a bad checksum, truncated frames and random bytes; the messages the SITL
handles come more often, with values near what they mean (commands, modes, parameter names, setpoints, RC).
Meanwhile a companion flies, among the hostile messages: a hover setpoint every period, and every 3 s it
arms, takes off and engages again (the hostile mode changes undo it), so the vehicle flies through the fuzz.
Asserted: no internal error (`SIM_CNT_INTERNAL`), a finite state after every step, a heartbeat at every whole
second of autopilot time, and a SITL that still answers when the fuzzing stops.
"""

import math
import random

import numpy as np
import pytest

from sitl.harness import FakeWallClock, memory_link, write_config
from sitl.personality import PERSONALITIES
from slungload.io.dialect import mavlink as m

SEED = 9
RATE_HZ = 100.0  # the SITL's period: fewer steps per simulated second, the same handlers
FUZZ_S = 12.0  # autopilot time under fuzz, then a clean second
HANDLED_REPEATS = 400  # each message type the SITL handles is sent this many times more than the others
ROUNDS = 10  # every message type of the dialect, this many times

FLOATS = (math.nan, math.inf, -math.inf, 3.4028235e38, -3.4028235e38, 1.4e-45, 0.0, -0.0, 1.0, -1.0, 0.5, 2.0, 4.0,
          6.0, 9.0, 17.0, 32.0, 250.0, 1000.0, 65535.0, 65536.0, 16777216.0, 2147483648.0, -2147483649.0, 21196.0,
          2989.0)
INT_RANGE = {"uint8_t": (0, 2**8 - 1), "int8_t": (-2**7, 2**7 - 1), "uint16_t": (0, 2**16 - 1),
             "int16_t": (-2**15, 2**15 - 1), "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1),
             "uint64_t": (0, 2**64 - 1), "int64_t": (-2**63, 2**63 - 1)}
HANDLED = ("COMMAND_LONG", "COMMAND_INT", "SET_MODE", "SET_ACTUATOR_CONTROL_TARGET", "SET_ATTITUDE_TARGET",
           "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET", "REQUEST_DATA_STREAM", "MISSION_REQUEST_LIST",
           "TIMESYNC", "RC_CHANNELS_OVERRIDE", "HEARTBEAT", "SYSTEM_TIME", "PING")
IMPLEMENTED_COMMANDS = (m.MAV_CMD_COMPONENT_ARM_DISARM, m.MAV_CMD_DO_SET_MODE, m.MAV_CMD_NAV_TAKEOFF,
                        m.MAV_CMD_NAV_LAND, m.MAV_CMD_NAV_RETURN_TO_LAUNCH, m.MAV_CMD_SET_MESSAGE_INTERVAL,
                        m.MAV_CMD_GET_MESSAGE_INTERVAL, m.MAV_CMD_REQUEST_MESSAGE,
                        m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES)


class Hostile:
    """Hostile field values and messages from one seeded generator."""

    def __init__(self, rng: random.Random, personality: str, param_names: list[str]):
        self.rng = rng
        self.modes = [md.custom_mode for md in PERSONALITIES[personality].modes]
        self.param_names = [n.encode() for n in param_names]
        self.commands = list(m.enums["MAV_CMD"])

    def float(self) -> float:
        r = self.rng
        pick = r.random()
        if pick < 0.6:
            return r.choice(FLOATS)
        return r.uniform(-2.0, 2.0) if pick < 0.8 else r.uniform(-1e9, 1e9)

    def int(self, ftype: str) -> int:
        r = self.rng
        lo, hi = INT_RANGE[ftype]
        return r.choice((lo, hi, 0, 1, r.randint(lo, hi), r.randint(max(lo, 0), min(hi, 32))))

    def chars(self, n: int) -> bytes:
        return bytes(self.rng.randrange(256) for _ in range(self.rng.randint(0, n)))

    def scalar(self, ftype: str):
        return self.float() if ftype in ("float", "double") else self.int(ftype)

    def fields(self, cls) -> dict:
        length = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
        out = {}
        for name, ftype in zip(cls.fieldnames, cls.fieldtypes):
            n = length[name]
            if ftype == "char":
                out[name] = self.chars(n) if n else bytes([self.rng.randrange(256)])  # a string, or one char
            elif n:
                out[name] = [self.scalar(ftype) for _ in range(n)]
            else:
                out[name] = self.scalar(ftype)
        r = self.rng
        # Mostly addressed to the SITL (1, 1) or to everyone, so the handlers run; sometimes to someone else.
        if "target_system" in out:
            out["target_system"] = r.choice((1, 1, 1, 0, 2, 255, r.randrange(256)))
        if "target_component" in out:
            out["target_component"] = r.choice((1, 1, 0, 190, 255, r.randrange(256)))
        return out

    def meaningful(self, kind: str, f: dict) -> None:
        """Values near what the handled messages mean (still hostile half the time)."""
        r = self.rng
        if r.random() < 0.5:
            return
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            f["command"] = r.choice(IMPLEMENTED_COMMANDS) if r.random() < 0.8 else r.choice(self.commands)
        elif kind == "SET_MODE":
            f["base_mode"] = r.choice((m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, f["base_mode"]))
            f["custom_mode"] = r.choice(self.modes)
        elif kind in ("PARAM_SET", "PARAM_REQUEST_READ"):
            f["param_id"] = r.choice(self.param_names)
            if kind == "PARAM_REQUEST_READ":
                f["param_index"] = r.choice((-1, r.randint(-1, len(self.param_names) + 2)))
        elif kind == "RC_CHANNELS_OVERRIDE":
            f["chan3_raw"] = r.choice((0, 65535, 1000, 1100, 1500, 1900, 2000))
        elif kind == "REQUEST_DATA_STREAM":
            f["req_stream_id"] = r.randint(0, 12)
        elif kind == "SET_ACTUATOR_CONTROL_TARGET":
            f["group_mlx"] = 0
            f["controls"] = [r.uniform(-1.2, 1.2) for _ in range(8)]
        elif kind == "SET_ATTITUDE_TARGET":
            th = r.uniform(-0.5, 0.5)
            f["q"] = [math.cos(th / 2), 0.0, math.sin(th / 2), 0.0]
            f["thrust"] = r.uniform(-0.2, 1.2)
            f["type_mask"] = r.choice((0, 7, 0b10000111, 0b01000000, 0xFF))

    def message(self, cls):
        f = self.fields(cls)
        self.meaningful(cls.msgname, f)
        return cls(**f)

    def datagram(self, msg, mav) -> bytes:
        """`msg` as it could reach a link: mostly well-formed, sometimes MAVLink 1, corrupted, cut or noise."""
        r = self.rng
        mav.srcSystem = r.choice((255, 255, 0, 1, 2, r.randrange(256)))
        mav.srcComponent = r.choice((190, 0, 1, r.randrange(256)))
        pick = r.random()
        mav1 = pick < 0.05 and msg.get_msgId() < 256 and msg.unpacker.size < 256  # what MAVLink 1 can carry
        data = bytearray(msg.pack(mav, force_mavlink1=mav1))
        if 0.05 <= pick < 0.08:
            data[r.randrange(len(data))] ^= 1 << r.randrange(8)  # a flipped bit: checksum or header broken
        elif 0.08 <= pick < 0.10:
            data = data[:r.randrange(len(data))]  # cut short
        elif 0.10 <= pick < 0.11:
            data = bytearray(self.chars(300))  # noise
        elif 0.11 <= pick < 0.13:
            data += msg.pack(mav)  # two frames in one datagram
        return bytes(data)


def companion(personality: str, t: float, period: int) -> list:
    """What a companion sends at `t` [s] (the `period`-th): a hover setpoint, and every 3 s arm, take off, engage."""
    px4 = personality == "px4"
    out = [m.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0, 0, 0, 0.343, 0, 0, 0, 0]) if px4 else
           m.MAVLink_set_attitude_target_message(0, 1, 1, 0b111, [1, 0, 0, 0], 0, 0, 0, 0.5)]
    phase = period % int(3 * RATE_HZ)
    custom = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if phase == 0:
        out += [m.MAVLink_command_long_message(1, 1, m.MAV_CMD_DO_SET_MODE, 0, custom, 4, 0, 0, 0, 0, 0)] if not px4 \
            else []
        out += [m.MAVLink_command_long_message(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0),
                m.MAVLink_command_long_message(1, 1, m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 2.0)]
    elif phase == int(2 * RATE_HZ):
        out.append(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_DO_SET_MODE, 0, custom, 6 if px4 else 4, 0, 0, 0,
                                                  0, 0))
    return out


def frames(data: bytes):
    """(message id, frame) of each MAVLink 2 frame the SITL wrote (it writes unsigned MAVLink 2 only)."""
    i = 0
    while i < len(data):
        assert data[i] == m.PROTOCOL_MARKER_V2
        n = 12 + data[i + 1]
        yield data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16, data[i:i + n]
        i += n


def schedule(rng: random.Random) -> list:
    """Message classes in a seeded order: every one of the dialect ROUNDS times, the handled ones more."""
    classes = list(m.mavlink_map.values())
    handled = [c for c in classes if c.msgname in HANDLED]
    assert len(handled) == len(HANDLED)
    out = classes * ROUNDS + handled * HANDLED_REPEATS
    rng.shuffle(out)
    return out


@pytest.mark.parametrize("personality,start", [("px4", "airborne"), ("ardupilot", "landed"), ("px4", "landed"),
                                               ("ardupilot", "airborne")])
def test_every_dialect_message_with_hostile_fields(tmp_path, monkeypatch, personality, start):
    from sitl import config, server as server_module

    cfg = config.load(write_config(tmp_path / "fuzz.toml", sitl=f'[sitl]\npersonality = "{personality}"\n'
                                   f'start = "{start}"\nlockstep_rate_hz = {RATE_HZ}\nestimator_warmup_s = 0.2\n'))
    rng = random.Random(f"{SEED}-{personality}-{start}")
    todo = schedule(rng)
    n_sent = len(todo)
    per_step = math.ceil(len(todo) / (FUZZ_S * RATE_HZ))
    heartbeats = []  # autopilot time [us] of each heartbeat written
    answers = []  # frames written after the fuzzing stopped
    stepped_to = []  # (t_us, finite) after every wait

    def on_write(data: bytes) -> None:
        for mid, frame in frames(data):
            if mid == m.MAVLINK_MSG_ID_HEARTBEAT:
                heartbeats.append(server.ap.t_us)
            if clean["sent"]:
                answers.append(frame)

    link, transport = memory_link(cfg.settings.sysid, cfg.settings.compid, on_write)
    monkeypatch.setattr(server_module, "open_link", lambda *a, **kw: link)
    sender = m.MAVLink(None, 255, 190)
    clean = {"sent": False}
    sent_types = set()

    def script(t: float, fds) -> None:
        v = server.ap.vehicle
        stepped_to.append((server.ap.t_us, bool(np.isfinite(v.state).all() and np.isfinite(v.applied).all()
                                                and np.isfinite(v.dist).all())))
        if todo and t < FUZZ_S:
            sender.srcSystem, sender.srcComponent = 255, 190
            transport.incoming.extend(msg.pack(sender) for msg in companion(personality, t, len(stepped_to)))
            for _ in range(per_step):
                if not todo:
                    break
                msg = hostile.message(todo.pop())
                sent_types.add(msg.get_type())
                transport.incoming.append(hostile.datagram(msg, sender))
        elif not clean["sent"] and t >= FUZZ_S:
            clean["sent"] = True
            sender.srcSystem, sender.srcComponent = 255, 190
            for msg in (m.MAVLink_param_request_read_message(1, 1, b"SIM_CNT_INTERNAL", -1),
                        m.MAVLink_command_long_message(1, 1, m.MAV_CMD_REQUEST_MESSAGE, 0,
                                                       m.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0)):
                transport.incoming.append(msg.pack(sender))

    clock = FakeWallClock(None, script, until=FUZZ_S + 1.0)
    server = server_module.Server(cfg, ["udpin:127.0.0.1:0"], clock="realtime", rate_hz=RATE_HZ,
                                  log_dir=str(tmp_path / "log"), monotonic=clock)
    clock.server = server
    server.waiter = clock
    hostile = Hostile(rng, personality, [p.name for p in server.ap.params.table.params])
    server.serve()

    ap = server.ap
    events = (tmp_path / "log" / "events.txt").read_text()
    first = events.find("internal error")
    assert ap.counters["internal_errors"] == 0, events[first:first + 3000]  # the first one, with its traceback
    assert not todo and sent_types == {c.msgname for c in m.mavlink_map.values()}  # every message of the dialect
    assert link.stats.rx_messages > 0.8 * n_sent  # most arrived whole
    assert link.stats.crc_errors > 0 and link.stats.bad_frames > 0
    bad = [t for t, finite in stepped_to if not finite]
    assert not bad, f"state not finite from t = {bad[0] / 1e6:g} s"
    # A heartbeat at boot, then at every whole second of autopilot time (and those the fuzz requested).
    assert ap.t_us >= (FUZZ_S + 0.9) * 1e6
    assert {k * 1_000_000 for k in range(1 + ap.t_us // 1_000_000)} <= set(heartbeats)
    # Still answering: the parameter (0 internal errors) and the requested heartbeat with its ACK.
    parser = m.MAVLink(None)
    got = [parser.decode(bytearray(f)) for f in answers]
    pv = [g for g in got if g.get_type() == "PARAM_VALUE" and g.param_id == "SIM_CNT_INTERNAL"]
    acks = [g for g in got if g.get_type() == "COMMAND_ACK" and g.command == m.MAV_CMD_REQUEST_MESSAGE]
    assert pv and pv[0].param_value == 0.0
    assert acks and acks[0].result == m.MAV_RESULT_ACCEPTED
    assert any(g.get_type() == "HEARTBEAT" for g in got)
