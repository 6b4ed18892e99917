"""Companion MAVLink pieces without a link: state assembly, setpoint adapters, link budget, flight log."""

import math
import os

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.controllers.base import OUT_Q_SP, OUT_SIZE, OUT_THETA_SP, OUT_U1
from companion.flightlog import FLIGHT_COLUMNS, FlightLog
from companion.metrics import LOG_COLUMNS, StreamedSummary, summarize
from companion.mavlink import budget
from companion.mavlink.adapters import (
    IGNORE_ATTITUDE, ActuatorAdapter, AttitudeAdapter, InnerLoopModel, RatesAdapter, SetpointError,
)
from companion.mavlink.state import StateAssembler
from slungload import frames
from slungload.contract import CH_PITCH, CH_THROTTLE, Normalization

MAV = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
NORM = Normalization(u1_max=20.0, tau_max=1.0)
INNER = InnerLoopModel(I_theta=0.1, rate_bandwidth=20.0, attitude_bandwidth=5.0)
STATE = np.array([1.0, 0.2, 2.0, -0.1, 0.05, 0.3, -0.02, 0.1])


def roundtrip(msg):
    """Pack and parse, as the autopilot would see it."""
    rx = mavlink.MAVLink(None)
    return rx.parse_buffer(msg.pack(MAV))[0]


def state_messages(state, t_ms):
    m = frames.mavlink_from_state(state)
    return [
        MAV.local_position_ned_encode(t_ms, m["x"], 0.0, m["z"], m["vx"], 0.0, m["vz"]),
        MAV.attitude_encode(t_ms, 0.0, m["pitch"], 0.0, 0.0, m["pitch_rate"], 0.0),
        MAV.debug_vect_encode(b"PAYLOAD", t_ms * 1000, m["payload_angle"], m["payload_rate"], math.nan),
    ]


def test_assembler_fuses_sources_that_come_at_their_own_times():
    # Real time: a step at the autopilot's time now; position (50 Hz) and payload sampled earlier are carried
    # to the newest sample's time along their own rates, and every age is reported at the step's time.
    a = StateAssembler(max_age_s=0.05)
    pos, att, pay = state_messages(STATE, 1000)
    a.on_message(roundtrip(pos), t_rx=10.0)
    a.on_message(roundtrip(MAV.debug_vect_encode(b"PAYLOAD", 1_002_000, pay.x, pay.y, math.nan)), t_rx=10.002)
    assert a.take(1.003, 10.003)[2] is None  # no attitude yet: incomplete
    a.on_message(roundtrip(MAV.attitude_encode(1004, 0.0, att.pitch, 0.0, 0.0, att.pitchspeed, 0.0)), t_rx=10.004)
    assert not a.has_new_step()  # samples are no lockstep tick
    t, t_rx, s, ages = a.take(1.010, 10.011)
    assert (t, t_rx) == (1.010, 10.011)
    assert ages == pytest.approx((1.004, 0.010, 0.006, 0.008))
    expect = STATE.copy()
    expect[0] += STATE[1] * 0.004  # x + xd age, to the newest sample (the attitude's)
    expect[2] += STATE[3] * 0.004
    expect[6] += STATE[7] * 0.002  # alpha + alphad age
    np.testing.assert_allclose(s, expect, rtol=1e-6)  # float32 on the wire


def test_assembler_steps_on_the_lockstep_clock_and_answers_every_tick():
    a = StateAssembler(lockstep=True)
    tick = MAV.system_time_encode(0, 1234)
    a.on_message(roundtrip(tick), 1.0)
    assert a.has_new_step()
    assert a.take()[2] is None  # incomplete, but the tick is to be answered
    for msg in state_messages(STATE, 1230):  # delayed by 4 ms
        a.on_message(roundtrip(msg), 1.1)
    assert not a.has_new_step()  # samples are no tick
    a.on_message(roundtrip(MAV.system_time_encode(0, 1236)), 1.2)
    t, _, s, ages = a.take()
    assert t == pytest.approx(1.236) and ages == pytest.approx((1.230, 0.006, 0.006, 0.006))
    np.testing.assert_allclose(s, STATE, rtol=1e-6)  # all sampled at once: nothing to carry


