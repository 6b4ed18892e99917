"""The cascade in the 3D world: the planar cascade on each horizontal axis, one altitude law, and the yaw.

The 3D state is read as two planar channels (`slungload.frames.channels_from_state3d`): North, with the
thrust tilt toward North theta_n and the cable's North angle alpha_pn = atan2(-c_n, c_d), and East, with
theta_e and alpha_pe. On each channel the planar cascade's law (`companion.controllers.cascade`, with its
own flat output, gains and integral) asks for a tilt with its rate feedforward::

    theta_h_sp = alpha_ph + v4_h / K_U        thetad_h_ff = alphad_ph + v5_h / K_U        h = n, e

(`cascade.flat_axis`, the same code), with each axis' swing disturbance observer when `observer` > 0: it
takes up forces on the body and what the per-axis linear chain leaves out of the 3D dynamics.

The thrust direction is along (tan theta_n, tan theta_e, -1): each axis' horizontal thrust is the vertical
thrust times the tangent of its tilt, which is the planar structure (u1 sin theta = u1 cos theta tan theta)
on each axis, so the per-axis flat chains are the planar one to first order and exactly it in the plane.

Altitude: the planar law with the 3D thrust gain and free term (docs/control-design.md, "3D"), from the
vertical component of M v' = u1 t + M g e3 + T c with the tension T of the taut cable::

    z'' = g_z u1 + f_z
    g_z = ((M + m_c) (-t_d) + m_c c_d (c . t)) / (M (M + m_c))
    f_z = -g - m_c l |c'|^2 c_d / (M + m_c)
    u1  = (z_d'' - k0 e_z' - k1 e_z - k2 int e_z - f_z) / g_z

with t the measured thrust direction: when both axes tilt, g_z is the whole tilt's; in the plane it is the
planar g_z(theta, alpha) and f_z(alpha, alphad).

Tilt limit on the full tilt, atan(sqrt(tan^2 theta_n + tan^2 theta_e)) <= tilt_max: beyond it both
tangents are scaled down together (the thrust keeps its direction); an axis the limit changed holds its
setpoint still (no rate feedforward) and its integral (anti-windup per axis).

Yaw: the reference's (yaw_d, yawd_d) or, with `yaw_hold`, the yaw at the first update with no rate. The
attitude setpoint is `frames.attitude_from_tilt(theta_n_sp, theta_e_sp, yaw_sp)`, the body-rate feedforward
`frames.body_rates_from_tilt` of the setpoints and their feedforward rates.

Restricted to the plane (East at rest, yaw 0) the output is the planar cascade's u1, theta_sp, q_ff
(tests/test_cascade3d.py, 1e-12).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from slungload.frames import attitude_from_tilt_q, body_rates_from_tilt, channels_into, thrust_direction
from slungload.jit import njit
from slungload.params import P_G, P_L, P_M, P_MC, PhysicalParams
from slungload.references import REF3_FE, REF3_FN, REF3_YAW, REF3_Z

from companion.controllers.base import MEM_SAT
from companion.controllers.cascade import CC_F, CascadeSettings, flat_axis
from companion.controllers.kernels import SAT_U1, free_inputs, integrate, step_dt

# Layout of the output array.
OUT3_U1 = 0  # thrust [N]
OUT3_THETA_N_SP, OUT3_THETA_E_SP, OUT3_YAW_SP = 1, 2, 3  # tilt setpoints toward North and East, yaw [rad]
OUT3_THETAD_N_FF, OUT3_THETAD_E_FF, OUT3_YAWD_FF = 4, 5, 6  # their rate feedforward [rad/s]
OUT3_Q_SP = 7  # the attitude setpoint (w, x, y, z), body FRD to NED, at 7 .. 10
OUT3_RATE_FF = 11  # body-rate feedforward (p, q, r), FRD [rad/s], at 11 .. 13
OUT3_EFN, OUT3_EFE, OUT3_EZ = 14, 15, 16  # flat-output errors F_n - F_n_d, F_e - F_e_d, altitude error [m]
OUT3_SAT_U1, OUT3_TILT_SAT = 17, 18  # thrust clipped; the tilt limit acted
OUT3_SIZE = 19

# Layout of the parameter array.
C3_F = CC_F  # c0 .. c4 of the flat chains (both axes) at 0 .. 4, where `flat_axis` reads them
C3_Z = 5  # k0 .. k2 of the altitude PID at 5 .. 7
C3_U1_MAX, C3_TILT_MAX, C3_MAX_DT, C3_YAW_HOLD, C3_OBS, C3_FB_BW = 8, 9, 10, 11, 12, 13
CP3_SIZE = 14

# Memory: the shared slots (`companion.controllers.base`), then the integrals, the tilt-limit flags, the held yaw,
# and each axis' swing observer (three slots each).
MEM_INT_FN, MEM_INT_FE, MEM_INT_Z, MEM_SAT_N, MEM_SAT_E, MEM_YAW_INIT, MEM_YAW = 3, 4, 5, 6, 7, 8, 9
MEM_OBS_N, MEM_OBS_E = 10, 13
MEM_FB_INIT, MEM_FB = 16, 17  # the known force on the body, low-passed (North, East at 17, 18)
MEM3_SIZE = 19
# Scratch: the North and East channels, then a flag.
W_NORTH, W_EAST, W_FLAG = 0, 8, 16
WORK3_SIZE = 22
# Beyond this an axis' tilt is taken as this (tan is finite and of the right sign); tilt_max is below it.
TILT_CLIP = 1.5


@njit
def g_z3(tn, te, td, c_n, c_e, c_d, p):
    """The thrust's gain on z'' [1/kg] for the unit thrust direction t and the unit cable vector c (NED)."""
    M = p[P_M]
    mc = p[P_MC]
    return ((M + mc) * -td + mc * c_d * (c_n * tn + c_e * te + c_d * td)) / (M * (M + mc))


