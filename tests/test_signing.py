"""MAVLink 2 signing (docs/security.md): key files, the SITL's policy, the companion's refusal of an autopilot
that does not sign, and a signed lockstep flight under attack whose outputs never hold the key.

The policy tests run a lockstep `Server` in this process on in-memory datagram links and a fake wall clock
(`sitl.harness`); the test is the companion, signing with the key, and the attacker beside it.
"""

import hashlib
import importlib.util
import json
import os
import stat
import subprocess
import sys

import pytest

from companion.mavlink.watchdog import SETPOINT_WORDS
from sitl.harness import FakeWallClock, memory_link, write_config
from slungload.errors import ConfigError
from slungload.io import keyfile
from slungload.io.dialect import mavlink as m
from slungload.io.signing import Signing, signing_timestamp
from slungload.io.tlog import TlogWriter
from slungload.params import TABLE_I
from tests.procs import ROOT, companion, sitl

KEY = bytes(range(32))
OTHER = bytes(range(100, 132))
HOVER = TABLE_I.hover_thrust / 20.0  # the paper scenario's u1_max
AIRBORNE = ('[sitl]\npersonality = "px4"\nstart = "airborne"\nlockstep_rate_hz = 250.0\nestimator_warmup_s = 0.1\n'
            'streams_at_boot = true\n')
PX4_OFFBOARD = 6


# --- key files ------------------------------------------------------------------------------------------------

def private(path, text: str, mode: int = 0o600):
    path.write_text(text)
    os.chmod(path, mode)
    return path


def test_a_key_file_is_64_hex_characters_private_to_its_owner(tmp_path):
    f = private(tmp_path / "k", KEY.hex() + "\n")
    assert keyfile.read_key_file(f) == KEY
    os.chmod(f, 0o400)
    assert keyfile.read_key_file(f) == KEY
    os.chmod(f, 0o644)
    with pytest.raises(ConfigError) as e:
        keyfile.read_key_file(f)
    assert str(f) in str(e.value) and "0644" in str(e.value) and KEY.hex() not in str(e.value)
    for bad in ("00" * 31, "zz" * 32, KEY.hex() + "00", ""):
        private(f, bad)
        with pytest.raises(ConfigError, match="64 hex characters"):
            keyfile.read_key_file(f)
    with pytest.raises(ConfigError, match="cannot read"):
        keyfile.read_key_file(tmp_path / "missing")


def test_a_passphrase_gives_the_key_mavproxy_derives(tmp_path):
    f = private(tmp_path / "p", "correct horse battery staple\n")
    # MAVProxy's signing module: hashlib.sha256(passphrase.encode('ascii')).digest()
    assert keyfile.read_passphrase_file(f) == hashlib.sha256(b"correct horse battery staple").digest()
    os.chmod(f, 0o640)
    with pytest.raises(ConfigError, match="0640"):
        keyfile.read_passphrase_file(f)
    for bad in ("", "\n", "two\nlines\n"):
        private(f, bad)
        with pytest.raises(ConfigError, match="one non-empty line"):
            keyfile.read_passphrase_file(f)


def test_keygen_writes_a_fresh_private_key_and_overwrites_only_with_force(tmp_path):
    f = tmp_path / "k"
    r = companion("keygen", str(f))
    assert r.returncode == 0, r.stderr
    assert stat.S_IMODE(f.stat().st_mode) == 0o600
    first = keyfile.read_key_file(f)
    assert first.hex() not in r.stdout + r.stderr
    r = companion("keygen", str(f))
    assert r.returncode == 2 and "exists" in r.stderr and "Traceback" not in r.stderr
    assert keyfile.read_key_file(f) == first
    os.chmod(f, 0o644)
    assert companion("keygen", str(f), "--force").returncode == 0
    assert stat.S_IMODE(f.stat().st_mode) == 0o600 and keyfile.read_key_file(f) != first


def test_the_sitl_refuses_a_readable_key_file_in_one_line(tmp_path):
    f = private(tmp_path / "k", KEY.hex(), 0o644)
    r = subprocess.run([sys.executable, "-m", "sitl.cli", "--config", "paper", "--mavlink", "udpin:127.0.0.1:0",
                        "--signing-key", str(f), "--no-telemetry"], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1] == (f"sitl: error: --signing-key: {f} has mode 0644: a signing secret "
                                                 f"must be private to its owner (chmod 600 {f})")


