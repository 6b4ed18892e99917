"""Link realism of the SITL: the delay line, link delay and jitter per direction in lockstep (autopilot time),
TIMESYNC through the delays, stream phases, and the stream maxima of PX4 and ArduPilot.

The protocol tests run a lockstep `Server` in this process on an in-memory datagram link and a fake wall
clock (`sitl.harness.memory_link`, `FakeWallClock`); the test is the companion: at each of the SITL's waits
it reads every datagram the SITL wrote and answers, one setpoint per step, so a run is deterministic.
"""

import pytest

from sitl.autopilot import STATUSTEXT_CHUNK
from sitl.harness import FakeWallClock, memory_link, write_config
from sitl.linkdelay import DelayLine
from slungload.io.dialect import mavlink as m
from slungload.io.link import Link
from slungload.params import TABLE_I

HOVER_THROTTLE = TABLE_I.hover_thrust / 20.0  # the paper scenario's u1_max
NO_STREAMS = ("[sitl.streams]\nsys_status = 0.0\nsystem_time = 0.0\nlocal_position_ned = 0.0\nattitude = 0.0\n"
              "attitude_quaternion = 0.0\nhighres_imu = 0.0\npayload = 0.0\n")


# --- the delay line -------------------------------------------------------------------------------------------

def test_delay_line_without_jitter_is_a_fixed_delay_due_inclusive():
    line = DelayLine(0.005, 0.0, "0")
    assert line.push(1000, "a") == 6000 and line.push(1000, "b") == 6000 and line.push(3000, "c") == 8000
    assert line.pop_due(5999) == []
    assert line.pop_due(6000) == ["a", "b"]
    assert len(line) == 1 and line.pop_all() == ["c"] and len(line) == 0


def _jittered(seed: str, n: int = 2000):
    line = DelayLine(0.005, 0.003, seed)
    return [line.push(2500 * i, i) - 2500 * i for i in range(n)], line


def test_jitter_stays_in_bounds_keeps_the_order_and_is_the_same_for_the_same_seed():
    lags, line = _jittered("7")
    dues = [2500 * i + lag for i, lag in enumerate(lags)]
    assert all(5000 <= lag <= 8000 for lag in lags)
    assert all(a <= b for a, b in zip(dues, dues[1:]))  # never before the message pushed before it
    assert max(lags) - min(lags) > 2900  # the jitter spreads over its range
    assert line.pop_due(dues[-1]) == list(range(len(lags)))  # out in the order they went in
    assert _jittered("7")[0] == lags
    assert _jittered("8")[0] != lags


def test_jitter_never_reorders_messages_sent_together():
    line = DelayLine(0.0, 0.01, "1")
    dues = [line.push(0, i) for i in range(50)]
    assert dues == sorted(dues) and dues[-1] <= 10000
    assert line.pop_all() == list(range(50))


# --- an in-process lockstep SITL ------------------------------------------------------------------------------

def lockstep(tmp_path, monkeypatch, sitl: str, rate: float, respond, base: str = "paper", clock: str = "lockstep",
             stamps: list | None = None):
    """A lockstep (or `clock`) `Server` in this process: `respond(datagrams)` runs at each of its waits with the
    datagrams (each a list of messages) it wrote since the last call and returns the messages to send (each in
    its own datagram), or None to stop it.  Returns (server, every datagram written); `stamps` gets the
    autopilot time [us] of each write."""
    from sitl import config, server as server_module

    cfg = config.load(write_config(tmp_path / f"ls{len(list(tmp_path.iterdir()))}.toml", base=base, sitl=sitl))
    parser = m.MAVLink(None)
    parser.robust_parsing = True
    written, new = [], []

    def on_write(data: bytes) -> None:
        msgs = parser.parse_buffer(data) or []
        assert all(x.get_type() != "BAD_DATA" for x in msgs)
        written.append(msgs)
        new.append(msgs)
        if stamps is not None:
            stamps.append(server.ap.t_us)

    link, transport = memory_link(cfg.settings.sysid, cfg.settings.compid, on_write)
    monkeypatch.setattr(server_module, "open_link", lambda *a, **kw: link)
    sender = m.MAVLink(None, 255, 190)

    def script(t, fds) -> None:
        out = respond(list(new))
        new.clear()
        if out is None:
            server.stop()
        else:
            transport.incoming.extend(msg.pack(sender) for msg in out)

    wall = FakeWallClock(None, script, until=3600.0)  # fake seconds: a run that stops ticking still ends
    server = server_module.Server(cfg, ["udpin:127.0.0.1:0"], clock=clock, rate_hz=rate, monotonic=wall)
    wall.server = server
    server.waiter = wall
    server.serve()
    return server, written