@njit
def f_z3(c_d, rate2, p):
    """The free term of z'' [m/s^2]: gravity and the swing's centripetal pull, rate2 = |c'|^2 [1/s^2]."""
    mc = p[P_MC]
    return -p[P_G] - mc * p[P_L] * rate2 * c_d / (p[P_M] + mc)


@njit(refcount=False)
def cascade3d_kernel(cp, p, mem, t, s3, ref, f_body, work, out):
    dt = step_dt(mem, t, cp[C3_MAX_DT])
    u1_free, _ = free_inputs(mem)
    north = work[W_NORTH:W_NORTH + 8]
    east = work[W_EAST:W_EAST + 8]
    yaw, _ = channels_into(s3, north, east)
    # Altitude, with the whole tilt's thrust gain.
    ez = north[2] - ref[REF3_Z]
    ezd = north[3] - ref[REF3_Z + 1]
    integrate(mem, MEM_INT_Z, ez, dt, u1_free)
    az = ref[REF3_Z + 2] - cp[C3_Z] * ezd - cp[C3_Z + 1] * ez - cp[C3_Z + 2] * mem[MEM_INT_Z]
    tn, te, td = thrust_direction(s3[6], s3[7], s3[8], s3[9])
    gz = g_z3(tn, te, td, s3[13], s3[14], s3[15], p)
    rate2 = s3[16] * s3[16] + s3[17] * s3[17] + s3[18] * s3[18]
    # Beyond ~90 degrees of tilt thrust cannot lift: ask for the limit rather than divide by ~0.
    u1 = (az - f_z3(s3[15], rate2, p)) / gz if gz > 1e-6 else cp[C3_U1_MAX]
    sat_u1 = 0.0
    if not (u1 >= 0.0):  # also catches nan
        u1 = 0.0
        sat_u1 = 1.0
    elif u1 > cp[C3_U1_MAX]:
        u1 = cp[C3_U1_MAX]
        sat_u1 = 1.0
    mem[MEM_SAT] = sat_u1 * SAT_U1  # the torque is the autopilot's: only u1 is clipped
    # The known force on the body, low-passed to what the attitude loop can follow: a tilt that cancelled each of its
    # steps at once would ask for more torque than the vehicle has.
    bw = cp[C3_FB_BW]
    if mem[MEM_FB_INIT] == 0.0:
        mem[MEM_FB] = f_body[0]
        mem[MEM_FB + 1] = f_body[1]
        mem[MEM_FB_INIT] = 1.0
    else:
        k = 1.0 - math.exp(-bw * dt)
        mem[MEM_FB] += k * (f_body[0] - mem[MEM_FB])
        mem[MEM_FB + 1] += k * (f_body[1] - mem[MEM_FB + 1])
    rate_n = bw * (f_body[0] - mem[MEM_FB])  # the low-pass's rate [N/s]
    rate_e = bw * (f_body[1] - mem[MEM_FB + 1])
    # Each horizontal axis, the planar flat law.
    flag = work[W_FLAG:W_FLAG + 6]
    wo = cp[C3_OBS]
    th_n, thd_n, e_n = flat_axis(cp, p, mem, MEM_INT_FN, MEM_SAT_N, MEM_OBS_N, wo, north, ref, REF3_FN, u1, dt, flag,
                                 mem[MEM_FB], rate_n)
    th_e, thd_e, e_e = flat_axis(cp, p, mem, MEM_INT_FE, MEM_SAT_E, MEM_OBS_E, wo, east, ref, REF3_FE, u1, dt, flag,
                                 mem[MEM_FB + 1], rate_e)
    # The tilt limit on the whole tilt; a non-finite axis asks for level on that axis.
    sat_n = 0.0
    sat_e = 0.0
    if not math.isfinite(th_n):
        th_n = 0.0
        sat_n = 1.0
    if not math.isfinite(th_e):
        th_e = 0.0
        sat_e = 1.0
    a = math.tan(max(-TILT_CLIP, min(TILT_CLIP, th_n)))
    b = math.tan(max(-TILT_CLIP, min(TILT_CLIP, th_e)))
    tilt = math.atan(math.sqrt(a * a + b * b))
    if tilt > cp[C3_TILT_MAX]:
        k = math.tan(cp[C3_TILT_MAX]) / math.sqrt(a * a + b * b)
        if a != 0.0:
            th_n = math.atan(k * a)
            sat_n = 1.0
        if b != 0.0:
            th_e = math.atan(k * b)
            sat_e = 1.0
    if sat_n != 0.0:
        thd_n = 0.0  # at the limit the setpoint holds still
    if sat_e != 0.0:
        thd_e = 0.0
    mem[MEM_SAT_N] = sat_n
    mem[MEM_SAT_E] = sat_e
    # Yaw: the reference, or held where it was at the first update.
    if cp[C3_YAW_HOLD] != 0.0:
        if mem[MEM_YAW_INIT] == 0.0:
            mem[MEM_YAW] = yaw
            mem[MEM_YAW_INIT] = 1.0
        yaw_sp = mem[MEM_YAW]
        yawd_ff = 0.0
    else:
        yaw_sp = ref[REF3_YAW]
        yawd_ff = ref[REF3_YAW + 1]
    out[OUT3_U1] = u1
    out[OUT3_THETA_N_SP] = th_n
    out[OUT3_THETA_E_SP] = th_e
    out[OUT3_YAW_SP] = yaw_sp
    out[OUT3_THETAD_N_FF] = thd_n
    out[OUT3_THETAD_E_FF] = thd_e
    out[OUT3_YAWD_FF] = yawd_ff
    qw, qx, qy, qz = attitude_from_tilt_q(th_n, th_e, yaw_sp)
    out[OUT3_Q_SP] = qw
    out[OUT3_Q_SP + 1] = qx
    out[OUT3_Q_SP + 2] = qy
    out[OUT3_Q_SP + 3] = qz
    wp, wq, wr = body_rates_from_tilt(th_n, th_e, yaw_sp, thd_n, thd_e, yawd_ff)
    out[OUT3_RATE_FF] = wp
    out[OUT3_RATE_FF + 1] = wq
    out[OUT3_RATE_FF + 2] = wr
    out[OUT3_EFN] = e_n
    out[OUT3_EFE] = e_e
    out[OUT3_EZ] = ez
    out[OUT3_SAT_U1] = sat_u1
    out[OUT3_TILT_SAT] = 1.0 if sat_n != 0.0 or sat_e != 0.0 else 0.0


