"""Fault injection in the SITL's links ([sitl.faults], sitl/faults.py): each fault's statistics on the line
itself, the receiver's CRC check on corrupted frames, blackout windows and the baud limit exact in autopilot
time, the same faults for the same seed whatever else enters, then in-process lockstep SITLs (the counters
in status.json, a lost setpoint still ticks the clock) and two lockstep flights of the companion through a
fault mix: they complete and their truth is the same to the bit.
"""

import json
import math

import numpy as np
import pytest

from sitl.faults import FaultLine, Uplink, msg_id
from sitl.linkdelay import DelayLine
from sitl.harness import memory_link
from slungload.errors import ConfigError
from slungload.io.dialect import mavlink as m
from slungload.io.schema import DirectionFaults
from tests.test_real_link import CONFIGS, fly, truth
from tests.test_sitl_linkdelay import ATT_EVERY_STEP, NO_STREAMS, Companion, lockstep

STEP_US = 4000  # 250 Hz
ENCODER = m.MAVLink(None, 1, 1)


def frame(i: int = 0) -> bytes:
    """A packed ATTITUDE, its time field and sequence number from `i`."""
    ENCODER.seq = i & 0xFF
    return m.MAVLink_attitude_message(i, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0).pack(ENCODER)


def received(frames: list) -> tuple:
    """What a datagram link (the companion's) makes of `frames`: (messages, its stats)."""
    link, transport = memory_link(255, 190, lambda data: None)
    transport.incoming.extend(frames)
    return link.poll(max_reads=len(frames) + 1), link.stats


def line(seed: str = "1", **faults) -> FaultLine:
    out = FaultLine(DirectionFaults.model_validate(faults), 0.0, 0.0, seed, STEP_US)
    out.start(0)
    return out


def one_per_step(ln: FaultLine, n: int) -> list[bool]:
    """One frame a step for `n` steps: whether each got through."""
    return [bool(ln.push(k * STEP_US, frame(k))) for k in range(n)]


def runs(lost: list[bool]) -> list[int]:
    """The lengths of the runs of consecutive losses (`lost[i]` True: frame i was lost)."""
    out, n = [], 0
    for x in [*lost, False]:
        if x:
            n += 1
        elif n:
            out.append(n)
            n = 0
    return out


# --- each fault on the line -----------------------------------------------------------------------------------

def test_loss_drops_the_fraction_asked_and_nothing_else():
    n = 20000
    ln = line(loss=0.05)
    through = one_per_step(ln, n)
    lost = n - sum(through)
    assert abs(lost / n - 0.05) < 4 * math.sqrt(0.05 * 0.95 / n)
    assert ln.counters["lost"] == lost and ln.counters["frames"] == n
    assert len(ln) == sum(through)  # what got through is held, due at once (no delay)
    assert ln.pop_due(n * STEP_US) == [frame(k) for k in range(n) if through[k]]


def test_gilbert_elliott_bursts_are_geometric_in_steps_with_the_mean_asked():
    # p_bad_to_good 0.25: a burst lasts 4 steps on average; the channel is bad 0.02 / 0.27 of the time.
    n = 60000
    ln = line(burst={"p_good_to_bad": 0.02, "p_bad_to_good": 0.25, "loss_in_bad": 1.0})
    lost = [not x for x in one_per_step(ln, n)]
    r = runs(lost)
    assert abs(np.mean(r) - 4.0) < 0.3 and len(r) > 500
    assert abs(sum(lost) / n - 0.02 / 0.27) < 0.01
    # Geometric: P(length 1) = p_bad_to_good (two bursts may touch, which shortens the tail only slightly).
    assert abs(np.mean(np.array(r) == 1) - 0.25) < 0.05
    assert ln.counters["burst_lost"] == sum(lost) and ln.counters["lost"] == 0


def test_a_burst_hits_every_frame_of_its_steps():
    # Ten frames a step: a step's frames share the channel's state, whichever of them enter.
    ln = line(burst={"p_good_to_bad": 0.05, "p_bad_to_good": 0.5})
    fates = [[bool(ln.push(k * STEP_US, frame(j))) for j in range(10)] for k in range(5000)]
    assert all(len(set(f)) == 1 for f in fates)
    assert 0 < sum(not f[0] for f in fates) < 5000


