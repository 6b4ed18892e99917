"""A real autopilot's inner loops, its motors and the link in front of it, as pure math for both simulators.

One kernel (`inner_step`, `advance`) is the autopilot of the offline simulator and of the SITL; the gains
array says which autopilot it is.  Paper frame, pitch only; every loop runs at the plant rate.  The SITL's 3D
world flies `advance3d` (`inner_step3d`): the same loops on each FRD axis (roll, pitch, yaw) of
`slungload.plant3d`, after a quaternion attitude error, with four motors in an X (docs/model.md, "The 3D inner
loops"); restricted to the plane it is `advance`.

The attitude loop, both autopilots (PX4 mc_att_control; ArduCopter AC_AttitudeControl, its sqrt controller)::

    q_sp  = sqrt_controller(theta_sp - theta; P, A) + q_ff       clipped to the rate limit (none if 0)
    sqrt_controller(e; P, A) = P e  if A = 0 or |e| <= A / P^2,  else  sign(e) sqrt(2 A (|e| - A / (2 P^2)))

P is MC_PITCH_P / ATC_ANG_PIT_P, A is ArduCopter's ATC_ACCEL_P_MAX (PX4: 0, a plain P).  A RATE request
skips it (q_sp = the requested rate: ArduCopter clips it to the rate limit, PX4 does not, its MC_*RATE_MAX
being its attitude loop's alone).  The rate loop, u PX4's or ArduCopter's normalized torque in [-1, 1]:

* PX4 (mc_rate_control): ``u = P e + i - D q'`` with e = q_sp - q, D on the measured rate (no setpoint
  kick), ``i' = I e`` only while u is not saturated, i clipped to MC_PR_INT_LIM.
* ArduCopter (AC_PID::update_all): the target low-passed at FLTT, the error at FLTE, the error's derivative
  at FLTD (each ``y += dt / (dt + 1/(2 pi f)) (x - y)``, 0 Hz: no filter); ``u = P e + i + D e'``;
  ``i += I e dt`` unless the last output saturated and e would grow i, i clipped to IMAX.

The motors: ``tau_sp = authority I_theta u``.  ``authority`` [rad/s^2] is the pitch acceleration of a
full-scale output: the autopilots' rate gains are normalized torques whose defaults suit vehicles of roughly
200 rad/s^2 per unit (250-450 mm quadrotors); the vehicle of the paper has a large inertia, so the model keeps
the real gains and scales their output.  The demand (u1_sp, tau_sp) goes through the mixer of a front and a
back motor pair (thrust fractions ``w = u1_sp/u1_max +- tau_sp/(2 tau_max)``, not clipped: the plant's
independent thrust and torque limits stand for the motors' saturation, and the curve is taken odd in w), the
autopilot's thrust-curve compensation (PX4 THR_MDL_FAC, ArduPilot MOT_THST_EXPO: c solves
``(1 - e_c) c + e_c c^2 = w``) and the real motors' curve (``thrust = (1 - e) c + e c^2``); with e = e_c the
thrust is linear in the demand.  With both 0 the mixer is skipped (the demand is the thrust).  Then a
first-order lag of time constant T_m on the delivered thrust and torque (exact for inputs held over a step).
The plant clips what it receives to its own limits as always.

DIRECT (an actuator setpoint: thrust and torque) skips the loops but not the motors: with no curve and no lag
it is the plain held input, bit for bit.

The commands (theta_sp, q_ff, u1_sp) reach the autopilot of the offline simulator through a FIFO link
(`link_send`, `link_receive`): each carries the plant step at which it arrives; the autopilot holds the newest
arrived one.  A pure transport delay is an arrival of `send step + d`; jitter is a varying d kept in order, as
on a serial link.
"""

from __future__ import annotations

import math

import numpy as np

from slungload.jit import njit
from slungload.plant import clamp_inputs, rk4_steps
from slungload.plant3d import U_TAU, U_THRUST
from slungload.plant3d import rk4_steps as rk4_steps3d

