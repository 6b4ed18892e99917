"""The SITL's MAVLink output in 3D: every state message from the 3D state and the specific force (NED, FRD, the
FRD-to-NED quaternion, yaw as heading), the IMU's noise and bias, the payload sensor (rate, latency, off), the
payload's position as a second system (ArduPilot's SITL slung payload), and the planar world's messages equal to
the bit to the formulas the SITL used before the 3D world.

An `Autopilot` runs in this process in lockstep on an in-memory link (`sitl.harness.memory_link`): the test steps
it and reads what it wrote.  The 3D tests give the vehicle a 3D-looking state directly (monkeypatching
`Vehicle.is_3d`, `state3d`, `specific_force_frd`, `tension`), as the 3D physics lives elsewhere.
"""

import math
import struct
from collections import deque

import numpy as np
import pytest

from sitl import config
from sitl.autopilot import Autopilot
from sitl.harness import memory_link, write_config
from sitl.sensors import EARTH_RADIUS_M, MAG_NED, Sensors
from sitl.vehicle import Vehicle
from slungload import frames
from slungload.errors import ConfigError
from slungload.io.dialect import mavlink as m
from slungload.io.schema import STATE_STREAMS, Noise, PayloadSensor
from slungload.params import TABLE_I

RATE = 500.0  # lockstep rate [Hz]
PX4_AIRBORNE = f'[sitl]\npersonality = "px4"\nstart = "airborne"\nlockstep_rate_hz = {RATE}\n'
AP_AIRBORNE = f'[sitl]\npersonality = "ardupilot"\nstart = "airborne"\nlockstep_rate_hz = {RATE}\n'
HOVER_THROTTLE = TABLE_I.hover_thrust / 20.0  # the paper scenario's u1_max


class Run:
    """An `Autopilot` in lockstep on a memory link; `written` has every datagram it wrote (each a list of
    messages), `sender` packs what the test sends as a ground station (255, 190)."""

    def __init__(self, tmp_path, sitl: str, base: str = "paper"):
        cfg = config.load(write_config(tmp_path / f"s{len(list(tmp_path.iterdir()))}.toml", base=base, sitl=sitl))
        parser = m.MAVLink(None)
        parser.robust_parsing = True
        self.written = []
        link, _ = memory_link(cfg.settings.sysid, cfg.settings.compid,
                              lambda data: self.written.append(parser.parse_buffer(data) or []))
        self.ap = Autopilot(cfg, cfg.settings.lockstep_rate_hz, [link], lockstep=True)
        self.sess = self.ap.sessions[0]
        self.sender = m.MAVLink(None, 255, 190)

    def send(self, msg) -> bool:
        """Hand one message to the autopilot as received (packed and parsed, as on a link)."""
        return self.ap.handle(self.sess, self.sender.decode(bytearray(msg.pack(self.sender))))

    def command(self, cmd: int, *params: float):
        p = list(params) + [0.0] * (7 - len(params))
        self.send(m.MAVLink_command_long_message(1, 1, cmd, 0, *p))

    def step(self, pitch: float = 0.0) -> None:
        """One lockstep period: a setpoint, which ticks the clock (PX4: an actuator setpoint, `pitch` its
        normalized pitch control; ArduPilot: an attitude target, `pitch` [rad], thrust 0.5 = hold the height)."""
        if self.ap.px4:
            sp = m.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0.0, pitch, 0.0, HOVER_THROTTLE,
                                                                            0, 0, 0, 0])
        else:
            sp = m.MAVLink_set_attitude_target_message(0, 1, 1, 0b00000111, frames.quaternion_from_pitch(pitch),
                                                       0.0, 0.0, 0.0, 0.5)
        if self.send(sp):
            self.ap.step()

    def engage(self) -> None:
        """PX4 OFFBOARD (ArduPilot GUIDED) after a first setpoint: the world starts."""
        self.step()
        if self.ap.px4:
            self.command(m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)
        else:
            self.command(m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)  # GUIDED
        self.step()
        assert self.ap.vehicle.world_running

    def received(self, mtype: str, src: int | None = None) -> list:
        return [x for d in self.written for x in d if x.get_type() == mtype
                and (src is None or x.get_srcSystem() == src)]

    def texts(self) -> list:
        """Every STATUSTEXT, its chunks (MAVLink 2 `id`) joined."""
        out, last_id = [], 0
        for x in self.received("STATUSTEXT"):
            if x.id and x.id == last_id:
                out[-1] += x.text
            else:
                out.append(x.text)
            last_id = x.id
        return out