def test_duplication_delivers_the_same_frame_twice_in_a_row():
    n = 10000
    ln = line(duplicate=0.1)
    copies = [len(ln.push(k * STEP_US, frame(k))) for k in range(n)]
    assert set(copies) == {1, 2}
    assert abs(copies.count(2) / n - 0.1) < 4 * math.sqrt(0.09 / n)
    out = ln.pop_all()
    assert len(out) == sum(copies) == n + ln.counters["duplicated"]
    expected = [frame(k) for k in range(n) for _ in range(copies[k])]
    assert out == expected


def test_reordering_holds_a_frame_back_so_that_later_frames_pass_it():
    n = 10000
    ln = line(reorder=0.05, reorder_max_s=0.02)
    dues = [ln.push(k * STEP_US, frame(k))[0] for k in range(n)]
    extra = np.array(dues) - np.arange(n) * STEP_US
    held = extra > 0
    assert abs(held.sum() / n - 0.05) < 4 * math.sqrt(0.05 * 0.95 / n) and held.sum() == ln.counters["reordered"]
    assert extra.max() <= 20000 and extra[held].min() >= 1
    assert np.all(np.diff(np.array(dues)[~held]) > 0)  # the others keep their order
    order = [int.from_bytes(f[10:14], "little") for f in ln.pop_all()]  # each frame's time field, as delivered
    assert sorted(order) == list(range(n))
    position = {k: i for i, k in enumerate(order)}
    passed = [k for k in range(n - 1) if held[k] and extra[k] > STEP_US and not held[k + 1]]
    assert passed and all(position[k + 1] < position[k] for k in passed)  # the next frame overtook it
    kept = [k for k in range(n) if not held[k]]
    assert [position[k] for k in kept] == sorted(position[k] for k in kept)


def test_a_corrupted_frame_fails_the_receivers_crc_and_is_counted():
    n = 2000
    ln = line(corrupt=0.2, corrupt_bytes=2)
    for k in range(n):
        ln.push(k * STEP_US, frame(k))
    frames = ln.pop_all()
    bad = [k for k, f in enumerate(frames) if f != frame(k)]
    assert len(bad) == ln.counters["corrupted"] and abs(len(bad) / n - 0.2) < 0.04
    assert all(frames[k][:10] == frame(k)[:10] for k in bad)  # the header is kept: the receiver stays in step
    # The receiver: a datagram link, as the companion's; every corrupted frame dropped, every other decoded.
    got, stats = received(frames)
    assert len(got) == n - len(bad) and all(x.get_type() == "ATTITUDE" for x in got)
    assert stats.crc_errors == len(bad) and stats.bad_frames == 0


def test_the_receiver_counts_lost_frames_as_lost_and_duplicated_or_overtaken_ones_as_late():
    n = 5000
    for faults, lost, late in (({"loss": 0.05}, "lost", None), ({"duplicate": 0.05}, None, "duplicated")):
        ln = line(**faults)
        for k in range(n):
            ln.push(k * STEP_US, frame(k))
        got, stats = received(ln.pop_all())
        assert stats.seq_lost == (ln.counters[lost] if lost else 0), faults
        assert stats.seq_late == (ln.counters[late] if late else 0), faults
    # A frame overtaken is first missed (a gap when the next one arrives), then late: it fills the gap.
    ln = line(reorder=0.05, reorder_max_s=0.012)
    for k in range(n):
        ln.push(k * STEP_US, frame(k))
    got, stats = received(ln.pop_all())
    assert len(got) == n and stats.seq_lost == 0 and 0 < stats.seq_late <= ln.counters["reordered"]
    # Both: exactly the frames lost.
    ln = line(loss=0.05, reorder=0.05, reorder_max_s=0.012, duplicate=0.02)
    for k in range(n):
        ln.push(k * STEP_US, frame(k))
    got, stats = received(ln.pop_all())
    assert stats.seq_lost == ln.counters["lost"] > 0


def test_sequence_accounting_fills_gaps_with_late_frames_and_wraps():
    from slungload.io.link import LinkStats

    st = LinkStats()
    for seq in (250, 251, 253, 252, 252, 255, 0, 1):
        st.count_seq((1, 1), seq)
    assert (st.seq_lost, st.seq_late) == (1, 2)  # 254 never came; 252 came late, then again
    st.count_seq((2, 1), 7)  # another source: its own numbers
    assert (st.seq_lost, st.seq_late) == (1, 2)