# What the autopilot is asked to do: thrust and torque as given, a pitch rate, or a pitch.
DIRECT, RATE, ATTITUDE = 0, 1, 2
# Which autopilot's rate loop.
PX4, ARDUCOPTER = 0, 1
# Gains array: the loops, then the motors.
(AP_ATT_P, AP_RATE_P, AP_RATE_I, AP_RATE_D, AP_RATE_MAX, AP_INT_LIM, AP_TORQUE, AP_MOTOR_TC, AP_PERSONALITY,
 AP_FLTT, AP_FLTE, AP_FLTD, AP_ACCEL_MAX, AP_CURVE, AP_CURVE_COMP, AP_U1_MAX, AP_TAU_MAX, AP_YAW_WEIGHT) = range(18)
AP_SIZE = 18
# Memory: initialized, rate integrator, last rate (PX4 D), motor torque and thrust, controller to reset
# (after DIRECT), ArduCopter's filtered target, error and derivative, its last output saturated.
AM_INIT, AM_INT, AM_Q_PREV, AM_TAU, AM_U1, AM_RESET, AM_TARGET, AM_ERR, AM_DERIV, AM_LIMIT = range(10)
AM_SIZE = 10
# A command on the link: arrival step, then (theta_sp, q_ff, u1_sp).
LINK_ARRIVAL, LINK_THETA, LINK_Q, LINK_U1 = range(4)
LINK_WIDTH = 4


def px4_gains(inertia: float, att_p: float = 6.5, rate_p: float = 0.15, rate_i: float = 0.2,
              rate_d: float = 0.003, rate_max: float = math.radians(220.0), int_lim: float = 0.3,
              authority: float = 200.0, motor_tc: float = 0.02) -> np.ndarray:
    """PX4's loops; defaults are PX4's (MC_PITCH_P, MC_PITCHRATE_P/I/D/MAX, MC_PR_INT_LIM).

    `authority` [rad/s^2]: pitch acceleration per unit normalized output; `motor_tc` [s]: motor lag.  No thrust
    curve (`with_thrust_curve` adds one).
    """
    g = np.zeros(AP_SIZE)
    g[AP_PERSONALITY] = PX4
    g[AP_ATT_P], g[AP_RATE_P], g[AP_RATE_I], g[AP_RATE_D] = att_p, rate_p, rate_i, rate_d
    g[AP_RATE_MAX], g[AP_INT_LIM] = rate_max, int_lim
    g[AP_TORQUE] = authority * inertia
    g[AP_MOTOR_TC] = motor_tc
    return g


def arducopter_gains(inertia: float, ang_p: float = 4.5, rate_p: float = 0.135, rate_i: float = 0.135,
                     rate_d: float = 0.0036, imax: float = 0.5, fltt: float = 20.0, flte: float = 0.0,
                     fltd: float = 20.0, rate_max: float = 0.0, accel_max: float = math.radians(1100.0),
                     authority: float = 200.0, motor_tc: float = 0.0) -> np.ndarray:
    """ArduCopter's loops; defaults are ArduCopter 4.x's (AC_AttitudeControl_Multi.h, AC_AttitudeControl.h).

    ATC_ANG_PIT_P, ATC_RAT_PIT_P/I/D/IMAX, ATC_RAT_PIT_FLTT/FLTE/FLTD [Hz], ATC_RATE_P_MAX [rad/s] (0: no
    limit), ATC_ACCEL_P_MAX [rad/s^2] (110000 cdeg/s^2; 0: a plain P).
    """
    g = np.zeros(AP_SIZE)
    g[AP_PERSONALITY] = ARDUCOPTER
    g[AP_ATT_P], g[AP_RATE_P], g[AP_RATE_I], g[AP_RATE_D] = ang_p, rate_p, rate_i, rate_d
    g[AP_RATE_MAX], g[AP_INT_LIM] = rate_max, imax
    g[AP_FLTT], g[AP_FLTE], g[AP_FLTD], g[AP_ACCEL_MAX] = fltt, flte, fltd, accel_max
    g[AP_TORQUE] = authority * inertia
    g[AP_MOTOR_TC] = motor_tc
    return g


def with_thrust_curve(gains: np.ndarray, u1_max: float, tau_max: float, curve: float,
                      compensation: float) -> np.ndarray:
    """`gains` with the motors' thrust curve `curve` (e) and the autopilot's `compensation` (e_c) of it."""
    g = np.array(gains, dtype=np.float64)
    g[AP_CURVE], g[AP_CURVE_COMP], g[AP_U1_MAX], g[AP_TAU_MAX] = curve, compensation, u1_max, tau_max
    return g