def tick_of(datagram):
    """The autopilot time [ms] of the lockstep tick that ends a step's datagram, None for another datagram."""
    last = datagram[-1] if datagram else None
    return last.time_boot_ms if last is not None and last.get_type() == "SYSTEM_TIME" else None


def actuator(pitch: float, throttle: float = HOVER_THROTTLE):
    return m.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0.0, pitch, 0.0, throttle, 0, 0, 0, 0])


def command(cmd: int, *params: float):
    p = list(params) + [0.0] * (7 - len(params))
    return m.MAVLink_command_long_message(1, 1, cmd, 0, *p)


class Companion:
    """One setpoint per step; `extra(t_ms)` adds messages sent before it at the autopilot time of the last tick
    seen; stops after the tick at `until_ms`.  Keeps every received message with the tick it came with."""

    def __init__(self, until_ms: int, pitch=lambda t_ms: 0.0, extra=lambda t_ms: ()):
        self.until_ms = until_ms
        self.pitch = pitch
        self.extra = extra
        self.t_ms = 0  # the autopilot time of the last tick seen
        self.received = []  # (message, autopilot time [ms] of the tick it arrived with; None between steps)

    def __call__(self, datagrams):
        for d in datagrams:
            tick = tick_of(d)
            self.received.extend((x, tick) for x in d)
            if tick is not None:
                self.t_ms = tick
        if self.t_ms >= self.until_ms:
            return None
        return [*self.extra(self.t_ms), actuator(self.pitch(self.t_ms))]

    def of(self, mtype: str):
        return [(x, tick) for x, tick in self.received if x.get_type() == mtype]

    def texts(self) -> list:
        """(severity, text) of every STATUSTEXT, its chunks (MAVLink 2 `id`, `chunk_seq`) joined."""
        out, parts = [], {}
        for x, _ in self.of("STATUSTEXT"):
            if not x.id:
                out.append((x.severity, x.text))
                continue
            parts.setdefault(x.id, (x.severity, []))[1].append(x.text)
            if len(x.text) < STATUSTEXT_CHUNK:
                out.append((x.severity, "".join(parts.pop(x.id)[1])))
        return out


def link_section(up=0.0, up_jitter=0.0, down=0.0, down_jitter=0.0, seed=0) -> str:
    return (f"[sitl.link]\nup_delay_s = {up}\nup_jitter_s = {up_jitter}\ndown_delay_s = {down}\n"
            f"down_jitter_s = {down_jitter}\nseed = {seed}\n")


def airborne_px4(rate: float, streams: str) -> str:
    return (f'[sitl]\npersonality = "px4"\nstart = "airborne"\nlockstep_rate_hz = {rate}\n'
            f'estimator_warmup_s = 0.1\nstreams_at_boot = true\n{streams}')


def tick_steps(written) -> list:
    """The tick times [ms] of every step, checking that each step's datagram ends with exactly one tick."""
    ticks = []
    for d in written:
        t = tick_of(d)
        if t is not None:
            assert sum(x.get_type() == "SYSTEM_TIME" for x in d) == 1
            ticks.append(t)
    return ticks


# --- delay per direction --------------------------------------------------------------------------------------

ATT_EVERY_STEP = NO_STREAMS.replace("attitude = 0.0", "attitude = 500.0")
ENGAGE_MS, STEP_MS, END_MS = 1200, 1600, 1700


def fly_pitch_step(tmp_path, monkeypatch, link: str, step: float):
    """Airborne PX4 at 500 Hz: hover setpoints, OFFBOARD at 1.2 s, a pitch step of `step` sent at 1.6 s.
    Returns {ATTITUDE time [ms]: (pitchspeed, tick it arrived with [ms])} and the tick times of every step."""
    def extra(t_ms):
        return (command(m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6),) if t_ms == ENGAGE_MS else ()

    comp = Companion(END_MS, pitch=lambda t_ms: step if t_ms >= STEP_MS else 0.0, extra=extra)
    _, written = lockstep(tmp_path, monkeypatch, airborne_px4(500.0, ATT_EVERY_STEP + link), 500.0, comp)
    att = {a.time_boot_ms: (a.pitchspeed, tick) for a, tick in comp.of("ATTITUDE")}
    return att, tick_steps(written)


