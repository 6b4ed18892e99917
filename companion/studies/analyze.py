"""`companion analyze`: stability margins of the linearized closed loop of each controller at a config.

The loop analysed is the offline simulator's, linearized at hover: one controller period, in which the
controller kernel runs once and the plant (with PX4's inner loops for an attitude-level controller) steps
`n_sub` times, with the commands delayed by `d` plant steps, is a map of a state vector (plant, controller
memory, autopilot memory, commands in flight). Central differences of that map around hover give the
discrete-time linear system; no model is rewritten here, so what is analysed is what flies.

* gain, phase and delay margins with the loop broken at the plant input (the torque on the vehicle),
  from the frequency response on the unit circle;
* the largest command delay with every closed-loop eigenvalue inside the unit circle (the delay is exact:
  whole plant steps of commands in flight), found by bisection;
* for a loop through the autopilot's loops, the range of their bandwidth (`autopilot_loops.scaled`) that
  stays stable at the configured delay.

`setpoint` is the adapter the commands go through (companion/mavlink/adapters.py), with the same arithmetic:
``actuator`` the torque-level law's (u1, tau) straight to the plant; ``attitude`` a pitch setpoint with
rate feedforward into the autopilot's attitude P and rate PID (the cascade's own output; a torque-level
law's torque through the modelled loops); ``rates`` a pitch-rate command into the rate PID, the attitude
loop closed by the companion across the link (the cascade: ``w_a (theta_sp - theta) + q_ff``; a torque-level
law: ``thetad + tau / (I w_r)``).  The model gains w_a, w_r are `[mavlink] attitude_loop_bandwidth`
(default the autopilot's MC_PITCH_P of `[simulation.px4]`) and `rate_loop_bandwidth`.

numpy only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from slungload import autopilot_loops as ap
from slungload.errors import ConfigError
from slungload.plant import clamp_inputs, rk4_steps
from slungload.references import REF_F, REF_SIZE, REF_Z

from companion.controllers import cascade, lqr, sliding
from companion.studies.simulate import px4_gains, require_planar
from companion.controllers.base import MEM_INIT, MEM_T_PREV, OUT_Q_SP, OUT_SIZE, OUT_TAU, OUT_THETA_SP, OUT_U1, \
    WORK_SIZE

# The memory slots of each kernel that are dynamic states (the others are flags and bookkeeping).
MEM_STATES = {
    sliding.sliding_mode_kernel: (sliding.MEM_INT_Z, sliding.MEM_INT_F, sliding.MEM_U1, sliding.MEM_OBS_W,
                                  sliding.MEM_OBS_D),  # no super-twisting integrals: that law is not analysed
    lqr.lqr_kernel: (lqr.MEM_INT_F, lqr.MEM_INT_Z),
    cascade.cascade_kernel: (cascade.MEM_INT_F, cascade.MEM_INT_Z),
}
AP_STATES = (ap.AM_INT, ap.AM_Q_PREV, ap.AM_TAU, ap.AM_U1)
THRUST, TAU = 0, 1  # the plant inputs where the loop is broken
CHANNELS = {"thrust": THRUST, "torque": TAU}
T_NOMINAL = 1.0  # the time handed to the kernel; only differences of time matter to it
MAX_DELAY_S = 0.2  # searched up to: far beyond any link a real autopilot has
MIN_SCALE, MAX_SCALE = 0.05, 20.0  # inner-loop bandwidth factors searched


# ------------------------------------------------------------------------------------ margins of a response

@dataclass(frozen=True)
class Margins:
    gain_margin: float  # factor the loop gain may rise by (inf when no phase crossover has |L| < 1)
    phase_crossover: float  # [rad/s] where the gain margin is read
    gain_margin_down: float  # factor it may fall to (0 when no phase crossover has |L| > 1): conditional stability
    phase_margin: float  # [deg] (inf when |L| never crosses 1)
    gain_crossover: float  # [rad/s] where the phase margin is read
    delay_margin: float  # [s] extra delay at the loop break that makes it unstable: min over crossovers PM / w


def margins(w: np.ndarray, L: np.ndarray) -> Margins:
    """Margins of the loop transfer `L` (negative feedback: closed loop 1 / (1 + L)) sampled at frequencies `w`.

    Crossings are located by linear interpolation between samples (the grid must resolve them).
    """
    mag = np.abs(L)
    phase = np.unwrap(np.angle(L))
    gm, w_pc, gm_down = math.inf, math.nan, 0.0
    # Phase crossovers: phase = -180 deg (mod 360).
    k = np.floor((phase + math.pi) / (2 * math.pi))
    for i in np.nonzero(np.diff(k))[0]:
        target = (max(k[i], k[i + 1])) * 2 * math.pi - math.pi
        f = (target - phase[i]) / (phase[i + 1] - phase[i])
        factor = 1.0 / (mag[i] + f * (mag[i + 1] - mag[i]))
        if factor > 1.0 and factor < gm:
            gm, w_pc = factor, w[i] + f * (w[i + 1] - w[i])
        elif factor <= 1.0:
            gm_down = max(gm_down, factor)
    pm, w_gc, dm = math.inf, math.nan, math.inf
    above = mag >= 1.0
    for i in np.nonzero(above[:-1] != above[1:])[0]:
        f = (1.0 - mag[i]) / (mag[i + 1] - mag[i])
        wc = w[i] + f * (w[i + 1] - w[i])
        ph = phase[i] + f * (phase[i + 1] - phase[i])
        margin = (ph + math.pi) % (2 * math.pi)  # radians above -180 degrees
        if math.degrees(margin) < pm:
            pm, w_gc = math.degrees(margin), wc
        dm = min(dm, margin / wc)
    return Margins(gm, w_pc, gm_down, pm, w_gc, dm)


# ------------------------------------------------------------------------------------ the loop, linearized

class Loop:
    """One controller period of the offline simulator's loop as a map of a flat state vector, at hover."""

    def __init__(self, scn, delay_steps: int, bandwidth_scale: float = 1.0, setpoint: str | None = None):
        self.ctrl = scn.build_controller()
        self.slots = MEM_STATES[self.ctrl.kernel]
        if self.ctrl.kernel is cascade.cascade_kernel and self.ctrl.cp[cascade.C_OBS] > 0.0:
            self.slots += (cascade.MEM_OBS + 1, cascade.MEM_OBS + 2)  # the swing observer's estimates
        self.attitude_level = self.ctrl.kernel is cascade.cascade_kernel
        self.setpoint = setpoint or default_setpoint(scn)
        self.attitude = self.setpoint != "actuator"  # through the autopilot's loops
        ms = scn.settings["mavlink"]
        self.w_a = ms.attitude_loop_bandwidth or scn.config.simulation.px4.mc_pitch_p
        self.w_r = ms.rate_loop_bandwidth
        self.I = scn.model.I_theta
        self.n_sub = int(round(scn.plant_rate_hz / scn.controller.rate_hz))
        self.dt_ctrl = 1.0 / scn.controller.rate_hz
        self.dt = 1.0 / scn.plant_rate_hz
        self.d = int(delay_steps)
        self.p_plant = scn.plant.as_array()
        self.u1_max, self.tau_max = scn.plant_limits.u1_max, scn.plant_limits.tau_max
        self.gains = px4_gains(scn, bandwidth_scale)
        self.nc = 3 if self.attitude else 2  # (theta_sp, q_ff, u1) or (u1, tau)
        self.m = -(-self.d // self.n_sub) + 1  # commands that can be in effect or in flight
        r0 = scn.reference.sample(0.0)
        self.ref = np.zeros(REF_SIZE)
        self.ref[REF_F], self.ref[REF_Z] = r0[REF_F], r0[REF_Z]
        hover = scn.model.total_mass * scn.model.g
        self.s0 = np.zeros(8)
        self.s0[0], self.s0[2] = r0[REF_F], r0[REF_Z]
        mem = np.zeros_like(self.ctrl.mem)
        mem[MEM_INIT] = 1.0
        if self.ctrl.kernel is sliding.sliding_mode_kernel:
            mem[sliding.MEM_U1], mem[sliding.MEM_INIT_U], mem[sliding.MEM_OBS_INIT] = hover, 1.0, 1.0
        if self.ctrl.kernel is cascade.cascade_kernel:
            mem[cascade.MEM_OBS] = 1.0  # the swing observer started
        self.mem0 = mem
        self.ap0 = np.zeros(ap.AM_SIZE)
        self.ap0[ap.AM_INIT], self.ap0[ap.AM_U1] = 1.0, hover
        c0 = np.array([0.0, 0.0, hover]) if self.attitude else np.array([hover, 0.0])
        self.x0 = np.concatenate([self.s0, mem[list(self.slots)], self.ap0[list(AP_STATES)] if self.attitude
                                  else [], np.tile(c0, self.m)])
        self._work, self._out = np.zeros(WORK_SIZE), np.zeros(OUT_SIZE)

    def step(self, X: np.ndarray, w: float | None = None, channel: int = TAU) -> tuple[np.ndarray, float]:
        """(X after one period, the mean of plant input `channel` (THRUST, TAU) the loop would apply); with `w`,
        the plant gets w on that input instead: the loop broken there."""
        ns = len(self.slots)
        s = X[:8].copy()
        mem = self.mem0.copy()
        mem[list(self.slots)] = X[8:8 + ns]
        mem[MEM_T_PREV] = T_NOMINAL - self.dt_ctrl
        i = 8 + ns
        apm = self.ap0.copy()
        if self.attitude:
            apm[list(AP_STATES)] = X[i:i + len(AP_STATES)]
            i += len(AP_STATES)
        H = X[i:].reshape(self.m, self.nc)
        self.ctrl.kernel(self.ctrl.cp, self.ctrl.p, mem, T_NOMINAL, s, self.ref, self._work, self._out)
        H = np.vstack([self.command(self._out, s), H[:-1]])
        mode = ap.RATE if self.setpoint == "rates" else ap.ATTITUDE
        y = 0.0
        for j in range(self.n_sub):
            c = H[-(-(self.d - j) // self.n_sub) if self.d > j else 0]  # the newest command arrived by step j
            if self.attitude:
                u1_m, tau_m = ap.inner_step(s, mode, c[0], c[1], c[2], self.gains, apm, self.dt)
                u1, tau = clamp_inputs(u1_m, tau_m, self.u1_max, self.tau_max)
            else:
                u1, tau = clamp_inputs(c[0], c[1], self.u1_max, self.tau_max)
            y += (tau if channel == TAU else u1) / self.n_sub
            if w is not None:
                u1, tau = (u1, w) if channel == TAU else (w, tau)
            rk4_steps(s, u1, tau, 0.0, 0.0, 0.0, self.p_plant, self.dt, 1)
        parts = [s, mem[list(self.slots)]] + ([apm[list(AP_STATES)]] if self.attitude else []) + [H.ravel()]
        return np.concatenate(parts), y

    def command(self, o: np.ndarray, s: np.ndarray) -> np.ndarray:
        """What the adapter sends for the kernel output `o` at state `s`: (u1, tau), or the autopilot's
        (a, b, u1) of `autopilot_loops.inner_step` (attitude: pitch, rate feedforward; rates: pitch rate)."""
        if not self.attitude:
            return np.array([o[OUT_U1], o[OUT_TAU]])
        if self.attitude_level:
            theta_sp, q_ff = o[OUT_THETA_SP], o[OUT_Q_SP]
            if self.setpoint == "rates":
                return np.array([self.w_a * (theta_sp - s[4]) + q_ff, 0.0, o[OUT_U1]])
            return np.array([theta_sp, q_ff, o[OUT_U1]])
        q_needed = s[5] + o[OUT_TAU] / (self.I * self.w_r)  # at hover the reference's pitch rate is 0
        if self.setpoint == "rates":
            return np.array([q_needed, 0.0, o[OUT_U1]])
        return np.array([s[4] + q_needed / self.w_a, 0.0, o[OUT_U1]])

    def linearize(self, channel: int | None = None):
        """(A, B, C, D) of the period map at hover; B, C, D for the loop broken at plant input `channel`.

        States that neither change nor act on anything (an integrator or observer switched off) are dropped:
        their eigenvalue 1 is not the loop's.
        """
        n = self.x0.size
        A = np.zeros((n, n))
        C = np.zeros(n)
        w0 = None if channel is None else self.step(self.x0, None, channel)[1]
        at = TAU if channel is None else channel
        for i in range(n):
            h = 1e-6 * max(1.0, abs(self.x0[i]))
            xp, xm = self.x0.copy(), self.x0.copy()
            xp[i] += h
            xm[i] -= h
            (fp, yp), (fm, ym) = self.step(xp, w0, at), self.step(xm, w0, at)
            A[:, i] = (fp - fm) / (2 * h)
            C[i] = (yp - ym) / (2 * h)
        idle = np.all(np.abs(A - np.eye(n)) < 1e-12, axis=0) & np.all(np.abs(A - np.eye(n)) < 1e-12, axis=1)
        keep = ~idle
        A, C = A[np.ix_(keep, keep)], C[keep]
        if channel is None:
            return A, None, None, None
        h = 1e-6 * max(1.0, abs(w0))
        (fp, yp), (fm, ym) = self.step(self.x0, w0 + h, channel), self.step(self.x0, w0 - h, channel)
        return A, ((fp - fm) / (2 * h))[keep], C, (yp - ym) / (2 * h)

    def stable(self) -> bool:
        return bool(np.max(np.abs(np.linalg.eigvals(self.linearize()[0]))) < 1.0)


def loop_margins(loop: Loop, channel: int, n_freq: int = 4000) -> Margins:
    """Margins at plant input `channel`: L(z) = -(C (zI - A)^-1 B + D) on z = exp(j w T), up to the Nyquist rate."""
    A, B, C, D = loop.linearize(channel)
    T = loop.dt_ctrl
    w = np.logspace(-2, math.log10(math.pi / T), n_freq)
    eye = np.eye(A.shape[0])
    L = np.array([-(C @ np.linalg.solve(np.exp(1j * wk * T) * eye - A, B) + D) for wk in w])
    return margins(w, L)


def largest_delay(scn, bandwidth_scale: float = 1.0, max_s: float = MAX_DELAY_S, setpoint: str | None = None) \
        -> float:
    """Largest command delay [s] (whole plant steps) with a stable linearized loop; 0 if unstable without."""
    hi = int(round(max_s * scn.plant_rate_hz))
    if not Loop(scn, 0, bandwidth_scale, setpoint).stable():
        return 0.0
    if Loop(scn, hi, bandwidth_scale, setpoint).stable():
        return max_s
    lo = 0
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if Loop(scn, mid, bandwidth_scale, setpoint).stable() else (lo, mid)
    return lo / scn.plant_rate_hz


def bandwidth_range(scn, delay_steps: int, lo: float = MIN_SCALE, hi: float = MAX_SCALE, tol: float = 0.01,
                    setpoint: str | None = None):
    """(lowest, highest) inner-loop bandwidth factor stable at `delay_steps`, by bisection from 1 (log scale)."""
    def edge(bound: float) -> float:
        if Loop(scn, delay_steps, bound, setpoint).stable():
            return bound
        good, bad = 0.0, math.log(bound)
        while abs(bad - good) > tol:
            mid = 0.5 * (good + bad)
            good, bad = (mid, bad) if Loop(scn, delay_steps, math.exp(mid), setpoint).stable() else (good, mid)
        return math.exp(good)

    if not Loop(scn, delay_steps, setpoint=setpoint).stable():
        return math.nan, math.nan
    return edge(lo), edge(hi)


# ------------------------------------------------------------------------------------------------ the command

LINEARIZABLE = ("cascade", "improved", "lqr")


def linearizable(scn) -> bool:
    """Whether the controller of `scn` is smooth at hover (a linear law, or sliding within a boundary layer)."""
    c = scn.controller
    if c.type not in LINEARIZABLE:
        return False
    return c.sliding is None or (c.sliding.altitude.switching == "boundary" and c.sliding.flat.switching == "boundary")


def default_setpoint(scn) -> str:
    """The config's setpoint; for the cascade, whose attitude an actuator setpoint cannot carry, `attitude`."""
    sp = scn.settings["mavlink"].setpoint
    return "attitude" if sp == "actuator" and scn.controller.type == "cascade" else sp


def check_setpoint(scn, setpoint: str) -> None:
    if setpoint == "actuator" and scn.controller.type == "cascade":
        raise ConfigError("--setpoint", "the cascade outputs an attitude: analyze it through attitude or rates")
    if setpoint != "actuator" and scn.controller.type != "cascade" and not scn.settings["mavlink"].rate_loop_bandwidth:
        raise ConfigError("mavlink.rate_loop_bandwidth", f"{scn.controller.type} through {setpoint} setpoints "
                                                         "inverts a model of the autopilot's rate loop: give its "
                                                         "bandwidth [rad/s]")


def analyze(scn, setpoint: str | None = None) -> dict:
    """The numbers `companion analyze` prints for the controller of `scn` through `setpoint` (default the config's)."""
    require_planar(scn, "analyze")
    setpoint = setpoint or default_setpoint(scn)
    check_setpoint(scn, setpoint)
    delay = int(round(scn.config.simulation.delay_s * scn.plant_rate_hz))
    loop = Loop(scn, delay, setpoint=setpoint)
    out = {"controller": scn.controller.type, "setpoint": setpoint, "delay_s": delay / scn.plant_rate_hz,
           "stable": loop.stable()}
    out["margins"] = {name: loop_margins(loop, ch) for name, ch in CHANNELS.items()}
    out["largest_delay_s"] = largest_delay(scn, setpoint=setpoint)
    if loop.attitude:
        out["bandwidth_range"] = bandwidth_range(scn, delay, setpoint=setpoint)
    return out


def _db(factor: float) -> str:
    return "inf" if math.isinf(factor) else "-inf" if factor == 0.0 else f"{20 * math.log10(factor):+.1f} dB"


def _bound(value: float, bound: float, text: str) -> str:
    return (">= " if value >= bound else "") + text


def print_analysis(r: dict) -> None:
    print(f"{r['controller']} through {r['setpoint']} setpoints: linearized at hover, command delay "
          f"{1e3 * r['delay_s']:g} ms, "
          f"{'stable' if r['stable'] else 'UNSTABLE'}")
    for name, m in r["margins"].items():
        print(f"  loop broken at the plant {name}: gain margin {_db(m.gain_margin)} ({_db(m.gain_margin_down)} "
              f"down), phase margin {m.phase_margin:.1f} deg at {m.gain_crossover:.2f} rad/s, delay margin "
              f"{1e3 * m.delay_margin:.1f} ms")
    d = r["largest_delay_s"]
    print(f"  largest command delay it tolerates: {_bound(d, MAX_DELAY_S, f'{1e3 * d:.1f} ms')}")
    if "bandwidth_range" in r:
        lo, hi = r["bandwidth_range"]
        print(f"  inner-loop bandwidth it tolerates at this delay: x{lo:.2f} .. "
              f"{_bound(hi, MAX_SCALE, f'x{hi:.2f}')} of PX4's defaults")


def cmd_analyze(args) -> int:
    from companion import config

    scn = config.load(args.config, args.controller, args.overrides)
    if not linearizable(scn):
        raise ConfigError("controller.type", f"{scn.controller.type} switches with sign() or super-twisting: it has "
                                             f"no linearization; analyze a linear or boundary-layer law "
                                             f"({', '.join(LINEARIZABLE)})")
    print_analysis(analyze(scn, args.setpoint))
    if args.controller is None:
        # Each other controller the config can fly, through the same setpoint where it can take it.
        for name in LINEARIZABLE:
            if name == scn.controller.type:
                continue
            try:
                other = config.load(args.config, name, args.overrides)
                if not linearizable(other):
                    raise ConfigError("controller.type", "switches with sign(): no linearization")
                r = analyze(other, args.setpoint)
            except ConfigError as exc:
                print(f"{name}: not analysed ({exc})")
                continue
            print_analysis(r)
    return 0


def add_parser(sub) -> None:
    from slungload.io.config import add_set_argument

    s = sub.add_parser("analyze", help="stability margins, delay and inner-loop bandwidth a controller tolerates")
    s.add_argument("--config", required=True, help="scenario: a shipped name or a TOML file")
    add_set_argument(s)
    s.add_argument("--controller", choices=LINEARIZABLE, help="only this controller (default: the config's, then "
                                                              "each other one the config can fly)")
    s.add_argument("--setpoint", choices=("actuator", "rates", "attitude"),
                   help="the adapter the commands go through (default mavlink.setpoint; attitude for the cascade "
                        "where that is actuator)")
    s.set_defaults(func=cmd_analyze)