def scaled(gains: np.ndarray, factor: float) -> np.ndarray:
    """The inner loops with their bandwidth scaled by `factor`: the attitude P and the rate loop's gain."""
    g = np.array(gains, dtype=np.float64)
    g[AP_ATT_P] *= factor
    g[AP_TORQUE] *= factor
    return g


@njit(refcount=False)
def _alpha(dt, hz):
    """ArduPilot's low-pass coefficient (calc_lowpass_alpha_dt); 0 Hz: no filter."""
    if hz <= 0.0:
        return 1.0
    return dt / (dt + 1.0 / (2.0 * math.pi * hz))


@njit(refcount=False)
def _motor_thrust(w, curve, comp):
    """Thrust fraction of a motor pair asked for fraction `w`: compensated by `comp`, made by `curve` (both odd
    in w: the plant's own limits stand for the motors' saturation)."""
    x = abs(w)
    c = x if comp == 0.0 else (-(1.0 - comp) + math.sqrt((1.0 - comp) ** 2 + 4.0 * comp * x)) / (2.0 * comp)
    return math.copysign((1.0 - curve) * c + curve * c * c, w)


def hover_demand(h: float, curve: float, comp: float) -> float:
    """The thrust demand (fraction of full scale) whose delivered thrust is the fraction `h`: what the
    autopilot's hover-thrust estimate converges to (PX4 MPC_THR_HOVER, ArduPilot MOT_THST_HOVER), curve
    included.  Inverts the real curve, then applies the compensation the autopilot inverts."""
    c = h if curve == 0.0 else (-(1.0 - curve) + math.sqrt((1.0 - curve) ** 2 + 4.0 * curve * h)) / (2.0 * curve)
    return (1.0 - comp) * c + comp * c * c


@njit(refcount=False)
def motors(u1_sp, tau_sp, gains):
    """(u1, tau) the motors deliver for a demand, before their lag (the mixer and the thrust curve)."""
    curve = gains[AP_CURVE]
    comp = gains[AP_CURVE_COMP]
    if curve == 0.0 and comp == 0.0:
        return u1_sp, tau_sp
    u1_max = gains[AP_U1_MAX]
    tau_max = gains[AP_TAU_MAX]
    t = u1_sp / u1_max
    r = 0.5 * tau_sp / tau_max
    front = _motor_thrust(t + r, curve, comp)
    back = _motor_thrust(t - r, curve, comp)
    return 0.5 * u1_max * (front + back), tau_max * (front - back)


@njit(refcount=False)
def _lag(u1_d, tau_d, gains, mem, dt):
    tc = gains[AP_MOTOR_TC]
    k = 1.0 - math.exp(-dt / tc) if tc > 0.0 else 1.0  # exact first-order step for inputs held over dt
    mem[AM_TAU] += k * (tau_d - mem[AM_TAU])
    mem[AM_U1] += k * (u1_d - mem[AM_U1])
    return mem[AM_U1], mem[AM_TAU]


@njit(refcount=False)
def _shaped_rate(e, b, gains):
    """The attitude loop of one axis: the sqrt controller of the angle error `e` plus the feedforward `b`."""
    kp = gains[AP_ATT_P]
    acc = gains[AP_ACCEL_MAX]
    lin = acc / (kp * kp) if acc > 0.0 else 0.0
    if acc > 0.0 and abs(e) > lin:
        return math.copysign(math.sqrt(2.0 * acc * (abs(e) - 0.5 * lin)), e) + b
    return kp * e + b


@njit(refcount=False)
def _rate_limited(q_sp, mode, gains):
    """The rate limit: PX4's MC_*RATE_MAX bounds its attitude loop's output only (an offboard rate setpoint goes to
    MulticopterRateControl as it comes); ArduCopter's ATC_RATE_*_MAX bounds every rate target."""
    rate_max = gains[AP_RATE_MAX]
    if rate_max > 0.0 and (mode == ATTITUDE or gains[AP_PERSONALITY] == ARDUCOPTER):
        if q_sp > rate_max:
            q_sp = rate_max
        elif q_sp < -rate_max:
            q_sp = -rate_max
    return q_sp


@njit(refcount=False)
def _rate_setpoint(s, mode, a, b, gains):
    q_sp = _shaped_rate(a - s[4], b, gains) if mode == ATTITUDE else a
    return _rate_limited(q_sp, mode, gains)