def test_run_and_demo_read_the_key_before_starting_anything(tmp_path):
    f = private(tmp_path / "pass", "a passphrase\n", 0o604)
    run = ("run", "--connect", "udpout:127.0.0.1:9", "--config", "paper")
    for args in (run, ("demo", "--out", str(tmp_path / "d"))):
        r = companion(*args, "--signing-passphrase-file", str(f), timeout=120)
        assert r.returncode == 2 and "Traceback" not in r.stderr
        assert r.stderr.strip().splitlines()[-1].endswith(f"--signing-passphrase-file: {f} has mode 0604: a signing "
                                                          f"secret must be private to its owner (chmod 600 {f})")
    assert not (tmp_path / "d" / "sitl").exists()  # the demo started no SITL


# --- pymavlink's check and the gaps filled ---------------------------------------------------------------------

def sender(key, sysid=255, compid=190, timestamp=None, link_id=0):
    mav = m.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        s = mav.signing
        s.secret_key, s.sign_outgoing, s.link_id = key, True, link_id
        s.timestamp = signing_timestamp(1.8e9) if timestamp is None else timestamp
    return mav


def heartbeat():
    return m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)


def receiver(signing=None):
    link, transport = memory_link(1, 1, lambda data: None)
    if signing is not None:
        signing.attach(link, 0)
    return link, transport


def test_a_forged_frame_far_ahead_does_not_freeze_the_legit_stream():
    legit, forger = sender(KEY), sender(OTHER, timestamp=signing_timestamp(1.8e9) + 10 ** 12)
    # pymavlink alone moves the stream's timestamp before it checks the signature: the legit stream is frozen.
    bare = m.MAVLink(None)
    bare.robust_parsing = True
    bare.signing.secret_key = KEY
    frames = [heartbeat().pack(legit), heartbeat().pack(forger), heartbeat().pack(legit)]
    assert [x.get_type() for f in frames for x in bare.parse_buffer(f)] == ["HEARTBEAT", "BAD_DATA", "BAD_DATA"]
    signing = Signing(KEY)
    link, transport = receiver(signing)
    legit = sender(KEY)
    for f in (heartbeat().pack(legit), heartbeat().pack(forger), heartbeat().pack(legit)):
        transport.incoming.append(f)
    assert [x.get_type() for x in link.poll()] == ["HEARTBEAT", "HEARTBEAT"]
    assert signing.refused == {"unsigned": 0, "bad_signature": 1, "replay": 0}


def test_refusals_are_counted_by_reason_and_timestamps_must_move_forward():
    signing = Signing(KEY)
    link, transport = receiver(signing)
    legit = sender(KEY)
    first = heartbeat().pack(legit)
    second = heartbeat().pack(legit)
    for f in (first, second, first, second, heartbeat().pack(sender(None)), heartbeat().pack(sender(OTHER))):
        transport.incoming.append(f)
    assert len(link.poll()) == 2
    assert signing.refused == {"unsigned": 1, "bad_signature": 1, "replay": 2}
    assert link.stats.crc_errors == 4 and link.stats.rx_messages == 2
    # A new stream more than a minute behind our clock is a replay too (pymavlink's rule, kept).
    old = heartbeat().pack(sender(KEY, sysid=7, timestamp=legit.signing.timestamp - 7_000_000))
    transport.incoming.append(old)
    assert link.poll() == [] and signing.refused["replay"] == 3


def test_the_links_of_one_program_share_their_streams():
    signing = Signing(KEY)
    a, ta = receiver(signing)
    b, tb = receiver(signing)
    frame = heartbeat().pack(sender(KEY))
    ta.incoming.append(frame)
    tb.incoming.append(frame)  # captured on one link, replayed on the other
    assert len(a.poll()) == 1 and b.poll() == []
    assert signing.refused["replay"] == 1


def test_the_companion_refuses_only_its_autopilots_unsigned_heartbeat():
    from companion.mavlink.session import Refused, Session
    from slungload.io.schema import MavlinkSettings

    now = [0.0]
    signing = Signing(KEY)
    link, transport = memory_link(1, 191, lambda data: None)
    signing.attach(link, 0)
    session = Session(link, MavlinkSettings(link_lost_s=1e9, heartbeat_timeout_s=1.0), clock=lambda: now[0])
    session.signing = signing
    gcs = m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
    transport.incoming.append(gcs.pack(sender(None, 255, 190)))  # an unsigned ground station on the same link
    session.pump()
    assert signing.last_refused[m.MAVLINK_MSG_ID_HEARTBEAT] == ("unsigned", 255, 190)
    px4 = m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 0, 0, 0, 3)
    transport.incoming.append(px4.pack(sender(OTHER, 1, 1)))
    with pytest.raises(Refused, match="heartbeat is signed with another key"):
        session.connect()
    assert session.heartbeat is None