@dataclass(frozen=True)
class Cascade3DSettings:
    cascade: CascadeSettings  # the planar cascade's gains, for both horizontal axes; tilt_max on the full tilt
    yaw_hold: bool = False  # hold the yaw of the first update instead of the yaw reference
    body_force: bool = False  # the flight feeds the swing estimator's force on the body forward (`compute`'s f_body)
    body_force_bandwidth: float = 5.0  # its low-pass [rad/s]


class Cascade3DController:
    """`compute(t, s3, ref3) -> out3`: the 3D state (`slungload.plant3d` layout), a `Reference3D` sample, the
    output in the OUT3_* layout (reused by the next call)."""

    name = "cascade"

    def __init__(self, settings: Cascade3DSettings, model: PhysicalParams, rate_hz: float, u1_max: float):
        c = settings.cascade
        cp = np.zeros(CP3_SIZE)
        cp[C3_F:C3_F + 5] = c.flat
        cp[C3_Z:C3_Z + 3] = c.altitude
        cp[C3_U1_MAX], cp[C3_TILT_MAX] = u1_max, c.tilt_max
        cp[C3_MAX_DT] = 10.0 / rate_hz  # integrate across a few missed periods, not across a pause
        cp[C3_YAW_HOLD] = float(settings.yaw_hold)
        cp[C3_OBS] = c.observer
        cp[C3_FB_BW] = settings.body_force_bandwidth
        self.kernel = cascade3d_kernel
        self.cp = cp
        self.settings = settings
        self.model = model
        self.p = model.as_array()
        self.rate_hz = float(rate_hz)
        self.u1_max = float(u1_max)
        self.mem = np.zeros(MEM3_SIZE)
        self._work = np.zeros(WORK3_SIZE)
        self._out = np.zeros(OUT3_SIZE)
        self._force = np.zeros(2)
        self._no_force = np.zeros(2)

    def reset(self) -> None:
        self.mem[:] = 0.0

    def compute(self, t: float, s3: np.ndarray, ref3: np.ndarray, f_body=None) -> np.ndarray:
        """`f_body`: a known (estimated) force on the body, North and East [N], the tilt cancels; None: none."""
        if f_body is None:
            fb = self._no_force
        else:
            fb = self._force
            fb[0], fb[1] = f_body
        self.kernel(self.cp, self.p, self.mem, float(t), s3, ref3, fb, self._work, self._out)
        return self._out