@pytest.mark.parametrize("up,down,effect_ms,arrival_ms", [
    (0.0, 0.0, 2, 0),
    (0.004, 0.0, 6, 0),
    (0.005, 0.0, 8, 0),  # due 5 ms after: applied at the step at 6 ms (tick resolution, 2 ms)
    (0.0, 0.006, 2, 6),
    (0.004, 0.006, 6, 6),
])
def test_a_setpoint_acts_up_delay_later_and_its_effect_arrives_down_delay_after_its_timestamp(
        tmp_path, monkeypatch, up, down, effect_ms, arrival_ms):
    link = link_section(up=up, down=down)
    base, ticks = fly_pitch_step(tmp_path, monkeypatch, link, 0.0)
    stepped, _ = fly_pitch_step(tmp_path, monkeypatch, link, 0.1)
    # The clock: one step per setpoint received, every step ending with its tick, 2 ms apart, never delayed.
    assert ticks == list(range(2, ticks[-1] + 1, 2)) and ticks[-1] >= END_MS
    differ = sorted(t for t in base if t in stepped and base[t][0] != stepped[t][0])
    # Sent at STEP_MS, applied at the first step boundary at or after STEP_MS + up: seen in the state one step on.
    assert differ and differ[0] == STEP_MS + effect_ms
    # Every state sample arrives with the tick down_delay after its own timestamp.
    assert {tick - t for t, (_, tick) in stepped.items()} == {arrival_ms}


def test_downlink_jitter_keeps_the_order_within_its_bounds_and_repeats_for_its_seed(tmp_path, monkeypatch):
    def lags(seed):
        comp = Companion(400)
        _, written = lockstep(tmp_path, monkeypatch,
                              airborne_px4(500.0, ATT_EVERY_STEP + link_section(down=0.006, down_jitter=0.004,
                                                                                seed=seed)), 500.0, comp)
        ticks = tick_steps(written)
        assert ticks == list(range(2, ticks[-1] + 1, 2))  # the tick is never held: the clock stays regular
        att = comp.of("ATTITUDE")
        times = [a.time_boot_ms for a, _ in att]
        assert times == sorted(times) and len(set(times)) == len(times)  # in order, none lost or doubled
        return [tick - a.time_boot_ms for a, tick in att if tick is not None and a.time_boot_ms > 0]

    a = lags(3)
    assert set(a) <= {6, 8, 10} and len(set(a)) > 1  # due within [6, 10] ms, sent at the first step at or after
    assert lags(3) == a
    assert lags(4) != a


def test_timesync_round_trip_in_autopilot_time_is_up_plus_down(tmp_path, monkeypatch):
    ts1 = 123456789

    def extra(t_ms):
        return (m.MAVLink_timesync_message(0, ts1),) if t_ms == 100 else ()

    comp = Companion(200, extra=extra)
    lockstep(tmp_path, monkeypatch, airborne_px4(500.0, NO_STREAMS + link_section(up=0.004, down=0.006)), 500.0,
             comp)
    (reply, tick), = [(x, t) for x, t in comp.of("TIMESYNC") if x.ts1 == ts1]
    assert reply.tc1 == (100 + 4) * 1_000_000  # answered when it arrived, up_delay after it was sent [ns]
    assert tick - 100 == 4 + 6  # the round trip the companion measures: up + down


def test_real_time_delays_are_the_same_in_autopilot_time(tmp_path, monkeypatch):
    """The same delay lines in real time: a TIMESYNC answered up_delay after it arrived, written down_delay
    later; every state sample written down_delay after its timestamp."""
    stamps, arrived = [], []

    def respond(datagrams):
        t = server_time()
        if t >= 300_000:
            return None
        if not arrived and t >= 100_000:
            arrived.append(t)  # read at the SITL's next loop pass, at this autopilot time
            return [m.MAVLink_timesync_message(0, 42)]
        return []

    def server_time():
        return stamps[-1] if stamps else 0

    _, written = lockstep(tmp_path, monkeypatch,
                          airborne_px4(500.0, ATT_EVERY_STEP + link_section(up=0.004, down=0.006)), 500.0, respond,
                          clock="realtime", stamps=stamps)
    sent = [(at, x) for at, d in zip(stamps, written) for x in d]
    (at, reply), = [(at, x) for at, x in sent if x.get_type() == "TIMESYNC"]
    assert reply.tc1 == (arrived[0] + 4000) * 1000 and at == arrived[0] + 4000 + 6000
    lags = {at - 1000 * x.time_boot_ms for at, x in sent if x.get_type() == "ATTITUDE"}
    assert lags == {6000}