# --- the SITL's policy, in lockstep ----------------------------------------------------------------------------

class Pilot:
    """The signed companion of an in-process SITL: a setpoint per tick, `extra(step)` frames before it."""

    def __init__(self, steps: int, extra=lambda pilot, step: (), pitch=0.0):
        self.steps = steps
        self.extra = extra
        self.pitch = pitch
        self.mav = sender(KEY, 1, 191)
        self.step = 0
        self.received = []
        self.frames = []  # every legit frame sent

    def pack(self, msg) -> bytes:
        frame = msg.pack(self.mav)
        self.frames.append(frame)
        return frame

    def __call__(self, msgs):
        self.received.extend(msgs)
        if not any(x.get_type() == "SYSTEM_TIME" for x in msgs) and self.step:
            return []
        if self.step >= self.steps:
            return None
        out = list(self.extra(self, self.step))
        if self.step == 1:
            out.append(self.pack(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_DO_SET_MODE, 0, 1, PX4_OFFBOARD,
                                                                0, 0, 0, 0, 0)))
        self.step += 1
        out.append(self.pack(actuator(self.pitch if self.step > 50 else 0.0)))
        return out

    def of(self, mtype: str) -> list:
        return [x for x in self.received if x.get_type() == mtype]

    def texts(self) -> list:
        return [x.text for x in self.of("STATUSTEXT")]


def actuator(pitch: float, throttle: float = HOVER):
    return m.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0.0, pitch, 0.0, throttle, 0, 0, 0, 0])


def serve(tmp_path, monkeypatch, pilot, sitl: str = AIRBORNE, key: bytes | None = KEY, links: int = 1,
          tlog=None, others=None, check=True):
    """A lockstep SITL in this process (with `key`) on `links` memory links, returned when `pilot` (which answers
    on the first) has stopped it; with `check` every frame it wrote must have passed the key's check (a frame
    it did not sign, or signed with another key, or with a timestamp that did not move forward would fail).
    `others` gets the other links' transports before it starts."""
    from sitl import config, server as server_module

    cfg = config.load(write_config(tmp_path / f"s{len(list(tmp_path.iterdir()))}.toml", sitl=sitl))
    reader = m.MAVLink(None)
    reader.robust_parsing = True
    if key is not None and check:
        reader.signing.secret_key = key
    new, bad = [], []

    def on_write(data: bytes) -> None:
        msgs = reader.parse_buffer(data) or []
        bad.extend(x for x in msgs if x.get_type() == "BAD_DATA")
        new.extend(msgs)

    made = [memory_link(cfg.settings.sysid, cfg.settings.compid, on_write if i == 0 else (lambda d: None))
            for i in range(links)]
    if tlog is not None:
        made[0][0].tlog = TlogWriter(tlog)
    queue = list(made)
    if others is not None:
        others.extend(t for _, t in made[1:])
    monkeypatch.setattr(server_module, "open_link", lambda *a, **kw: queue.pop(0)[0])

    def script(t, fds) -> None:
        out = pilot(list(new))
        new.clear()
        if out is None:
            server.stop()
        else:
            made[0][1].incoming.extend(out)

    wall = FakeWallClock(None, script, until=3600.0)
    server = server_module.Server(cfg, ["udpin:127.0.0.1:0"] * links, clock="lockstep", rate_hz=250.0,
                                  monotonic=wall, signing_key=key)
    wall.server = server
    server.waiter = wall
    server.serve()
    assert bad == []
    return server