def test_the_uplink_parses_its_frames_again_so_its_corrupted_ones_meet_the_crc_check():
    up = Uplink(line(corrupt=0.3))
    sent = [m.MAVLink_attitude_message(k, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0) for k in range(1000)]
    for k, msg in enumerate(sent):
        msg.pack(ENCODER)
        up.push(k * STEP_US, msg)
    got = up.pop_due(1000 * STEP_US)
    assert up.crc_dropped == up.line.counters["corrupted"] > 200
    assert len(got) == 1000 - up.crc_dropped and all(g.get_type() == "ATTITUDE" for g in got)
    assert [g.time_boot_ms for g in got] == sorted(g.time_boot_ms for g in got)
    assert up.report()["crc_dropped"] == up.crc_dropped


def test_the_faults_act_from_the_worlds_start_or_with_from_boot_from_boot():
    f = DirectionFaults(loss=1.0, delay_s=0.005)
    world, boot = FaultLine(f, 0.005, 0.0, "0", STEP_US), FaultLine(f, 0.005, 0.0, "0", STEP_US, from_boot=True)
    assert world.push(0, frame()) == [5000] and boot.push(0, frame()) == []
    assert world.counters["frames"] == 0 and boot.counters["lost"] == 1
    world.start(STEP_US)
    assert world.push(STEP_US, frame()) == [] and world.counters["lost"] == 1


def test_blackout_windows_are_exact_in_autopilot_time_from_the_worlds_start():
    ln = FaultLine(DirectionFaults(blackouts=[[1.0, 1.5], [3.0, 3.000004]]), 0.0, 0.0, "0", STEP_US)
    assert ln.push(1_000_000, frame())  # before the world's start: no window applies
    epoch = 7_777_000
    ln.start(epoch)
    fate = {t: bool(ln.push(epoch + t, frame())) for t in (0, 999_999, 1_000_000, 1_499_999, 1_500_000,
                                                           2_999_999, 3_000_000, 3_000_003, 3_000_004)}
    assert fate == {0: True, 999_999: True, 1_000_000: False, 1_499_999: False, 1_500_000: True,
                    2_999_999: True, 3_000_000: False, 3_000_003: False, 3_000_004: True}
    assert ln.counters["blacked_out"] == 4


def test_a_frame_of_n_bytes_takes_10_n_over_baud_seconds_and_frames_queue_behind_each_other():
    baud = 57600
    ln = FaultLine(DirectionFaults(baud=baud), 0.01, 0.0, "0", STEP_US)
    ln.start(0)
    f = frame()
    n = len(f)
    assert n == 28  # MAVLink 2 drops the trailing zero bytes of the payload
    # One frame alone: its serialization time (10 bits a byte), then the delay.
    assert ln.push(0, f) == [math.ceil(10 * n / baud * 1e6) + 10_000]
    # Five more at once, later: each ends 10 N / baud after the one before, exactly (no rounding piles up).
    t0 = 1_000_000
    dues = [ln.push(t0, f)[0] for _ in range(5)]
    assert dues == [t0 + 10_000 + math.ceil(10 * n * (k + 1) / baud * 1e6) for k in range(5)]
    assert ln.counters["baud_queued"] == 4
    assert ln.baud_wait_max_s == pytest.approx(4 * 10 * n / baud)
    # A transmit buffer of 100 bytes: the third frame queued at once does not fit behind two.
    small = FaultLine(DirectionFaults(baud=baud, buffer_bytes=100), 0.0, 0.0, "0", STEP_US, from_boot=True)
    assert [len(small.push(0, f)) for _ in range(4)] == [1, 1, 1, 0]
    assert small.counters["baud_overflow"] == 1


def test_the_faults_are_drawn_per_entry_time_and_message_so_other_frames_change_none():
    kw = {"loss": 0.1, "duplicate": 0.1, "reorder": 0.1, "corrupt": 0.1}
    hb = m.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3).pack(ENCODER)
    a, b, c = line("5", **kw), line("5", **kw), line("6", **kw)
    for k in range(3000):
        if k % 7 == 0:
            b.push(k * STEP_US, hb)  # what the wall clock sends, in lockstep: here before the stream's frame
        for ln in (a, b, c):
            ln.push(k * STEP_US, frame(k))
    assert msg_id(hb) == m.MAVLINK_MSG_ID_HEARTBEAT
    out_a = a.pop_all()
    out_b = [f for f in b.pop_all() if msg_id(f) != m.MAVLINK_MSG_ID_HEARTBEAT]
    assert out_a == out_b
    assert c.pop_all() != out_a