def bits(v) -> bytes:
    """A value as its exact bits (floats: IEEE 754 double), so -0.0 != 0.0 and NaN == NaN."""
    if isinstance(v, float):
        return struct.pack("<d", v)
    if isinstance(v, (list, tuple)):
        return b"".join(bits(x) for x in v)
    return repr(v).encode()


# --- the planar world: the same messages, to the bit, as the formulas before the 3D world ----------------------

class PlanarFormulas:
    """The state messages as the SITL built them before the 3D world (sitl/sensors.py of issue 10): seeded noise
    on the paper-frame state in one fixed draw, whole-period latency per source, then to NED/FRD."""

    def __init__(self, noise, pay, rate_hz: float, g: float):
        self.n, self.pay, self.rate_hz, self.g = noise, pay, rate_hz, g
        self.rng = np.random.default_rng(noise.seed)
        self.history = deque()

    def messages(self, t_us: int, state, xdd: float, zdd: float, tension: float) -> dict:
        n, pay = self.n, self.pay
        x, xd, z, zd, th, thd, al, ald = state.tolist()
        s = [t_us, t_us, t_us, x, xd, z, zd, th, thd, al, ald, xdd, zdd, tension]
        if n.position or n.velocity or n.attitude or n.rate or n.accel or pay.noise_angle or pay.noise_rate:
            e = self.rng.standard_normal(10)
            for i, (k, sd) in enumerate(((3, n.position), (5, n.position), (4, n.velocity), (6, n.velocity),
                                         (7, n.attitude), (8, n.rate), (9, pay.noise_angle), (10, pay.noise_rate),
                                         (11, n.accel), (12, n.accel))):
                s[k] += sd * e[i]
        d = [int(round(v * self.rate_hz)) for v in (n.position_delay_s, n.attitude_delay_s, pay.delay_s)]
        h = self.history
        if any(d) or h:
            h.append(s)
            while len(h) > max(d) + 1:
                h.popleft()
            p, a, y = (h[max(0, len(h) - 1 - k)] for k in d)
            s = [p[0], a[1], y[2], p[3], p[4], p[5], p[6], a[7], a[8], y[9], y[10], a[11], a[12], y[13]]
        t_pos, t_att, t_pay, x, xd, z, zd, th, thd, al, ald, xdd, zdd, tension = s
        pitch, q = -th, -thd
        fx, _, fz = frames.specific_force_frd(xdd, zdd, th, self.g)
        c, sn = math.cos(pitch), math.sin(pitch)
        return {
            "local_position_ned": {"time_boot_ms": t_pos // 1000, "x": x, "y": 0.0, "z": -z, "vx": xd, "vy": 0.0,
                                   "vz": -zd},
            "attitude": {"time_boot_ms": t_att // 1000, "roll": 0.0, "pitch": pitch, "yaw": 0.0, "rollspeed": 0.0,
                         "pitchspeed": q, "yawspeed": 0.0},
            "attitude_quaternion": {"time_boot_ms": t_att // 1000, "q1": math.cos(pitch / 2.0), "q2": 0.0,
                                    "q3": math.sin(pitch / 2.0), "q4": 0.0, "rollspeed": 0.0, "pitchspeed": q,
                                    "yawspeed": 0.0, "repr_offset_q": [0.0] * 4},
            "highres_imu": {"time_usec": t_att, "xacc": fx, "yacc": 0.0, "zacc": fz, "xgyro": 0.0, "ygyro": q,
                            "zgyro": 0.0, "xmag": c * MAG_NED[0] - sn * MAG_NED[2], "ymag": 0.0,
                            "zmag": sn * MAG_NED[0] + c * MAG_NED[2],
                            "abs_pressure": 1013.25 * (1.0 - 2.25577e-5 * z) ** 5.25588, "diff_pressure": 0.0,
                            "pressure_alt": z, "temperature": 20.0, "fields_updated": 0x1BFF, "id": 0},
            "payload": {"name": "PAYLOAD", "time_usec": t_pay, "x": -al, "y": -ald, "z": tension},
        }