def forgeries(pilot, step):
    """What an attacker on the link sends before every legit setpoint: unsigned, wrongly signed, replayed."""
    wrong = sender(OTHER, 1, 191, timestamp=pilot.mav.signing.timestamp + 1)
    unsigned = sender(None, 1, 191)
    bad = [actuator(1.0, 0.0), m.MAVLink_command_long_message(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196,
                                                               0, 0, 0, 0, 0),
           m.MAVLink_set_mode_message(1, 1, 4), m.MAVLink_param_set_message(1, 1, b"MPC_XY_P", 0.0, 9),
           m.MAVLink_rc_channels_override_message(1, 1, *([1000] * 8)),
           m.MAVLink_command_int_message(1, 1, 0, m.MAV_CMD_DO_SET_MODE, 0, 0, 1, 4, 0, 0, 0, 0, 0)]
    msg = bad[step % len(bad)]
    out = [msg.pack(unsigned), msg.pack(wrong)]
    if pilot.frames:
        out += [pilot.frames[-1], pilot.frames[step // 2]]  # the latest legit frame again, and an older one
    return out


def test_a_signed_flight_refuses_every_forgery_and_flies_as_without_them(tmp_path, monkeypatch):
    clean = Pilot(300, pitch=0.02)
    s0 = serve(tmp_path, monkeypatch, clean)
    attacked = Pilot(300, extra=forgeries, pitch=0.02)
    s1 = serve(tmp_path, monkeypatch, attacked)
    assert s0.ap.vehicle.mode.name == s1.ap.vehicle.mode.name == "OFFBOARD" and s1.ap.vehicle.armed
    # Every legit setpoint ticked the clock once, no forged one did; the flight is the one without attacker.
    assert s1.ap.steps == s0.ap.steps == 300
    assert (s1.ap.vehicle.state == s0.ap.vehicle.state).all()
    assert abs(s0.ap.vehicle.state[4]) > 1e-3  # it flew the legit pitch, not a hover
    sent = 2 * 300 + 2 * 299
    refused = s1.ap.signing.signing.refused
    assert refused == {"unsigned": 300, "bad_signature": 300, "replay": 598} and sum(refused.values()) == sent
    st = s1.status()
    assert st["signing"]["refused"] == refused and s1.ap.sessions[0].link.stats.crc_errors == sent
    assert st["vehicle"]["setpoints_rejected"] == s0.status()["vehicle"]["setpoints_rejected"]
    # Reported, at most once a second of the wall clock.
    texts = [t for t in attacked.texts() if t.startswith("signing: refused")]
    assert texts and len(texts) <= 2 + s1.monotonic() - s1.monotonic.boot
    # Never in words a companion reads as its own setpoints refused: the forgeries are not its stream.
    assert not any(w in t.lower() for t in texts for w in SETPOINT_WORDS)
    assert not any(t.startswith("signing") for t in clean.texts())


def test_unsigned_and_wrongly_signed_commands_change_nothing(tmp_path, monkeypatch):
    def extra(pilot, step):
        if step == 3:
            cmd = m.MAVLink_command_long_message(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
            pset = m.MAVLink_param_set_message(1, 1, b"SIM_HOVER_THR", 0.9, m.MAV_PARAM_TYPE_REAL32)
            return [cmd.pack(sender(None, 1, 191)), cmd.pack(sender(OTHER, 1, 191)),
                    pset.pack(sender(None, 1, 191)), pset.pack(sender(OTHER, 1, 191))]
        return ()

    pilot = Pilot(20, extra=extra)
    s = serve(tmp_path, monkeypatch, pilot)
    assert s.ap.vehicle.armed and not pilot.of("PARAM_VALUE")
    acks = pilot.of("COMMAND_ACK")
    assert [a.command for a in acks] == [m.MAV_CMD_DO_SET_MODE]  # only the legit command was answered
    assert s.ap.signing.signing.refused == {"unsigned": 2, "bad_signature": 2, "replay": 0}


def test_allow_unsigned_read_lets_a_ground_station_read_but_not_command(tmp_path, monkeypatch):
    gcs = sender(None, 255, 190)

    def extra(pilot, step):
        if step != 3:
            return ()
        return [m.MAVLink_param_request_read_message(1, 1, b"SIM_CNT_TARGET", -1).pack(gcs),
                m.MAVLink_command_long_message(1, 1, m.MAV_CMD_REQUEST_MESSAGE, 0,
                                               m.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0).pack(gcs),
                m.MAVLink_command_long_message(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196,
                                               0, 0, 0, 0, 0).pack(gcs),
                m.MAVLink_param_set_message(1, 1, b"SIM_HOVER_THR", 0.9, 9).pack(gcs),
                actuator(1.0, 0.0).pack(gcs)]

    for allow in (True, False):
        pilot = Pilot(20, extra=extra)
        s = serve(tmp_path, monkeypatch, pilot, sitl=AIRBORNE + f"[sitl.signing]\nallow_unsigned_read = "
                                                                   f"{str(allow).lower()}\n")
        read = [p.param_id for p in pilot.of("PARAM_VALUE")]
        versions = pilot.of("AUTOPILOT_VERSION")
        assert s.ap.vehicle.armed and s.ap.steps == 20
        assert [a.command for a in pilot.of("COMMAND_ACK")] == [m.MAV_CMD_DO_SET_MODE] + \
            ([m.MAV_CMD_REQUEST_MESSAGE] if allow else [])
        if allow:
            assert read == ["SIM_CNT_TARGET"] and len(versions) == 1
            assert s.ap.signing.signing.refused["unsigned"] == 3  # the disarm, the parameter write, the setpoint
        else:
            assert read == [] and versions == []
            assert s.ap.signing.signing.refused["unsigned"] == 5


def test_setup_signing_needs_the_current_key_and_replaces_it_on_every_link(tmp_path, monkeypatch):
    new_key = bytes(range(50, 82))
    setup = m.MAVLink_setup_signing_message(1, 1, list(new_key), signing_timestamp(1.9e9))

    def extra(pilot, step):
        if step == 2:
            return [setup.pack(sender(None, 255, 190)), setup.pack(sender(OTHER, 255, 190))]
        if step == 4:
            return [pilot.pack(setup)]  # signed with the current key, disarmed (the test starts landed)
        if step == 5:
            pilot.mav.signing.secret_key = new_key
        return ()

    landed = AIRBORNE.replace('"airborne"', '"landed"')
    pilot = Pilot(12, extra=extra)
    tlog = tmp_path / "sitl.tlog"
    s = serve(tmp_path, monkeypatch, pilot, sitl=landed, key=KEY, tlog=tlog, check=False)
    st = s.status()["signing"]
    assert st["setup_signing"] == {"accepted": 1, "refused": 0}
    assert st["refused"]["unsigned"] == 1 and st["refused"]["bad_signature"] == 1
    assert s.ap.steps == 12  # the steps after the change came signed with the new key: all accepted
    assert "signing: key replaced (SETUP_SIGNING)" in pilot.texts()
    changed = next(i for i, x in enumerate(pilot.received) if x.get_type() == "STATUSTEXT" and "replaced" in x.text)
    for i, x in enumerate(pilot.received):  # signed with the old key up to the change, the new key from it on
        frame = bytes(x.get_msgbuf())
        k = KEY if i < changed else new_key
        assert hashlib.sha256(k + frame[:-6]).digest()[:6] == frame[-6:], (i, x.get_type())
    data = tlog.read_bytes()
    assert new_key not in data and KEY not in data and len(data) > 1000
    # Armed, it is refused (as PX4 does) even signed with the current key.
    armed = Pilot(6, extra=lambda p, step: [p.pack(setup)] if step == 3 else ())
    s = serve(tmp_path, monkeypatch, armed)
    assert s.status()["signing"]["setup_signing"] == {"accepted": 0, "refused": 1}
    assert "signing: SETUP_SIGNING refused (armed)" in armed.texts()


def test_without_a_key_setup_signing_is_refused_and_nothing_is_signed(tmp_path, monkeypatch):
    setup = m.MAVLink_setup_signing_message(1, 1, list(OTHER), signing_timestamp(1.9e9))
    pilot = Pilot(6, extra=lambda p, step: [setup.pack(sender(None))] if step == 2 else ())
    pilot.mav = sender(None, 1, 191)
    s = serve(tmp_path, monkeypatch, pilot, key=None)
    assert s.ap.signing is None and "signing" not in s.status()
    assert any("SETUP_SIGNING refused (no key" in t for t in pilot.texts())
    assert not any(x._header.incompat_flags & m.MAVLINK_IFLAG_SIGNED for x in pilot.received)


def test_a_replay_on_another_link_of_the_sitl_is_refused(tmp_path, monkeypatch):
    others = []

    def extra(p, step):
        if step == 5:
            others[0].incoming.extend(p.frames[-3:])  # the attacker on link 1 replays what it saw on link 0
        return ()

    s = serve(tmp_path, monkeypatch, Pilot(10, extra=extra), links=2, others=others)
    assert s.ap.signing.signing.refused["replay"] == 3 and s.ap.sessions[1].link.stats.rx_messages == 0


def test_lockstep_stays_deterministic_with_signing(tmp_path, monkeypatch):
    runs = []
    for key in (None, KEY, KEY):
        pilot = Pilot(200, pitch=0.03)
        if key is None:
            pilot.mav = sender(None, 1, 191)
        s = serve(tmp_path, monkeypatch, pilot, key=key)
        # The state set as sent (SYSTEM_TIME's Unix time is the wall clock's: its boot time only).
        state = [(x.get_type(), x.time_boot_ms if x.get_type() == "SYSTEM_TIME" else tuple(x.to_dict().items()))
                 for x in pilot.received
                 if x.get_type() in ("LOCAL_POSITION_NED", "ATTITUDE", "DEBUG_VECT", "SYSTEM_TIME")]
        runs.append((s.ap.vehicle.state.tolist(), state))
    assert runs[0] == runs[1] == runs[2]


# --- the companion and the SITL as processes -------------------------------------------------------------------

def _bench():
    spec = importlib.util.spec_from_file_location("signing_bench", ROOT / "benchmarks" / "signing.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_companion_refuses_an_autopilot_that_does_not_sign(tmp_path):
    from slungload.io.dialect import mavutil
    from slungload.io.ports import free_udp_port

    def read_frames(path):
        log = mavutil.mavlink_connection(str(path))
        frames = []
        while (msg := log.recv_msg()) is not None:
            frames.append(msg)
        log.close()
        return frames

    key_file = private(tmp_path / "k", KEY.hex())
    for sitl_key, words in ((None, "is unsigned"), (OTHER, "is signed with another key")):
        port = free_udp_port()
        log = tmp_path / f"sitl-{words.split()[-1]}"
        extra = ["--signing-key", str(private(tmp_path / "other", OTHER.hex()))] if sitl_key else []
        with sitl(ROOT / "configs" / "improved.toml", f"udpin:127.0.0.1:{port}", extra=extra, log_dir=log) as proc:
            r = companion("run", "--connect", f"udpout:127.0.0.1:{port}", "--config", "improved", "--lockstep",
                          "--duration", "1", "--log", str(tmp_path / "run"), "--signing-key", str(key_file),
                          timeout=120)
            proc.terminate()
            proc.wait(10)
        assert r.returncode == 4, r.stderr
        assert f"the autopilot's heartbeat {words}" in r.stdout and "nothing was commanded" in r.stdout
        status = json.loads((log / "status.json").read_text())
        assert status["steps"] == 0 and status["mode"] != "OFFBOARD"  # not one setpoint, no mode change
        # The SITL heard nothing but the companion's heartbeats and its requests for a heartbeat (and, if it
        # signs, refused them all).
        got = [f for f in read_frames(log / "link0.tlog") if f.get_srcSystem() == 1 and f.get_srcComponent() == 191]
        assert all(f.get_type() == "HEARTBEAT" or (f.get_type() == "COMMAND_LONG" and
                                                   f.command == m.MAV_CMD_REQUEST_MESSAGE) for f in got)
        if sitl_key:
            assert got == [] and status["signing"]["refused"]["bad_signature"] > 0


def test_a_signed_lockstep_flight_under_attack_completes_and_no_output_holds_the_key(tmp_path):
    bench = _bench()
    config = str(ROOT / "configs" / "improved.toml")
    plain = bench.flight(config, tmp_path / "plain", 2.0)
    a = bench.attacked(config, tmp_path, 2.0, forged=500, seed=1)
    assert a["summary"]["outcome"]["name"] == "COMPLETED"
    assert a["sent"] == 500 and a["refused_total"] == 500 and a["refused"] == {**dict.fromkeys(a["refused"], 0),
                                                                              **a["expected"]}
    assert a["legit_accepted"] == a["legit_frames"] > 2000
    assert a["e_F"] == plain["summary"]["e_F_rms_before_m"]
    key = keyfile.read_key_file(a["key_file"])
    needles = (key, key.hex().encode(), key.hex().upper().encode())
    outputs = [p for p in tmp_path.rglob("*") if p.is_file() and p != a["key_file"]]
    assert len(outputs) >= 6 and any(p.suffix == ".tlog" for p in outputs)
    for p in outputs:
        data = p.read_bytes()
        assert not any(n in data for n in needles), p
    for text in (a["stdout"], a["stderr"]):
        assert key.hex() not in text.lower()