@njit(refcount=False)
def _px4_rate(q_sp, q, gains, mem, dt):
    e = q_sp - q
    q_dot = (q - mem[AM_Q_PREV]) / dt  # D on the measured rate, as PX4 (no setpoint kick)
    mem[AM_Q_PREV] = q
    u = gains[AP_RATE_P] * e + mem[AM_INT] - gains[AP_RATE_D] * q_dot
    if u > 1.0:
        u = 1.0
    elif u < -1.0:
        u = -1.0
    else:  # the integrator runs while the output is not saturated (PX4's anti-windup)
        mem[AM_INT] += gains[AP_RATE_I] * e * dt
        lim = gains[AP_INT_LIM]
        if mem[AM_INT] > lim:
            mem[AM_INT] = lim
        elif mem[AM_INT] < -lim:
            mem[AM_INT] = -lim
    return u


@njit(refcount=False)
def _arducopter_rate(q_sp, q, gains, mem, dt, reset):
    if reset:  # AC_PID's filter reset: the filters start on the values they receive
        mem[AM_TARGET] = q_sp
        mem[AM_ERR] = q_sp - q
        mem[AM_DERIV] = 0.0
    else:
        mem[AM_TARGET] += _alpha(dt, gains[AP_FLTT]) * (q_sp - mem[AM_TARGET])
        err_last = mem[AM_ERR]
        mem[AM_ERR] += _alpha(dt, gains[AP_FLTE]) * (mem[AM_TARGET] - q - mem[AM_ERR])
        mem[AM_DERIV] += _alpha(dt, gains[AP_FLTD]) * ((mem[AM_ERR] - err_last) / dt - mem[AM_DERIV])
    e = mem[AM_ERR]
    i = mem[AM_INT]
    # update_i: while the motors saturate, the integrator may shrink but not grow
    if mem[AM_LIMIT] == 0.0 or (i > 0.0 and e < 0.0) or (i < 0.0 and e > 0.0):
        i += gains[AP_RATE_I] * e * dt
        imax = gains[AP_INT_LIM]
        if i > imax:
            i = imax
        elif i < -imax:
            i = -imax
        mem[AM_INT] = i
    u = gains[AP_RATE_P] * e + i + gains[AP_RATE_D] * mem[AM_DERIV]
    mem[AM_LIMIT] = 1.0 if abs(u) >= 1.0 else 0.0
    if u > 1.0:
        u = 1.0
    elif u < -1.0:
        u = -1.0
    return u


@njit(refcount=False)
def inner_step(s, mode, a, b, u1_sp, gains, mem, dt):
    """(u1, tau) the motors deliver over the next plant step of `dt` for a RATE or ATTITUDE request.

    ATTITUDE: pitch `a` [rad] with rate feedforward `b` [rad/s]; RATE: pitch rate `a` [rad/s]; thrust `u1_sp`.
    """
    first = mem[AM_INIT] == 0.0
    reset = first or mem[AM_RESET] != 0.0
    if reset:
        mem[AM_RESET] = 0.0
        mem[AM_Q_PREV] = s[5]
        if not first:  # back from DIRECT: the loops start again from rest
            mem[AM_INT] = 0.0
            mem[AM_LIMIT] = 0.0
    q_sp = _rate_setpoint(s, mode, a, b, gains)
    if gains[AP_PERSONALITY] == ARDUCOPTER:
        u = _arducopter_rate(q_sp, s[5], gains, mem, dt, reset)
    else:
        u = _px4_rate(q_sp, s[5], gains, mem, dt)
    u1_d, tau_d = motors(u1_sp, gains[AP_TORQUE] * u, gains)
    if first:
        mem[AM_INIT] = 1.0
        mem[AM_U1] = u1_d  # spun up: the motors start at the first thrust asked
    return _lag(u1_d, tau_d, gains, mem, dt)