def test_the_keepalive_delivers_what_the_delays_hold_while_no_setpoint_comes(tmp_path, monkeypatch):
    """Autopilot time stands still without setpoints: a request held by the delays is answered at the keep-alive
    (a wall-clock second), not never."""
    sent = []

    def respond(datagrams):
        for d in datagrams:
            for x in d:
                if x.get_type() == "PARAM_VALUE":
                    sent.append((x, d))
        if sent:
            return None
        if not hasattr(respond, "asked"):
            respond.asked = True
            return [m.MAVLink_param_request_read_message(1, 1, b"COM_OF_LOSS_T", -1)]
        return []

    server, _ = lockstep(tmp_path, monkeypatch, airborne_px4(500.0, NO_STREAMS + link_section(up=0.1, down=0.1)),
                         500.0, respond)
    (value, datagram), = sent
    assert value.param_value == pytest.approx(1.0)
    assert server.ap.steps == 0 and tick_of(datagram) == 0  # with the keep-alive's state set and tick


def test_no_delay_configured_means_nothing_held(tmp_path, monkeypatch):
    server, _ = lockstep(tmp_path, monkeypatch, airborne_px4(500.0, NO_STREAMS + link_section()), 500.0,
                         Companion(20))
    sess, = server.ap.sessions
    assert sess.up is None and sess.held is None and isinstance(sess.link, Link)


# --- stream phases --------------------------------------------------------------------------------------------

PHASED = (NO_STREAMS.replace("local_position_ned = 0.0", "local_position_ned = 50.0")
          .replace("\nattitude = 0.0", "\nattitude = 250.0")
          + "[sitl.stream_phase]\nlocal_position_ned = 0.002\nattitude = 0.0\n")


def test_streams_at_boot_keep_their_rates_and_phases(tmp_path, monkeypatch):
    comp = Companion(1000)
    lockstep(tmp_path, monkeypatch, airborne_px4(1000.0, PHASED), 1000.0, comp)
    pos = [x.time_boot_ms for x, _ in comp.of("LOCAL_POSITION_NED")]
    att = [x.time_boot_ms for x, _ in comp.of("ATTITUDE")]
    assert pos == list(range(2, 1001, 20))  # 50 Hz from its phase, 2 ms
    assert att == [1] + list(range(4, 1001, 4))  # 250 Hz (due at 0: the first step, then on its grid)
    assert not set(pos) & set(att)  # never on the same step


def test_requested_streams_keep_their_phases(tmp_path, monkeypatch):
    def extra(t_ms):
        if t_ms != 100:
            return ()
        return (command(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20000),
                command(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ATTITUDE, 4000))

    comp = Companion(600, extra=extra)
    lockstep(tmp_path, monkeypatch, airborne_px4(1000.0, PHASED).replace("streams_at_boot = true",
                                                                          "streams_at_boot = false"), 1000.0, comp)
    pos = [x.time_boot_ms for x, _ in comp.of("LOCAL_POSITION_NED")]
    att = [x.time_boot_ms for x, _ in comp.of("ATTITUDE")]
    # Sent once when requested (at 100 ms), then one interval plus the phase on.
    assert pos == [100] + list(range(122, 601, 20))
    assert att == [100] + list(range(104, 601, 4))


# --- stream maxima --------------------------------------------------------------------------------------------

def ardupilot(loop_rate: float) -> str:
    return (f'[sitl]\npersonality = "ardupilot"\nstart = "landed"\nlockstep_rate_hz = 1000.0\n'
            f'loop_rate_hz = {loop_rate}\n{NO_STREAMS}')


def ask_once(requests):
    """A companion that sends `requests` at the first tick, then one setpoint per step until 100 ms."""
    return Companion(100, extra=lambda t_ms: requests if t_ms == 1 else ())


