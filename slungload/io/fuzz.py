"""Hostile MAVLink input from one seeded generator: what the SITL's and the companion's fuzzing send.

`Hostile` builds messages of any class of pymavlink's dialect with hostile fields (NaN, inf, the float32
extremes, integer extremes, random bytes in strings and arrays, out-of-range enums, random and wrong target
ids), values near what the handled messages mean half the time, and datagrams of them as they could reach a
link: mostly well-formed, sometimes MAVLink 1, a flipped bit, cut short, noise, two frames in one.
`schedule` orders the classes to send; `split_frames` and `non_finite` read back what a program wrote.
The runners (benchmarks/fuzz.py) own the programs under test; this module knows neither.
"""

from __future__ import annotations

import math
import random

from slungload.io.dialect import mavlink as m

FLOATS = (math.nan, math.inf, -math.inf, 3.4028235e38, -3.4028235e38, 1.4e-45, 0.0, -0.0, 1.0, -1.0, 0.5, 2.0, 4.0,
          6.0, 9.0, 17.0, 32.0, 250.0, 1000.0, 65535.0, 65536.0, 16777216.0, 2147483648.0, -2147483649.0, 21196.0,
          2989.0)
INT_RANGE = {"uint8_t": (0, 2**8 - 1), "int8_t": (-2**7, 2**7 - 1), "uint16_t": (0, 2**16 - 1),
             "int16_t": (-2**15, 2**15 - 1), "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1),
             "uint64_t": (0, 2**64 - 1), "int64_t": (-2**63, 2**63 - 1)}
# Who a hostile frame claims to come from: a ground station mostly, else anyone (the SITL's side of a link).
GROUND_SOURCES = ((255, 255, 0, 1, 2), (190, 0, 1))


class Hostile:
    """Hostile field values and messages from one seeded generator.

    `modes`: the custom modes worth trying (SET_MODE); `param_names`: the parameters (PARAM_SET, _READ);
    `commands`: the MAV_CMDs the receiver implements (tried most of the time, any other else); `sources`:
    (system ids, component ids) a frame's header claims, each drawn uniformly, plus a random one sometimes.
    """

    def __init__(self, rng: random.Random, modes: list[int], param_names: list[str], commands: tuple,
                 sources: tuple = GROUND_SOURCES):
        self.rng = rng
        self.modes = list(modes)
        self.param_names = [n.encode() for n in param_names]
        self.implemented = tuple(commands)
        self.commands = list(m.enums["MAV_CMD"])
        self.systems, self.components = sources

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
        # Mostly addressed to the receiver (1, 1) or to everyone, so the handlers run; sometimes to someone else.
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
            f["command"] = r.choice(self.implemented) if r.random() < 0.8 else r.choice(self.commands)
        elif kind == "SET_MODE":
            f["base_mode"] = r.choice((m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, f["base_mode"]))
            f["custom_mode"] = r.choice(self.modes)
        elif kind in ("PARAM_SET", "PARAM_REQUEST_READ", "PARAM_VALUE"):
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
        elif kind == "HEARTBEAT":
            f["custom_mode"] = r.choice(self.modes)
            f["autopilot"] = r.choice((m.MAV_AUTOPILOT_PX4, m.MAV_AUTOPILOT_ARDUPILOTMEGA, m.MAV_AUTOPILOT_INVALID))

    def message(self, cls):
        f = self.fields(cls)
        self.meaningful(cls.msgname, f)
        return cls(**f)

    def datagram(self, msg, mav) -> bytes:
        """`msg` as it could reach a link: mostly well-formed, sometimes MAVLink 1, corrupted, cut or noise."""
        r = self.rng
        mav.srcSystem = r.choice((*self.systems, r.randrange(256)))
        mav.srcComponent = r.choice((*self.components, r.randrange(256)))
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


def schedule(rng: random.Random, handled: tuple, rounds: int, repeats: int) -> list:
    """Message classes in a seeded order: every one of the dialect `rounds` times, those named in `handled`
    `repeats` times more."""
    classes = list(m.mavlink_map.values())
    chosen = [c for c in classes if c.msgname in handled]
    if len(chosen) != len(handled):
        raise ValueError(f"not in the dialect: {sorted(set(handled) - {c.msgname for c in chosen})}")
    out = classes * rounds + chosen * repeats
    rng.shuffle(out)
    return out


def split_frames(data: bytes):
    """(message id, frame) of each frame in `data`, which must be unsigned MAVLink 2 frames back to back (what
    the SITL and the companion write, unsigned)."""
    i = 0
    while i < len(data):
        if data[i] != m.PROTOCOL_MARKER_V2:
            raise ValueError(f"not a MAVLink 2 frame at byte {i}")
        n = 12 + data[i + 1] + (13 if data[i + 2] & m.MAVLINK_IFLAG_SIGNED else 0)
        yield data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16, data[i:i + n]
        i += n


def non_finite(msg) -> list[str]:
    """The float fields of a decoded message that are not finite (arrays: name[i])."""
    bad = []
    for name, ftype in zip(msg.fieldnames, msg.fieldtypes):
        if ftype not in ("float", "double"):
            continue
        v = getattr(msg, name)
        if isinstance(v, (list, tuple)):
            bad += [f"{name}[{i}]" for i, x in enumerate(v) if not math.isfinite(x)]
        elif not math.isfinite(v):
            bad.append(name)
    return bad