@njit
def advance(s, mode, a, b, u1_cmd, fx, fz, tq, p, dt, n, u1_max, tau_max, gains, mem, out):
    """Integrate `n` plant steps under one request; out = (u1 applied, mean tau applied).

    DIRECT: thrust `u1_cmd`, torque `a`, through the motors only; RATE, ATTITUDE: as `inner_step`.
    """
    u1_d, tau_d = 0.0, 0.0
    if mode == DIRECT:
        mem[AM_RESET] = 1.0
        u1, tau = clamp_inputs(u1_cmd, a, u1_max, tau_max)
        if gains[AP_MOTOR_TC] == 0.0 and gains[AP_CURVE] == 0.0 and gains[AP_CURVE_COMP] == 0.0:
            rk4_steps(s, u1, tau, fx, fz, tq, p, dt, n)
            out[0] = u1
            out[1] = tau
            return
        u1_d, tau_d = motors(u1, tau, gains)
        if mem[AM_INIT] == 0.0:
            mem[AM_INIT] = 1.0
            mem[AM_U1] = u1_d
            mem[AM_TAU] = tau_d
    acc = 0.0
    u1 = 0.0
    for _ in range(n):
        if mode == DIRECT:
            u1_m, tau_m = _lag(u1_d, tau_d, gains, mem, dt)
        else:
            u1_m, tau_m = inner_step(s, mode, a, b, u1_cmd, gains, mem, dt)
        u1, tau = clamp_inputs(u1_m, tau_m, u1_max, tau_max)
        rk4_steps(s, u1, tau, fx, fz, tq, p, dt, 1)
        acc += tau
    out[0] = u1
    out[1] = acc / n


# --- the 3D world: roll, pitch and yaw -----------------------------------------------------------------------------
# The 3D kernel keeps one row of the planar layouts per FRD axis (roll, pitch, yaw): gains3 is (3, AP_SIZE), mem3
# (3, AM_SIZE); the per-axis loops are the planar ones run on each row.  Row 0 also holds the shared state
# (AM_INIT, AM_RESET, the motors' thrust AM_U1); the motors' settings are read from row 1.
AXES = 3
# A 3D request: the attitude quaternion (FRD to NED), three body rates or torques, the thrust.
C3_Q, C3_AXES, C3_U1 = 0, 4, 7
C3_SIZE = 8


def gains3d(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray, yaw_weight: float = 1.0) -> np.ndarray:
    """The 3D kernel's gains: the planar gains of each axis (`px4_gains`, `arducopter_gains` on that axis'
    inertia, `with_thrust_curve` with that axis' torque limit).

    PX4's MC_YAW_WEIGHT `yaw_weight` in (0, 1]: the yaw row's attitude P is divided by it, as PX4's
    AttitudeControl::setProportionalGain does, so MC_YAW_P stays the yaw gain.  ArduCopter: leave it 1.
    """
    if not 0.0 < yaw_weight <= 1.0:
        raise ValueError(f"yaw weight {yaw_weight:g} outside (0, 1]")
    g = np.array([roll, pitch, yaw], dtype=np.float64)
    g[:, AP_YAW_WEIGHT] = yaw_weight
    g[2, AP_ATT_P] /= yaw_weight
    return g


@njit
def _qmul(aw, ax, ay, az, bw, bx, by, bz):
    """Hamilton product a (x) b of (w, x, y, z) quaternions."""
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


@njit
def _body_z(w, x, y, z):
    """Body z (FRD down) in NED: the third column of R(q), q a unit quaternion."""
    return 2.0 * (x * z + w * y), 2.0 * (y * z - w * x), w * w - x * x - y * y + z * z


@njit
def _rotation_vector(w, x, y, z):
    """Axis times angle of a unit quaternion's rotation, the short way round (ArduPilot's to_axis_angle)."""
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    k = 2.0 / w if n == 0.0 else 2.0 * math.atan2(n, w) / n
    return k * x, k * y, k * z