def interval_reports(comp) -> list:
    return [x.interval_us for x, _ in comp.of("MESSAGE_INTERVAL")]


def test_ardupilot_refuses_set_message_interval_above_its_loop_rate_as_arducopter_does(tmp_path, monkeypatch):
    att = m.MAVLINK_MSG_ID_ATTITUDE
    comp = ask_once((command(m.MAV_CMD_SET_MESSAGE_INTERVAL, att, 3000),  # 333 Hz > 0.8 x 400 Hz
                     command(m.MAV_CMD_SET_MESSAGE_INTERVAL, att, 4000),  # 250 Hz: the most it streams
                     command(m.MAV_CMD_GET_MESSAGE_INTERVAL, att),
                     m.MAVLink_param_request_read_message(1, 1, b"SCHED_LOOP_RATE", -1)))
    lockstep(tmp_path, monkeypatch, ardupilot(400.0), 1000.0, comp)
    acks = [x.result for x, _ in comp.of("COMMAND_ACK") if x.command == m.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert acks == [m.MAV_RESULT_DENIED, m.MAV_RESULT_ACCEPTED]
    assert [t for t in comp.texts() if "fast" in t[1]] == [
        (m.MAV_SEVERITY_INFO, "Requested rate for message ID 30 too fast. Increase SCHED_LOOP_RATE")]
    assert interval_reports(comp) == [4000]
    (loop, _), = comp.of("PARAM_VALUE")
    assert loop.param_value == 400.0 and loop.param_type == m.MAV_PARAM_TYPE_INT16
    times = [x.time_boot_ms for x, _ in comp.of("ATTITUDE")]
    assert times == [1] + list(range(5, 101, 4))


def test_ardupilot_caps_request_data_stream_at_its_loop_rate(tmp_path, monkeypatch):
    comp = ask_once((m.MAVLink_request_data_stream_message(1, 1, m.MAV_DATA_STREAM_EXTRA1, 500, 1),
                     command(m.MAV_CMD_GET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ATTITUDE)))
    lockstep(tmp_path, monkeypatch, ardupilot(400.0), 1000.0, comp)
    assert interval_reports(comp) == [3000]  # 2 ms asked: raised to loop period / 0.8 = 3.125 -> 3 ms, no refusal
    assert not [t for t in comp.texts() if "fast" in t[1]]
    times = [x.time_boot_ms for x, _ in comp.of("ATTITUDE")]
    assert times == [1] + list(range(4, 101, 3))


def test_ardupilot_without_a_loop_rate_streams_as_asked(tmp_path, monkeypatch):
    comp = ask_once((command(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ATTITUDE, 1000),))
    lockstep(tmp_path, monkeypatch, ardupilot(0.0), 1000.0, comp)
    assert [x.result for x, _ in comp.of("COMMAND_ACK")] == [m.MAV_RESULT_ACCEPTED]
    assert [x.time_boot_ms for x, _ in comp.of("ATTITUDE")] == [1] + list(range(2, 101))
    assert not comp.of("PARAM_VALUE")


@pytest.mark.parametrize("cap,interval_ms", [(250.0, 4), (0.0, 1)])
def test_px4_accepts_any_rate_but_never_streams_faster_than_its_cap(tmp_path, monkeypatch, cap, interval_ms):
    att = m.MAVLINK_MSG_ID_ATTITUDE
    comp = ask_once((command(m.MAV_CMD_SET_MESSAGE_INTERVAL, att, 1000), command(m.MAV_CMD_GET_MESSAGE_INTERVAL, att)))
    sitl = (f'[sitl]\npersonality = "px4"\nstart = "landed"\nlockstep_rate_hz = 1000.0\nstreams_at_boot = false\n'
            f'max_stream_rate_hz = {cap}\n')
    _, written = lockstep(tmp_path, monkeypatch, sitl, 1000.0, comp)
    assert [x.result for x, _ in comp.of("COMMAND_ACK")] == [m.MAV_RESULT_ACCEPTED, m.MAV_RESULT_ACCEPTED]
    assert interval_reports(comp) == [interval_ms * 1000]
    assert [x.time_boot_ms for x, _ in comp.of("ATTITUDE")] == [1] + list(range(1 + interval_ms, 101, interval_ms))
    ticks = tick_steps(written)
    assert ticks == list(range(1, 101))  # the lockstep clock still ticks every 1 ms