def test_assembler_tracks_staleness_and_refuses_nonfinite():
    a = StateAssembler(max_age_s=0.05)
    assert a.stale_sources(0.0) == ["position", "attitude", "payload"]
    for msg in state_messages(STATE, 1000):
        a.on_message(roundtrip(msg), t_rx=1.0)
    assert a.stale_sources(1.04) == []
    assert a.stale_sources(1.06) == ["position", "attitude", "payload"]
    a.on_message(roundtrip(MAV.local_position_ned_encode(1002, math.nan, 0, 0, 0, 0, 0)), 1.07)
    assert a.rejected["nonfinite"] == 1
    assert a.samples["position"].t_ap == pytest.approx(1.0)  # the bad sample did not replace the good one
    a.on_message(roundtrip(MAV.attitude_quaternion_encode(1002, 0, 0, 0, 0, 0, 0, 0, [0, 0, 0, 0])), 1.07)
    assert a.rejected["quaternion"] == 1


def test_assembler_drops_a_sample_overtaken_on_the_link_and_takes_a_clock_that_went_back():
    a = StateAssembler()
    a.on_message(roundtrip(MAV.local_position_ned_encode(1000, 1.0, 0, 0, 0, 0, 0)), 1.0)
    assert a.on_message(roundtrip(MAV.local_position_ned_encode(992, 2.0, 0, 0, 0, 0, 0)), 1.01) is None
    assert a.rejected["late"] == 1 and a.samples["position"].values[0] == 1.0  # the newest kept
    # Far older: not a late datagram but the clock (a reboot): taken, for the watchdog to judge.
    assert a.on_message(roundtrip(MAV.local_position_ned_encode(10, 3.0, 0, 0, 0, 0, 0)), 1.02) == "position"


def test_assembler_takes_the_attitude_quaternion():
    a = StateAssembler()
    q = frames.quaternion_from_pitch(-0.05)  # theta = +0.05
    a.on_message(roundtrip(MAV.attitude_quaternion_encode(1000, *q, 0.0, -0.3, 0.0, [0, 0, 0, 0])), 1.0)
    assert a.samples["attitude"].values == pytest.approx((-0.05, -0.3), rel=1e-6)


def test_actuator_adapter_normalizes_with_the_frd_sign():
    msg = roundtrip(ActuatorAdapter(MAV, 1, 1, NORM).build_torque(1500, 6.86, 0.25, STATE))
    assert msg.get_type() == "SET_ACTUATOR_CONTROL_TARGET" and msg.group_mlx == 0
    assert msg.controls[CH_THROTTLE] == pytest.approx(0.343)
    assert msg.controls[CH_PITCH] == pytest.approx(-0.25)  # nose-down paper torque: negative FRD pitch moment
    assert msg.time_usec == 1_500_000


def test_rates_adapter_inverts_the_rate_loop():
    ad = RatesAdapter(MAV, 1, 1, NORM, INNER)
    tau = 0.04
    msg = roundtrip(ad.build_torque(1500, 7.0, tau, STATE))
    assert msg.type_mask == IGNORE_ATTITUDE
    thd_cmd = frames.thetad_from_body_rate(msg.body_pitch_rate)
    # The modelled autopilot produces tau = I w_r (q_cmd - q): exactly the controller's torque.
    q_cmd, q = msg.body_pitch_rate, frames.body_rate_from_thetad(STATE[5])
    assert frames.tau_from_body_moment(INNER.I_theta * INNER.rate_bandwidth * (q_cmd - q)) == pytest.approx(tau, rel=1e-5)
    assert thd_cmd == pytest.approx(STATE[5] + tau / (0.1 * 20.0), rel=1e-6)
    assert msg.thrust == pytest.approx(0.35)


def test_attitude_adapter_inverts_the_cascade():
    ad = AttitudeAdapter(MAV, 1, 1, NORM, INNER)
    tau, ff = 0.02, 0.1
    msg = roundtrip(ad.build_torque(1500, 7.0, tau, STATE, thetad_ff=ff))
    theta_cmd = frames.theta_from_pitch(frames.pitch_from_quaternion(msg.q))
    # cascade: q_cmd = w_a (theta_cmd - theta) + q_ff ; tau = I w_r (q_cmd - q)   (paper frame)
    qcmd = INNER.attitude_bandwidth * (theta_cmd - STATE[4]) + ff
    assert INNER.I_theta * INNER.rate_bandwidth * (qcmd - STATE[5]) == pytest.approx(tau, rel=1e-4)
    assert frames.thetad_from_body_rate(msg.body_pitch_rate) == pytest.approx(ff)


@pytest.mark.parametrize("u1,tau", [(math.nan, 0.0), (7.0, math.inf), (-1.0, 0.0), (25.0, 0.0)])
def test_adapters_refuse_bad_setpoints(u1, tau):
    for ad in (ActuatorAdapter(MAV, 1, 1, NORM), RatesAdapter(MAV, 1, 1, NORM, INNER),
               AttitudeAdapter(MAV, 1, 1, NORM, INNER)):
        with pytest.raises(SetpointError):
            ad.build_torque(0, u1, tau, STATE)