@njit
def _attitude_error(s, cmd, gains3):
    """The body-frame attitude error (rotation vector, FRD [rad]) from the state's attitude to the
    requested one, split as the personality does into the tilt and the heading.

    Both first take the reduced (tilt-only) target: the current attitude turned, in NED, so that its thrust axis
    is the target's (PX4 AttitudeControl::update, ArduPilot thrust_heading_rotation_angles).  PX4 then turns that
    by MC_YAW_WEIGHT times the remaining heading rotation and takes the error to it whole; ArduCopter takes the
    tilt correction for roll and pitch and the heading angle for yaw.  Where PX4 uses 2 sin(angle / 2) times the
    axis, this uses the angle (as ArduPilot): the same to third order, and in the plane exactly the planar loop's
    pitch error.
    """
    qw, qx, qy, qz = s[6], s[7], s[8], s[9]
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
    dw, dx, dy, dz = cmd[C3_Q], cmd[C3_Q + 1], cmd[C3_Q + 2], cmd[C3_Q + 3]
    n = math.sqrt(dw * dw + dx * dx + dy * dy + dz * dz)
    dw, dx, dy, dz = dw / n, dx / n, dy / n, dz / n
    zn, ze, zd = _body_z(qw, qx, qy, qz)
    tn, te, td = _body_z(dw, dx, dy, dz)
    # The shortest rotation (NED) of the thrust axis onto the target's: (1 + cos, sin axis), normalized.
    rw = 1.0 + zn * tn + ze * te + zd * td
    rx, ry, rz = ze * td - zd * te, zd * tn - zn * td, zn * te - ze * tn
    rn = math.sqrt(rw * rw + rx * rx + ry * ry + rz * rz)
    if rn < 1e-12 or abs(rx / rn) > 1.0 - 1e-5 or abs(ry / rn) > 1.0 - 1e-5:
        # Thrust axes (nearly) opposite: PX4's corner case, the full target.
        aw, ax, ay, az = dw, dx, dy, dz
    else:
        aw, ax, ay, az = _qmul(rw / rn, rx / rn, ry / rn, rz / rn, qw, qx, qy, qz)
    # The heading rotation left: reduced^-1 (x) target, about the target's thrust axis.
    hw, hx, hy, hz = _qmul(aw, -ax, -ay, -az, dw, dx, dy, dz)
    if hw < 0.0:
        hw, hx, hy, hz = -hw, -hx, -hy, -hz
    if gains3[0, AP_PERSONALITY] == ARDUCOPTER:
        tw, tx, ty, tz = _qmul(qw, -qx, -qy, -qz, aw, ax, ay, az)
        e_x, e_y, _ = _rotation_vector(tw, tx, ty, tz)
        return e_x, e_y, _rotation_vector(hw, hx, hy, hz)[2]
    w = gains3[2, AP_YAW_WEIGHT]
    hw = min(1.0, max(-1.0, hw))
    hz = min(1.0, max(-1.0, hz))
    fw, fx, fy, fz = _qmul(aw, ax, ay, az, math.cos(w * math.acos(hw)), 0.0, 0.0, math.sin(w * math.asin(hz)))
    ew, ex, ey, ez = _qmul(qw, -qx, -qy, -qz, fw, fx, fy, fz)
    return _rotation_vector(ew, ex, ey, ez)


@njit
def motors3d(u1_sp, tx, ty, tz, gains3):
    """(u1, tau_x, tau_y, tau_z) four motors in an X deliver for a demand, before their lag.

    Each motor's fraction is ``t +- rx +- ry +- rz`` (r = tau / (2 tau_max) per axis), through the same curve and
    compensation as the planar pair; restricted to the plane the two front motors are the planar front one, the
    two back ones its back one.
    """
    g = gains3[1]
    curve = g[AP_CURVE]
    comp = g[AP_CURVE_COMP]
    if curve == 0.0 and comp == 0.0:
        return u1_sp, tx, ty, tz
    u1_max = g[AP_U1_MAX]
    t = u1_sp / u1_max
    rx = 0.5 * tx / gains3[0, AP_TAU_MAX]
    ry = 0.5 * ty / gains3[1, AP_TAU_MAX]
    rz = 0.5 * tz / gains3[2, AP_TAU_MAX]
    fr = _motor_thrust(t - rx + ry + rz, curve, comp)  # front right
    bl = _motor_thrust(t + rx - ry + rz, curve, comp)  # back left
    fl = _motor_thrust(t + rx + ry - rz, curve, comp)  # front left
    br = _motor_thrust(t - rx - ry - rz, curve, comp)  # back right
    return (0.25 * u1_max * (fr + bl + fl + br), 0.5 * gains3[0, AP_TAU_MAX] * (bl + fl - fr - br),
            0.5 * gains3[1, AP_TAU_MAX] * (fr + fl - bl - br), 0.5 * gains3[2, AP_TAU_MAX] * (fr + bl - fl - br))