NOISY = ('[sitl.noise]\nseed = 4\nposition = 0.002\nvelocity = 0.005\nattitude = 0.001\nrate = 0.005\n'
         'accel = 0.02\nposition_delay_s = 0.008\nattitude_delay_s = 0.004\n'
         '[sitl.payload_sensor]\nnoise_angle = 0.001\nnoise_rate = 0.005\ndelay_s = 0.006\n')


@pytest.mark.parametrize("sitl", ["", NOISY], ids=["clean", "noise-and-latency"])
def test_planar_state_messages_are_the_formulas_of_before_to_the_bit(tmp_path, sitl):
    run = Run(tmp_path, PX4_AIRBORNE + sitl)
    ap, v = run.ap, run.ap.vehicle
    s = ap.settings
    formulas = None
    compared = 0
    for k in range(700):
        started = ap._epoch_started
        run.step(pitch=0.3 * math.sin(k / 40.0))  # the vehicle pitches, moves and swings the payload
        if k == 0:
            run.command(m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)  # OFFBOARD
        if ap._epoch_started and not started:
            formulas = PlanarFormulas(s.noise, s.payload_sensor, RATE, v.params.g)  # noise and latency restart
        if formulas is None:
            continue
        want = formulas.messages(ap.t_us, v.state, *v.sensed())
        for key in STATE_STREAMS:
            (msg,) = ap.state_msgs.by_stream[key]
            got = msg.to_dict()
            for field, value in want[key].items():
                assert bits(got[field]) == bits(value), (k, key, field, got[field], value)
        compared += 1
    assert compared > 600 and abs(v.state[6]) > 0.01 and abs(v.state[0]) > 0.01  # it swung and moved
    assert ap.state_msgs.attitude.yaw == 0.0 and ap.stream_message("global_position_int")[0].hdg == 0


def test_the_3d_path_on_a_planar_state_gives_the_planar_messages():
    """sample3d (quaternion, DCM, asin of the cable vector) on the planar state seen in 3D reads as the planar
    path, to rounding: one frame convention in both."""
    rng = np.random.default_rng(7)
    planar = Sensors(Noise(), PayloadSensor(), RATE, 9.81)
    flat = Sensors(Noise(), PayloadSensor(), RATE, 9.81)
    for _ in range(200):
        s = rng.uniform(-0.5, 0.5, 8)
        xdd, zdd = rng.uniform(-3.0, 3.0, 2)
        a = planar.sample(0, s, xdd, zdd, 3.0)
        b = flat.sample3d(0, frames.state3d_from_planar(s), frames.specific_force_frd(xdd, zdd, s[4], 9.81), 3.0)
        for field in ("pos", "vel", "euler", "q", "rates", "accel", "gyro", "mag"):
            np.testing.assert_allclose(getattr(b, field), getattr(a, field), rtol=0, atol=1e-12, err_msg=field)
        # The planar contract's angle is the rotation about East (-alpha); in 3D it is asin(c_n) = -alpha too.
        np.testing.assert_allclose(b.payload[0], a.payload[0], atol=1e-12)
        np.testing.assert_allclose(b.payload_rate[0], a.payload[1], atol=1e-12)
        assert b.payload[1] == 0.0 and b.payload_rate[1] == 0.0 and a.payload_rate is None


# --- the 3D world: every message from the 3D state ------------------------------------------------------------