def test_attitude_level_commands_are_sent_as_they_are():
    out = np.zeros(OUT_SIZE)
    out[OUT_U1], out[OUT_THETA_SP], out[OUT_Q_SP] = 7.0, 0.1, -0.2
    att = roundtrip(AttitudeAdapter(MAV, 1, 1, NORM, INNER, attitude_level=True).build(1500, out, STATE))
    assert frames.theta_from_pitch(frames.pitch_from_quaternion(att.q)) == pytest.approx(0.1, rel=1e-6)
    assert frames.thetad_from_body_rate(att.body_pitch_rate) == pytest.approx(-0.2, rel=1e-6)
    assert att.thrust == pytest.approx(0.35)
    # rates: the companion closes the attitude loop the autopilot would have, with the autopilot's gain.
    rate = roundtrip(RatesAdapter(MAV, 1, 1, NORM, INNER, attitude_level=True).build(1500, out, STATE))
    expect = INNER.attitude_bandwidth * (0.1 - STATE[4]) - 0.2
    assert frames.thetad_from_body_rate(rate.body_pitch_rate) == pytest.approx(expect, rel=1e-6)
    with pytest.raises(ValueError, match="carries torque"):
        ActuatorAdapter(MAV, 1, 1, NORM, attitude_level=True)
    out[OUT_THETA_SP] = 2.0  # beyond any tilt a multicopter flies
    with pytest.raises(SetpointError, match="pitch"):
        AttitudeAdapter(MAV, 1, 1, NORM, INNER, attitude_level=True).build(1500, out, STATE)


def test_link_budget():
    plan = budget.Plan(250, ("LOCAL_POSITION_NED", "ATTITUDE", "DEBUG_VECT"), ("SET_ATTITUDE_TARGET",),
                       {"HEARTBEAT": 1}, {"HEARTBEAT": 1})
    # Sizes from packing: 12 bytes of MAVLink 2 framing plus the payload.
    assert budget.frame_bytes("LOCAL_POSITION_NED") == 12 + 28
    report = budget.check(plan, 921600)
    assert report["downlink_Bps"] == pytest.approx(250 * (40 + 40 + 42) + 21)
    assert report["use"] < 0.8
    with pytest.raises(budget.LinkBudgetError) as exc:
        budget.check(plan, 57600)
    text = str(exc.value)
    assert "57600 baud" in text and "at most 37 Hz" in text
    # The suggested rate really fits.
    fit = budget.Plan(37, plan.per_step_down, plan.per_step_up, plan.fixed_down, plan.fixed_up)
    assert budget.check(fit, 57600)["use"] <= 0.8


def test_link_plan_counts_a_slower_stream_at_its_rate():
    from companion.mavlink.flight import link_plan

    plan = link_plan(250, "rates", "sensor", {"LOCAL_POSITION_NED": 50.0, "ATTITUDE": 250.0, "DEBUG_VECT": 250.0})
    assert plan.per_step_down == ("ATTITUDE", "DEBUG_VECT") and plan.fixed_down["LOCAL_POSITION_NED"] == 50.0
    full = link_plan(250, "rates", "sensor")
    saved = full.bytes_per_second()[0] - plan.bytes_per_second()[0]
    assert saved == pytest.approx(200 * budget.frame_bytes("LOCAL_POSITION_NED"))  # 250 - 50 Hz of 40 B
    assert link_plan(250, "rates", "imu").per_step_down[-1] == "HIGHRES_IMU"


def test_flight_log_keeps_only_the_last_row_and_its_summary_equals_summarize_of_all_rows():
    """A flight's log is never kept (bounded memory): the summary streamed from its rows is summarize's of
    the rows flown (t <= duration), bit for bit when they come as planned, here 5003 rows of which 4998 flown."""
    period, duration, start = 0.004, 20.0, 7.5
    rows = np.random.default_rng(5).normal(size=(5003, len(FLIGHT_COLUMNS)))
    rows[:, 0] = 0.012 + np.arange(len(rows)) * period
    log = FlightLog(FLIGHT_COLUMNS, summary=StreamedSummary(FLIGHT_COLUMNS, duration, period, start))
    for row in rows:
        log.append(tuple(row))
    assert len(log) == len(rows) and not hasattr(log, "array")
    np.testing.assert_array_equal(log.last(), rows[-1])
    flown = rows[rows[:, 0] <= duration + 1e-9]
    assert log.summary.rows == len(flown) == 4998 and log.summary.last_t == flown[-1, 0]
    assert log.summary.summary() == summarize(flown[:, :len(LOG_COLUMNS)], start)