@njit
def _lag3d(u1_d, tx, ty, tz, gains3, mem3, dt):
    tc = gains3[1, AP_MOTOR_TC]
    k = 1.0 - math.exp(-dt / tc) if tc > 0.0 else 1.0  # exact first-order step for inputs held over dt
    mem3[0, AM_U1] += k * (u1_d - mem3[0, AM_U1])
    mem3[0, AM_TAU] += k * (tx - mem3[0, AM_TAU])
    mem3[1, AM_TAU] += k * (ty - mem3[1, AM_TAU])
    mem3[2, AM_TAU] += k * (tz - mem3[2, AM_TAU])
    return mem3[0, AM_U1], mem3[0, AM_TAU], mem3[1, AM_TAU], mem3[2, AM_TAU]


@njit
def _axis_torque(s, mode, cmd, gains3, mem3, dt, reset, k, e):
    """The torque demand of axis `k` [N m]: its attitude loop on the error `e` (ATTITUDE) or the requested rate,
    the rate limit, then its rate loop."""
    g = gains3[k]
    r_sp = _shaped_rate(e, cmd[C3_AXES + k], g) if mode == ATTITUDE else cmd[C3_AXES + k]
    r_sp = _rate_limited(r_sp, mode, g)
    if g[AP_PERSONALITY] == ARDUCOPTER:
        u = _arducopter_rate(r_sp, s[10 + k], g, mem3[k], dt, reset)
    else:
        u = _px4_rate(r_sp, s[10 + k], g, mem3[k], dt)
    return g[AP_TORQUE] * u


@njit
def inner_step3d(s, mode, cmd, gains3, mem3, dt):
    """(u1, tau_x, tau_y, tau_z) the motors deliver over the next plant step of `dt` for a RATE or ATTITUDE
    request `cmd` (layout C3_*): ATTITUDE the quaternion with body-rate feedforward, RATE the body rates
    [rad/s]; the thrust [N] in both.  `s` is the 3D state (`slungload.plant3d`)."""
    m0 = mem3[0]
    first = m0[AM_INIT] == 0.0
    reset = first or m0[AM_RESET] != 0.0
    if reset:
        m0[AM_RESET] = 0.0
        for k in range(AXES):
            mem3[k, AM_Q_PREV] = s[10 + k]
            if not first:  # back from DIRECT: the loops start again from rest
                mem3[k, AM_INT] = 0.0
                mem3[k, AM_LIMIT] = 0.0
    e_x, e_y, e_z = _attitude_error(s, cmd, gains3) if mode == ATTITUDE else (0.0, 0.0, 0.0)
    tau_x = _axis_torque(s, mode, cmd, gains3, mem3, dt, reset, 0, e_x)
    tau_y = _axis_torque(s, mode, cmd, gains3, mem3, dt, reset, 1, e_y)
    tau_z = _axis_torque(s, mode, cmd, gains3, mem3, dt, reset, 2, e_z)
    u1_d, tx, ty, tz = motors3d(cmd[C3_U1], tau_x, tau_y, tau_z, gains3)
    if first:
        m0[AM_INIT] = 1.0
        m0[AM_U1] = u1_d  # spun up: the motors start at the first thrust asked
    return _lag3d(u1_d, tx, ty, tz, gains3, mem3, dt)


@njit
def _clamp3(u1, tx, ty, tz, u1_max, tau_max):
    """The plant's actuator limits per channel (`clamp_inputs` on each); non-finite inputs become all 0."""
    if not (math.isfinite(u1) and math.isfinite(tx) and math.isfinite(ty) and math.isfinite(tz)):
        return 0.0, 0.0, 0.0, 0.0
    u1, tx = clamp_inputs(u1, tx, u1_max, tau_max[0])
    ty = min(tau_max[1], max(-tau_max[1], ty))
    tz = min(tau_max[2], max(-tau_max[2], tz))
    return u1, tx, ty, tz