def quaternion(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body FRD to NED, ZYX: yaw about Down, then pitch about the new y, then roll about the new x."""
    qz = frames.quaternion_from_axis_angle((0, 0, 1), yaw)
    qy = frames.quaternion_from_axis_angle((0, 1, 0), pitch)
    qx = frames.quaternion_from_axis_angle((1, 0, 0), roll)
    return frames.quaternion_multiply(qz, frames.quaternion_multiply(qy, qx))


def state3d(roll=0.1, pitch=-0.2, yaw=0.7, c=(0.1, -0.2)):
    cn, ce = c
    cvec = np.array([cn, ce, math.sqrt(1.0 - cn * cn - ce * ce)])
    cd = np.cross(cvec, (0.3, 0.5, -0.2))  # any rate orthogonal to c
    return np.concatenate(((1.0, -2.0, -3.0), (0.3, -0.2, 0.1), quaternion(roll, pitch, yaw), (0.05, -0.1, 0.2),
                           cvec, cd))


@pytest.fixture
def world3d(monkeypatch):
    """Make the vehicle 3D: its state3d, specific force and tension are what the test puts in `truth`."""
    truth = {"s3": state3d(), "f": (0.4, -0.3, -9.7), "T": 2.5}
    monkeypatch.setattr(Vehicle, "is_3d", True)
    monkeypatch.setattr(Vehicle, "state3d", property(lambda self: truth["s3"]))
    monkeypatch.setattr(Vehicle, "specific_force_frd", lambda self: truth["f"])
    monkeypatch.setattr(Vehicle, "tension", property(lambda self: truth["T"]))
    return truth


def test_3d_state_messages_in_ned_frd_and_the_frd_to_ned_quaternion(tmp_path, world3d):
    run = Run(tmp_path, PX4_AIRBORNE)
    run.step()
    sm = run.ap.state_msgs
    s3 = world3d["s3"]
    lp, att, attq, imu = sm.local_position_ned, sm.attitude, sm.attitude_quaternion, sm.highres_imu
    assert (lp.x, lp.y, lp.z, lp.vx, lp.vy, lp.vz) == tuple(s3[0:6])
    assert (att.roll, att.pitch, att.yaw) == pytest.approx((0.1, -0.2, 0.7), abs=1e-12)
    assert (att.rollspeed, att.pitchspeed, att.yawspeed) == tuple(s3[10:13])
    assert (attq.q1, attq.q2, attq.q3, attq.q4) == tuple(s3[6:10])
    assert (attq.rollspeed, attq.pitchspeed, attq.yawspeed) == tuple(s3[10:13])
    # FRD to NED: the nose (body x) points along the heading, up by the pitch (pitch -0.2: nose down).
    R = frames.dcm_from_quaternion((attq.q1, attq.q2, attq.q3, attq.q4))
    nose = R @ (1.0, 0.0, 0.0)
    assert nose == pytest.approx((math.cos(-0.2) * math.cos(0.7), math.cos(-0.2) * math.sin(0.7), math.sin(0.2)))
    assert (imu.xacc, imu.yacc, imu.zacc) == world3d["f"]
    assert (imu.xgyro, imu.ygyro, imu.zgyro) == tuple(s3[10:13])
    assert (imu.xmag, imu.ymag, imu.zmag) == pytest.approx(tuple(R.T @ MAG_NED), abs=1e-12)
    assert imu.pressure_alt == 3.0 and imu.abs_pressure < 1013.25


def test_3d_magnetometer_and_heading_by_hand(tmp_path, world3d):
    """Level, facing East (yaw 90 deg): the field's north component is on the body's left (-y); heading 9000."""
    world3d["s3"] = state3d(roll=0.0, pitch=0.0, yaw=math.pi / 2)
    run = Run(tmp_path, PX4_AIRBORNE)
    run.step()
    imu = run.ap.state_msgs.highres_imu
    assert (imu.xmag, imu.ymag, imu.zmag) == pytest.approx((0.0, -MAG_NED[0], MAG_NED[2]), abs=1e-12)
    assert run.ap.stream_message("global_position_int")[0].hdg == 9000
    world3d["s3"] = state3d(yaw=-0.5)  # a heading west of north wraps to [0, 360) degrees
    run.step()
    assert run.ap.stream_message("global_position_int")[0].hdg == round(math.degrees(-0.5) * 100) + 36000


def test_3d_global_position_and_gps_from_home_with_east(tmp_path, world3d):
    run = Run(tmp_path, PX4_AIRBORNE)
    run.step()
    home = run.ap.settings.home
    gp = run.ap.stream_message("global_position_int")[0]
    gps = run.ap.stream_message("gps_raw_int")[0]
    n, e, d = world3d["s3"][0:3]
    lat = home.lat + math.degrees(n / EARTH_RADIUS_M)
    lon = home.lon + math.degrees(e / (EARTH_RADIUS_M * math.cos(math.radians(home.lat))))
    assert (gp.lat, gp.lon, gp.alt) == (round(lat * 1e7), round(lon * 1e7), round((home.alt - d) * 1000))
    assert gp.lon < round(home.lon * 1e7)  # 2 m west
    assert (gp.vx, gp.vy, gp.vz) == (30, -20, 10)
    assert gp.hdg == round(math.degrees(0.7) * 100)
    assert (gps.lat, gps.lon) == (gp.lat, gp.lon)
    assert gps.cog == round(math.degrees(math.atan2(-0.2, 0.3)) * 100) + 36000  # course over ground, not heading


def test_3d_payload_contract_two_angles_then_their_rates(tmp_path, world3d):
    run = Run(tmp_path, PX4_AIRBORNE)
    run.written.clear()
    run.step()
    s3 = world3d["s3"]
    state_set = run.written[-1]
    names = [x.name for x in state_set if x.get_type() == "DEBUG_VECT"]
    assert names == ["PAYLOAD_R", "PAYLOAD"] and state_set[-2].name == "PAYLOAD"  # PAYLOAD completes the set
    rate, pay = (x for x in state_set if x.get_type() == "DEBUG_VECT")
    assert rate.time_usec == pay.time_usec == run.ap.t_us
    assert (pay.x, pay.y, pay.z) == pytest.approx((math.asin(0.1), math.asin(-0.2), 2.5), abs=1e-6)  # float32
    # The rates are d/dt asin(c): check against a finite difference of the cable vector moving at c'.
    h = 1e-6
    c1 = s3[13:16] + h * s3[16:19]
    c1 /= np.linalg.norm(c1)
    rates = run.ap.state_msgs.payload_rate
    assert (rates.x, rates.y) == pytest.approx(((math.asin(c1[0]) - math.asin(0.1)) / h,
                                                (math.asin(c1[1]) - math.asin(-0.2)) / h), rel=1e-5)
    assert math.isnan(rates.z)


def test_3d_imu_bias_constant_and_random_walk_seeded_and_apart_from_the_white_noise():
    s3 = state3d()
    f = (0.4, -0.3, -9.7)
    n_steps, dt = 3000, 1.0 / RATE

    def run(noise):
        sens = Sensors(noise, PayloadSensor(), RATE, 9.81)
        ms = [sens.sample3d(k * 2000, s3, f, 1.0) for k in range(n_steps)]
        return (np.array([x.accel for x in ms]) - f, np.array([x.gyro for x in ms]) - s3[10:13],
                np.array([x.rates for x in ms]) - s3[10:13])

    bias = Noise(seed=5, accel_bias=[0.05, -0.1, 0.2], gyro_bias=[0.01, 0.0, -0.02])
    acc, gyro, rates = run(bias)
    np.testing.assert_allclose(acc, np.tile([0.05, -0.1, 0.2], (n_steps, 1)), atol=1e-15)
    np.testing.assert_allclose(gyro, np.tile([0.01, 0.0, -0.02], (n_steps, 1)), atol=1e-15)
    assert not rates.any()  # the estimator's ATTITUDE rates carry no gyro bias

    walk = Noise(seed=5, accel=0.02, accel_bias_walk=0.1, gyro_bias_walk=0.01)
    acc, gyro, _ = run(walk)
    white, _, _ = run(Noise(seed=5, accel=0.02))
    # The walk has its own random stream: the white noise is the same draw with or without it.
    walk_a = acc - white
    steps = np.diff(np.vstack([np.zeros(3), walk_a]), axis=0)
    assert np.std(steps) == pytest.approx(0.1 * math.sqrt(dt), rel=0.05)  # increments N(0, walk^2 dt)
    assert abs(np.corrcoef(steps[1:, 0], steps[:-1, 0])[0, 1]) < 0.06  # independent: a random walk
    assert np.std(white) == pytest.approx(0.02, rel=0.05) and abs(np.mean(white)) < 0.002
    walk_g = gyro - s3[10:13]
    assert np.std(np.diff(walk_g, axis=0)) == pytest.approx(0.01 * math.sqrt(dt), rel=0.05)
    again, _, _ = run(walk)
    other, _, _ = run(Noise(seed=6, accel=0.02, accel_bias_walk=0.1, gyro_bias_walk=0.01))
    assert np.array_equal(again, acc) and not np.array_equal(other, acc)  # seeded


def test_3d_noise_per_axis_and_attitude_as_a_small_rotation():
    s3 = state3d()
    sens = Sensors(Noise(seed=2, position=0.01, attitude=0.002, rate=0.003), PayloadSensor(noise_angle=0.004),
                   RATE, 9.81)
    ms = [sens.sample3d(0, s3, (0.0, 0.0, -9.81), 1.0) for _ in range(3000)]
    pos = np.array([x.pos for x in ms]) - s3[0:3]
    assert np.std(pos, axis=0) == pytest.approx([0.01] * 3, rel=0.06)
    # Attitude error: the rotation from the true to the measured attitude, about each body axis.
    q_true_inv = s3[6:10] * (1, -1, -1, -1)
    err = np.array([2.0 * frames.quaternion_multiply(q_true_inv, x.q)[1:4] for x in ms])
    assert np.std(err, axis=0) == pytest.approx([0.002] * 3, rel=0.06)
    assert all(abs(np.linalg.norm(x.q) - 1.0) < 1e-12 for x in ms)
    assert np.std([x.payload[1] for x in ms]) == pytest.approx(0.004, rel=0.06)


# --- the payload sensor --------------------------------------------------------------------------------------

def test_payload_sensor_rate_holds_the_sample_and_latency_dates_it(tmp_path):
    run = Run(tmp_path, PX4_AIRBORNE + "[sitl.streams]\npayload = 500.0\n"
              "[sitl.payload_sensor]\nrate_hz = 100.0\ndelay_s = 0.01\n")
    run.engage()
    for k in range(100):
        run.step(pitch=0.2 * math.sin(k / 10.0))
    ticks = [(d[-1].time_boot_ms, [x for x in d if x.get_type() == "DEBUG_VECT"]) for d in run.written
             if d and d[-1].get_type() == "SYSTEM_TIME"]
    pay = [(t_ms, x) for t_ms, xs in ticks[-80:] for x in xs]
    ages = {t_ms * 1000 - x.time_usec for t_ms, x in pay}
    # Sampled every 10 ms (5 periods), sent every period: a sample is 10 ms old when first sent, 18 ms at most.
    assert ages == {10_000, 12_000, 14_000, 16_000, 18_000}
    samples = {x.time_usec: (x.x, x.y) for _, x in pay}
    assert all(b - a == 10_000 for a, b in zip(sorted(samples), sorted(samples)[1:]))
    assert len({v for v in samples.values()}) == len(samples)  # each sample its own value, held between


def test_payload_sensor_off_sends_no_debug_vect_and_refuses_as_the_autopilot(tmp_path):
    for personality in (PX4_AIRBORNE, AP_AIRBORNE):
        run = Run(tmp_path, personality + "[sitl.payload_sensor]\nenabled = false\n")
        run.send(m.MAVLink_request_data_stream_message(1, 1, m.MAV_DATA_STREAM_ALL, 50, 1))
        run.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_DEBUG_VECT, 2000)
        run.command(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_DEBUG_VECT)
        run.command(m.MAV_CMD_GET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_DEBUG_VECT)
        for _ in range(50):
            run.step()
        run.ap.send_state_set()
        assert not run.received("DEBUG_VECT")
        assert run.received("ATTITUDE") and run.received("HIGHRES_IMU")  # the rest streams as before
        acks = {a.command: a.result for a in run.received("COMMAND_ACK")}
        assert run.received("MESSAGE_INTERVAL")[-1].interval_us == 0  # no such stream
        if run.ap.px4:
            assert acks[m.MAV_CMD_SET_MESSAGE_INTERVAL] == acks[m.MAV_CMD_REQUEST_MESSAGE] == m.MAV_RESULT_DENIED
            assert "SET_MESSAGE_INTERVAL: message 250 cannot be streamed" in run.texts()
        else:
            # ArduCopter (GCS_Common.cpp): set_mavlink_message_id_interval's text, FAILED; REQUEST_MESSAGE FAILED.
            assert acks[m.MAV_CMD_SET_MESSAGE_INTERVAL] == acks[m.MAV_CMD_REQUEST_MESSAGE] == m.MAV_RESULT_FAILED
            assert "No ap_message for mavlink id (250)" in run.texts()
            assert [x.severity for x in run.received("STATUSTEXT") if "ap_message" in x.text] == [m.MAV_SEVERITY_INFO]


def test_payload_sensor_on_by_default_streams_as_before(tmp_path):
    run = Run(tmp_path, PX4_AIRBORNE)
    run.step()
    assert [x.name for x in run.written[-1] if x.get_type() == "DEBUG_VECT"] == ["PAYLOAD"]
    assert run.written[-1][-2].get_type() == "DEBUG_VECT"  # PAYLOAD ends the state set, then the tick


def test_moved_payload_noise_keys_name_their_new_place(tmp_path):
    for old, new in (("payload_angle", "noise_angle"), ("payload_rate", "noise_rate"),
                     ("payload_delay_s", "delay_s")):
        path = write_config(tmp_path / f"{old}.toml", sitl=f"[sitl.noise]\n{old} = 0.001\n")
        with pytest.raises(ConfigError) as err:
            config.load(path)
        assert str(err.value) == f"sitl.noise.{old}: moved: use sitl.payload_sensor.{new}"


# --- the payload's position as a second system ----------------------------------------------------------------

@pytest.mark.parametrize("rate_hz", [None, 10.0])
def test_payload_position_as_a_second_system_like_ardupilots_sitl(tmp_path, rate_hz):
    extra = "" if rate_hz is None else f"rate_hz = {rate_hz}\n"
    run = Run(tmp_path, AP_AIRBORNE + f"[sitl.payload_position]\nenabled = true\nsystem_id = 7\n{extra}")
    run.engage()
    run.written.clear()
    v = run.ap.vehicle
    truth = {}  # autopilot time [ms] -> the payload's true position, NED
    for k in range(int(3 * RATE)):
        run.step(pitch=0.2 * math.sin(k / 50.0))
        s3 = v.state3d
        truth[run.ap.t_us // 1000] = s3[0:3] + v.params.l * s3[13:16]
    hz = 5.0 if rate_hz is None else rate_hz  # ArduPilot's SIM_SlungPayload reports every 200 ms
    gpi = run.received("GLOBAL_POSITION_INT", 7)
    assert len(gpi) == round(3 * hz)
    assert {x.get_srcComponent() for x in gpi} == {m.MAV_COMP_ID_USER11}
    assert all(b.time_boot_ms - a.time_boot_ms == round(1000 / hz) for a, b in zip(gpi, gpi[1:]))
    hb = run.received("HEARTBEAT", 7)
    assert len(hb) == 3 and all((x.type, x.autopilot, x.base_mode, x.custom_mode, x.system_status) ==
                                (m.MAV_TYPE_AIRSHIP, m.MAV_AUTOPILOT_INVALID, 0, 0, 0) for x in hb)
    att = run.received("ATTITUDE", 7)
    assert len(att) == len(gpi) and all((a.roll, a.pitch, a.yaw) == (0.0, 0.0, 0.0) for a in att)
    # Its own sequence numbers, and the autopilot's stream unbroken by them.
    for sysid in (7, 1):
        seqs = [x.get_seq() for d in run.written for x in d if x.get_srcSystem() == sysid]
        assert all((b - a) % 256 == 1 for a, b in zip(seqs, seqs[1:])), sysid
    assert all(d[-1].get_type() == "SYSTEM_TIME" for d in run.written if d)  # every step still ends with its tick
    # The position is the payload's, the vehicle's plus l c, at the report's time; relative to home.
    home = run.ap.settings.home
    home_d = v.home_ned[2]
    for x in gpi:
        n, e, d = truth[x.time_boot_ms]
        assert x.lat == round((home.lat + math.degrees(n / EARTH_RADIUS_M)) * 1e7)
        assert x.lon == round(home.lon * 1e7) and x.relative_alt == round((home_d - d) * 1000)
    assert max(abs(truth[x.time_boot_ms][0] - truth[gpi[0].time_boot_ms][0]) for x in gpi) > 0.01  # it moved


def test_payload_position_latency_and_noise(tmp_path):
    sitl = AP_AIRBORNE + "[sitl.payload_position]\nenabled = true\nrate_hz = 10.0\ndelay_s = 0.02\nnoise = 0.5\n"
    run = Run(tmp_path, sitl)
    run.engage()
    for k in range(int(2 * RATE)):
        run.step()
    sent = [(d[-1].time_boot_ms, x) for d in run.written for x in d
            if x.get_type() == "GLOBAL_POSITION_INT" and x.get_srcSystem() == 2]
    assert {t_ms - x.time_boot_ms for t_ms, x in sent[2:]} == {20}  # the sample is 20 ms old
    spread = np.std([x.lat for _, x in sent]) / 1e7 * math.radians(1.0) * EARTH_RADIUS_M
    assert spread == pytest.approx(0.5, rel=0.35)  # 20 reports of a vehicle hovering still: the noise shows