# --- the config -----------------------------------------------------------------------------------------------

def test_every_key_is_settable_and_bad_values_name_their_key():
    from sitl import config

    cfg = config.load("paper", [("sitl.faults.down.loss", 0.02), ("sitl.faults.up.burst.p_good_to_bad", 0.01),
                                ("sitl.faults.links.1.down.baud", 57600),
                                ("sitl.faults.down.blackouts", [[1.0, 1.5]])])
    f = cfg.settings.faults
    assert f.down.loss == 0.02 and f.up.burst.p_good_to_bad == 0.01 and f.down.blackouts == [[1.0, 1.5]]
    assert f.of(1).down.baud == 57600 and f.of(1).down.loss == 0.0 and f.of(0) is f
    for key, value, text in (("sitl.faults.down.loss", 1.5, "sitl.faults.down.loss: must be <= 1"),
                             ("sitl.faults.up.blackouts", [[2.0, 1.0]], "sitl.faults.up.blackouts: a blackout is"),
                             ("sitl.faults.links.x.up.loss", 0.1, "sitl.faults.links: keys are link indices")):
        with pytest.raises(ConfigError, match=text.replace("[", r"\[")):
            config.load("paper", [(key, value)])


def test_each_link_gets_its_own_lines():
    from sitl import config, faults

    s = config.load("paper", [("sitl.link.up_delay_s", 0.01), ("sitl.faults.down.loss", 0.5),
                              ("sitl.faults.links.1.up.corrupt", 0.2),
                              ("sitl.faults.links.1.down.delay_s", 0.02)]).settings
    (up0, down0), (up1, down1) = faults.lines(0, s, STEP_US), faults.lines(1, s, STEP_US)
    assert type(up0) is DelayLine and up0.delay_us == 10_000  # [sitl.link]: a delay, no faults
    assert isinstance(down0, FaultLine) and down0.faults.loss == 0.5 and down0.delay_us == 0
    assert isinstance(up1, Uplink) and up1.line.faults.corrupt == 0.2 and up1.line.delay_us == 10_000
    assert type(down1) is DelayLine and down1.delay_us == 20_000  # link 1: its own table, no loss
    assert down0.seed != faults.lines(1, config.load("paper", [("sitl.faults.down.loss", 0.5)]).settings,
                                      STEP_US)[1].seed  # each link draws its own faults


def test_the_resolved_scenario_keeps_the_faults_of_each_link():
    # A run directory's scenario.toml is the rendered config: the per-link tables must come back as they were.
    import tomllib

    from slungload.io.config import load, render, validate

    sets = [("sitl.faults.links.1.down.loss", 0.1), ("sitl.faults.up.blackouts", [[1.0, 2.0]])]
    cfg = load("paper", sets).config
    again = validate(tomllib.loads(render(cfg)))
    assert again.sitl.faults == cfg.sitl.faults and again.sitl.faults.of(1).down.loss == 0.1


# --- in-process lockstep SITLs ----------------------------------------------------------------------------------

def test_a_setpoint_lost_on_the_uplink_still_ticks_the_clock_and_the_counters_count_the_faults(tmp_path,
                                                                                                monkeypatch):
    # Every uplink frame lost: the companion's setpoints never act, but every one is a period of autopilot time;
    # the downlink loses 30 % of what it sends, never the tick.
    sitl = ("[sitl.faults]\nfrom_boot = true\n[sitl.faults.up]\nloss = 1.0\n[sitl.faults.down]\nloss = 0.3\n[sitl.streams]\nattitude = 250.0\n")
    comp = Companion(until_ms=400)
    server, written = lockstep(tmp_path, monkeypatch, sitl, 250.0, comp)
    ticks = [x for x, t in comp.of("SYSTEM_TIME") if t is not None]
    assert [x.time_boot_ms for x in ticks[:100]] == [4 * (k + 1) for k in range(100)]  # a tick a period
    sess = server.ap.sessions[0]
    faults = server._faults(sess)  # what status.json holds per link
    up, down = faults["faults_up"], faults["faults_down"]
    assert up["lost"] == up["frames"] >= 100
    assert server.ap.vehicle.counters["setpoints_accepted"] == 0
    att = len(comp.of("ATTITUDE"))
    assert down["frames"] > 100 and abs(down["lost"] / down["frames"] - 0.3) < 0.12
    assert att + down["lost"] >= 100