@njit
def advance3d(s, mode, cmd, u_ext, p, dt, n, u1_max, tau_max, gains3, mem3, work, u, out):
    """Integrate `n` steps of `slungload.plant3d` under one request; returns the least cable tension [N] seen.

    `cmd` (layout C3_*): DIRECT the body torques FRD [N m] and thrust through the motors only; RATE, ATTITUDE as
    `inner_step3d`.  `u_ext`: the plant's input array (`plant3d.inputs`) with the disturbances (its thrust is
    ignored; the torques are added to the motors').  `u` (N_INPUT,) is scratch, `work` (5, 19);
    out = (u1 applied, mean tau_x, tau_y, tau_z applied by the motors).
    """
    for i in range(u.shape[0]):
        u[i] = u_ext[i]
    m0 = mem3[0]
    u1_d, tx_d, ty_d, tz_d = 0.0, 0.0, 0.0, 0.0
    if mode == DIRECT:
        m0[AM_RESET] = 1.0
        u1, tx, ty, tz = _clamp3(cmd[C3_U1], cmd[C3_AXES], cmd[C3_AXES + 1], cmd[C3_AXES + 2], u1_max, tau_max)
        g = gains3[1]
        if g[AP_MOTOR_TC] == 0.0 and g[AP_CURVE] == 0.0 and g[AP_CURVE_COMP] == 0.0:
            u[U_THRUST] = u1
            u[U_TAU] += tx
            u[U_TAU + 1] += ty
            u[U_TAU + 2] += tz
            out[0], out[1], out[2], out[3] = u1, tx, ty, tz
            return rk4_steps3d(s, u, p, dt, n, work)
        u1_d, tx_d, ty_d, tz_d = motors3d(u1, tx, ty, tz, gains3)
        if m0[AM_INIT] == 0.0:
            m0[AM_INIT] = 1.0
            m0[AM_U1] = u1_d
            mem3[0, AM_TAU], mem3[1, AM_TAU], mem3[2, AM_TAU] = tx_d, ty_d, tz_d
    acc_x, acc_y, acc_z = 0.0, 0.0, 0.0
    u1 = 0.0
    t_min = math.inf
    for _ in range(n):
        if mode == DIRECT:
            l1, lx, ly, lz = _lag3d(u1_d, tx_d, ty_d, tz_d, gains3, mem3, dt)
        else:
            l1, lx, ly, lz = inner_step3d(s, mode, cmd, gains3, mem3, dt)
        u1, tx, ty, tz = _clamp3(l1, lx, ly, lz, u1_max, tau_max)
        u[U_THRUST] = u1
        u[U_TAU] = u_ext[U_TAU] + tx
        u[U_TAU + 1] = u_ext[U_TAU + 1] + ty
        u[U_TAU + 2] = u_ext[U_TAU + 2] + tz
        t_min = min(t_min, rk4_steps3d(s, u, p, dt, 1, work))
        acc_x += tx
        acc_y += ty
        acc_z += tz
    out[0], out[1], out[2], out[3] = u1, acc_x / n, acc_y / n, acc_z / n
    return t_min


@njit(refcount=False)
def link_send(buf, head, count, arrival, theta_sp, q_ff, u1_sp):
    """Queue a command arriving at plant step `arrival` (not before the previous one); returns the new count."""
    cap = buf.shape[0]
    if count == cap:  # full: a real link would have dropped the oldest; so does this one
        head = (head + 1) % cap
        count -= 1
    row = buf[(head + count) % cap]
    row[LINK_ARRIVAL] = arrival
    row[LINK_THETA] = theta_sp
    row[LINK_Q] = q_ff
    row[LINK_U1] = u1_sp
    return head, count + 1


@njit(refcount=False)
def link_receive(buf, head, count, now, held):
    """Take every command arrived by plant step `now` into `held` (theta_sp, q_ff, u1_sp); returns (head, count)."""
    cap = buf.shape[0]
    while count > 0 and buf[head, LINK_ARRIVAL] <= now:
        held[0] = buf[head, LINK_THETA]
        held[1] = buf[head, LINK_Q]
        held[2] = buf[head, LINK_U1]
        head = (head + 1) % cap
        count -= 1
    return head, count


def arrivals(n_commands: int, steps_per_command: int, delay_steps: int, jitter_steps: int = 0,
             seed: int = 0) -> np.ndarray:
    """Plant step at which each command arrives: sent at k * steps_per_command, delayed, jittered, in order."""
    sent = np.arange(n_commands, dtype=np.int64) * steps_per_command
    extra = np.random.default_rng(seed).integers(0, jitter_steps + 1, n_commands) if jitter_steps else 0
    return np.maximum.accumulate(sent + delay_steps + extra).astype(np.float64)