def test_a_blackout_in_real_time_is_the_same_window_of_autopilot_time(tmp_path, monkeypatch):
    stamps = []

    def respond(datagrams):
        return None if stamps and stamps[-1] >= 400_000 else []

    # Landed: the world runs from the first step (airborne, from OFFBOARD on).
    sitl = ('[sitl]\npersonality = "px4"\nlockstep_rate_hz = 500.0\nstreams_at_boot = true\n' + ATT_EVERY_STEP
            + "[sitl.faults.down]\nblackouts = [[0.1, 0.2]]\n")
    server, written = lockstep(tmp_path, monkeypatch, sitl, 500.0, respond, clock="realtime", stamps=stamps)
    epoch_ms = server.ap.sessions[0].held.line.epoch_us // 1000
    got = {x.time_boot_ms - epoch_ms for d in written for x in d if x.get_type() == "ATTITUDE"}
    assert set(range(2, 380, 2)) - got == set(range(100, 200, 2))  # every sample but those of the window
    assert server.ap.sessions[0].held.line.counters["blacked_out"] >= 50


def test_without_faults_nothing_changes_and_a_bad_link_index_is_refused(tmp_path, monkeypatch):
    from sitl import config, server as server_module

    server, written = lockstep(tmp_path, monkeypatch, NO_STREAMS, 250.0, Companion(until_ms=40))
    sess = server.ap.sessions[0]
    assert server._faults(sess) == {} and sess.up is None and sess.held is None
    cfg = config.load("paper", [("sitl.faults.links.1.down.loss", 0.1)])
    with pytest.raises(ConfigError, match=r"sitl.faults.links.1: no such link: 1 --mavlink given"):
        server_module.Server(cfg, ["udpin:127.0.0.1:0"], rate_hz=250.0)


# --- the companion through faults ------------------------------------------------------------------------------

MIX = ("sitl.faults.down.loss=0.02", "sitl.faults.down.burst.p_good_to_bad=0.002",
       "sitl.faults.down.burst.p_bad_to_good=0.2", "sitl.faults.down.duplicate=0.01",
       "sitl.faults.down.reorder=0.01", "sitl.faults.down.corrupt=0.01", "sitl.faults.up.loss=0.02",
       "sitl.faults.up.corrupt=0.01", "sitl.faults.down.blackouts=[[2.0, 2.2]]")


def flown(run, duration: float) -> list[str]:
    """The rows of truth.csv over the flight's `duration`: after it the companion's mode change, which the
    faults may make it retry on the wall clock, decides how long the SITL keeps stepping."""
    rows = (run / "sitl" / "truth.csv").read_text().splitlines()
    return [r for r in rows[1:] if float(r.split(",", 1)[0]) <= duration]


def test_two_lockstep_flights_through_a_fault_mix_complete_with_the_same_truth(tmp_path):
    for run in ("a", "b"):
        r, s = fly(CONFIGS / "px4.toml", tmp_path / run, *MIX, duration=4.0)
        assert r.returncode == 0, r.stderr
    a, b = (flown(tmp_path / run, 4.0) for run in ("a", "b"))
    assert len(a) == 1001 and a == b  # 4 s at 250 Hz, to the bit
    st = json.loads((tmp_path / "a" / "sitl" / "status.json").read_text())
    down = st["links"][0]["faults_down"]
    assert min(down[k] for k in ("lost", "burst_lost", "duplicated", "reordered", "corrupted", "blacked_out")) > 0
    link = json.loads((tmp_path / "a" / "summary.json").read_text())["link"]
    assert 0 < link["crc_errors"] <= 2 * down["corrupted"]  # the companion's CRC check dropped them
    m_ = truth(tmp_path / "a", s, CONFIGS / "px4.toml", *MIX)
    assert m_["e_F_rms_m"] < 5e-3, m_
