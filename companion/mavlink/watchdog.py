"""The flight watchdog: everything the autopilot says, judged, and the verdict that ends a flight.

The session feeds it every HEARTBEAT (mode, armed, system_status), EXTENDED_SYS_STATE landed state,
whole STATUSTEXT and state sample (its autopilot time); the flight tells it the mode our DO_SET_MODE
was ACKed for (`engage`; a refused COMMAND_ACK is the verbs' `Refused`); the control loop feeds it each
state it is about to act on, the torque or attitude it commanded and its timing.  A check that fails *trips* a
`Verdict` (the first one wins); the loop sends nothing more from then on and `check()`, run inside
every `Session.pump`, raises it once, so it ends the flight through the mission's teardown with its
outcome and exit code (companion.mission.Outcome, docs/mavlink.md "Exit codes").

What is judged, and from when:

* always: crashed (a "crash" STATUSTEXT, system_status EMERGENCY, a tilt beyond `tilt_max_rad`, the
  ground hit faster than `touchdown_speed_max`), the autopilot's own failsafe (system_status CRITICAL,
  a "failsafe" STATUSTEXT), an implausible state (the `[watchdog]` envelope), the autopilot clock
  (backwards, a uint32 wrap, a jump ahead, a stall);
* while engaged (`engage(mode)` .. `disengage()`, i.e. flying the scenario): taken over (a heartbeat
  in another mode), disarmed or on the ground in flight (crashed), setpoints ignored (a refusal
  STATUSTEXT; the pitch response that does not follow the commanded torque over `response_window_s`;
  with attitude-level commands (the cascade, planar and 3D), the reported tilt off the tilt the commanded
  one should give through the autopilot's attitude loop by more than `attitude_error_max_rad` rms over
  `attitude_window_s`), pronounced only on a heartbeat that still shows the engaged mode, so that a
  takeover or a failsafe is never mistaken for it (or, found after the last one, which did, when the flight
  disengages: a flight over before the next heartbeat does not end as flown);
* real time, in the loop: degraded loop or link (missed periods, latency p99, message loss per
  `degraded_window_s`): a warning at the first bad window, the verdict after `degraded_windows`.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from slungload.io.dialect import mavlink
from slungload.params import P_I, P_L

from companion.mavlink.session import SessionError

UINT32_MS_HALF_S = 2 ** 31 * 1e-3  # a time_boot_ms that drops by more than half its range has wrapped
BACKWARDS_TOLERANCE_S = 0.5e-3  # the resolution of time_boot_ms
RESPONSE_BLOCKS = 20  # the response window is judged in this many blocks (a few ms of delay or chatter average out)
RESPONSE_CONFIDENCE = 4.0  # standard errors by which the fitted response gain must be below the bound
SETPOINT_MESSAGES = ("set_actuator_control_target", "set_attitude_target")
SETPOINT_WORDS = ("setpoint", "actuator group") + SETPOINT_MESSAGES


class Verdict(SessionError):
    """A flight ended by the watchdog.  `leave_to_autopilot`: no mode request afterwards (never fight the
    pilot, or an autopilot handling its own failsafe)."""

    leave_to_autopilot = False


class Crashed(Verdict):
    exit_code = 6


class AutopilotFailsafe(Verdict):
    exit_code = 7
    leave_to_autopilot = True


class TakenOver(Verdict):
    exit_code = 8
    leave_to_autopilot = True


class SetpointsIgnored(Verdict):
    exit_code = 9


class ImplausibleState(Verdict):
    exit_code = 10


class ClockAnomaly(Verdict):
    exit_code = 11


class Degraded(Verdict):
    exit_code = 12


class Watchdog:
    """`settings` is the scenario's `[watchdog]` (slungload.io.schema.WatchdogSettings), `model_p` the
    controller's model parameters (`PhysicalParams.as_array()`); `warn(text)` reports a warning;
    `link_counts()` returns the link's (messages lost, messages received) so far."""

    def __init__(self, settings, model_p, lockstep: bool, warn=lambda text: None, link_counts=lambda: (0, 0),
                 setpoint_message: str | None = None):
        self.s = settings
        # The message the flight streams: a refusal naming another one is about another stream (on the ground
        # in lockstep the companion keeps the clock running with setpoints that no mode there flies).
        self.setpoint_message = setpoint_message.lower() if setpoint_message else None
        self.I_theta = float(model_p[P_I])
        self.l = float(model_p[P_L])
        self.lockstep = lockstep
        self.warn = warn
        self.link_counts = link_counts
        self.verdict: Verdict | None = None
        self._raised = False
        self.engaged_mode: str | None = None
        self._mode: str | None = None  # the last heartbeat's
        self._heard_engaged = False  # a heartbeat has come since `engage`
        self._ignored: str | None = None  # evidence of ignored setpoints, awaiting a heartbeat in the engaged mode
        self._clock: dict = {}  # source -> [last t_ap, the largest t_ap - t_rx, t_rx when t_ap last advanced]
        self._prev: dict = {}  # channel -> (t_ap, state) of the last state judged
        self._response = _Response(settings.response_window_s)
        self._tilt_model: tuple[float, float] | None = None  # (attitude-loop bandwidth [1/s], delay [s])
        self._tilt: _TiltResponse | None = None
        self.attitude_ignored_at: float | None = None
        self._loop = _LoopWindow()
        self.missed_warned = False
        self.degraded_run = 0
        self.warnings: list[str] = []

    # --- the verdict -------------------------------------------------------------------------------------------
    @property
    def tripped(self) -> bool:
        return self.verdict is not None

    def trip(self, verdict: Verdict) -> None:
        if self.verdict is None:
            self.verdict = verdict

    def close(self) -> None:
        """The flight is ending (its teardown pumps too): a verdict from now on is kept, never raised."""
        self._raised = True

    def check(self) -> None:
        """Raise the verdict, once."""
        if self.verdict is not None and not self._raised:
            self._raised = True
            raise self.verdict

    def engage(self, mode: str) -> None:
        """The autopilot accepted `mode` for our setpoints: from now on another mode is someone else's."""
        self.engaged_mode = mode
        self._heard_engaged = False  # no heartbeat since: the mode is the one the autopilot accepted
        self._response = _Response(self.s.response_window_s)
        self._tilt = _TiltResponse(*self._tilt_model, self.s.attitude_window_s) if self._tilt_model is not None \
            else None

    def expect_attitude(self, bandwidth: float, delay_s: float) -> None:
        """The flight commands attitudes: the autopilot's attitude loop as the response check models it, a
        first-order lag of `bandwidth` [1/s], each command acting `delay_s` [s] after it is sent (the setpoint's
        link delay and the rate loop's lag)."""
        self._tilt_model = (float(bandwidth), float(delay_s))

    def disengage(self) -> None:
        """The flight is over (our own mode change follows).  Evidence of ignored setpoints found since the last
        heartbeat, which still showed the engaged mode (or, none having come since the mode was accepted, in the
        mode accepted), is pronounced now: the flight may end before another heartbeat comes (a lockstep flight
        of 8 s can take less than the heartbeats' 1 s of wall time), and it must not end as flown."""
        mode = self.engaged_mode
        if self._ignored is not None and mode is not None and (self._mode == mode or not self._heard_engaged):
            self.trip(SetpointsIgnored(f"the autopilot does not fly our setpoints in {mode}: {self._ignored}"))
        self.engaged_mode = None

    def _warn(self, text: str) -> None:
        self.warnings.append(text)
        self.warn(text)

    # --- what the autopilot says ---------------------------------------------------------------------------------
    def on_heartbeat(self, mode: str, armed: bool, system_status: int) -> None:
        self._mode = mode
        self._heard_engaged = True
        if system_status == mavlink.MAV_STATE_EMERGENCY:
            self.trip(Crashed(f"the autopilot reports an emergency (system_status EMERGENCY, mode {mode})"))
        elif system_status == mavlink.MAV_STATE_CRITICAL:
            self.trip(AutopilotFailsafe(f"the autopilot is in a failsafe (system_status CRITICAL, mode {mode})"))
        if self.engaged_mode is None:
            return
        if not armed:
            self.trip(Crashed(f"disarmed in flight (mode {mode})"))
        elif mode != self.engaged_mode:
            self.trip(TakenOver(f"the mode was changed to {mode} by someone else (we fly in {self.engaged_mode}); "
                                "stopped streaming, leaving the vehicle to the pilot"))
        elif self._ignored is not None:
            self.trip(SetpointsIgnored(f"the autopilot does not fly our setpoints in {mode}: {self._ignored}"))

    def on_landed_state(self, landed_state: int) -> None:
        if self.engaged_mode is not None and landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND:
            self.trip(Crashed("on the ground in flight (EXTENDED_SYS_STATE landed_state ON_GROUND)"))

    def on_statustext(self, severity: int, text: str) -> None:
        low = text.lower()
        if "crash" in low and severity <= mavlink.MAV_SEVERITY_CRITICAL:
            self.trip(Crashed(f"the autopilot says: {text}"))
        elif "failsafe" in low and severity <= mavlink.MAV_SEVERITY_WARNING:
            self.trip(AutopilotFailsafe(f"the autopilot says: {text}"))
        elif any(w in low for w in SETPOINT_WORDS) and severity <= mavlink.MAV_SEVERITY_NOTICE \
                and (self.engaged_mode is not None or "not supported" in low) and not self._about_another_stream(low):
            # Before engaging, setpoints are ignored in the hold mode as they should be; "not supported" is
            # final in any mode.  An INFO text is news, not a refusal ("Guided: attitude setpoints resumed").
            self._ignored = self._ignored or f"it says: {text}"

    def _about_another_stream(self, low: str) -> bool:
        named = [m for m in SETPOINT_MESSAGES if m in low]
        return bool(named) and self.setpoint_message is not None and self.setpoint_message not in named

    # --- the state -----------------------------------------------------------------------------------------------
    def on_sample(self, source: str, t_ap: float, t_rx: float) -> None:
        """A state sample's autopilot time [s] and local receive time [s]: the autopilot clock's checks."""
        last = self._clock.get(source)
        if last is None:
            self._clock[source] = [t_ap, t_ap - t_rx, t_rx]
            return
        t_last, offset_max, rx_advanced = last
        dt = t_ap - t_last
        # Real time: the autopilot time minus the receive time is largest for the samples that came at once; a
        # sample that came late (a stall here, datagrams lost meanwhile) has it smaller, never larger.
        ahead = dt if self.lockstep else t_ap - t_rx - offset_max
        s = self.s
        if dt < -UINT32_MS_HALF_S:
            self.trip(ClockAnomaly(f"the autopilot clock wrapped ({source}: {t_last:.3f} s -> {t_ap:.3f} s; "
                                   "time_boot_ms is a uint32 of milliseconds)"))
        elif dt < -BACKWARDS_TOLERANCE_S:
            self.trip(ClockAnomaly(f"the autopilot clock went backwards by {-dt:.3f} s ({source})"))
        elif ahead > s.clock_jump_max_s:
            self.trip(ClockAnomaly(f"the autopilot clock jumped {ahead:.3f} s ahead ({source}; "
                                   f"clock_jump_max_s = {s.clock_jump_max_s:g})"))
        if dt > BACKWARDS_TOLERANCE_S:
            rx_advanced = t_rx
        elif not self.lockstep and t_rx - rx_advanced > s.clock_stall_max_s:
            self.trip(ClockAnomaly(f"the autopilot clock stalled: {source} samples for {t_rx - rx_advanced:.3f} s "
                                   f"at {t_ap:.3f} s (clock_stall_max_s = {s.clock_stall_max_s:g})"))
        self._clock[source] = [t_ap, max(offset_max, t_ap - t_rx), rx_advanced]

    def on_quaternion(self, q) -> None:
        norm = math.sqrt(sum(float(v) ** 2 for v in q))
        if not abs(norm - 1.0) <= self.s.quaternion_norm_tolerance:
            self.trip(ImplausibleState(f"ATTITUDE_QUATERNION norm {norm:.3g} (quaternion_norm_tolerance = "
                                       f"{self.s.quaternion_norm_tolerance:g})"))

    def on_state3d(self, t_ap: float, north: np.ndarray, east: np.ndarray) -> None:
        """A 3D state as its two planar channels (slungload.frames.channels_from_state3d): each judged as a planar
        state, the tilt on the whole tilt."""
        self.on_state(t_ap, north, "north", tilt=math.hypot(float(north[4]), float(east[4])))
        if not self.tripped:
            self.on_state(t_ap, east, "east", tilt=0.0)

    def on_state(self, t_ap: float, state: np.ndarray, channel: str = "north", tilt: float | None = None) -> None:
        """The paper-frame state the controller is about to act on: the envelope, crashes, jumps.

        `tilt` [rad] is the thrust's tilt from the vertical (default: the planar theta's)."""
        s = self.s
        x, xd, z, zd, th, thd, al, ald = state.tolist()
        bad = None
        if abs(th) > math.pi / 2 or abs(al) > math.pi / 2:
            bad = f"pitch {th:.3g} rad, cable angle {al:.3g} rad (not angles of a flying vehicle)"
        elif max(abs(thd), abs(ald)) > s.rate_max:
            bad = f"pitch rate {thd:.3g}, cable rate {ald:.3g} rad/s (rate_max = {s.rate_max:g})"
        elif math.hypot(xd, zd) > s.speed_max:
            bad = f"speed {math.hypot(xd, zd):.3g} m/s (speed_max = {s.speed_max:g})"
        elif max(abs(x), abs(z)) > s.position_max:
            bad = f"position x {x:.3g}, z {z:.3g} m (position_max = {s.position_max:g})"
        elif channel in self._prev:
            t0, p = self._prev[channel]
            dt = t_ap - t0
            jump = max(abs(x - p[0] - 0.5 * (xd + p[1]) * dt), abs(z - p[2] - 0.5 * (zd + p[3]) * dt))
            turn = max(abs(th - p[4] - 0.5 * (thd + p[5]) * dt), abs(al - p[6] - 0.5 * (ald + p[7]) * dt))
            if jump > s.position_jump_max:
                bad = f"the position jumped {jump:.3g} m in {dt:.3g} s (position_jump_max = {s.position_jump_max:g})"
            elif turn > s.angle_jump_max:
                bad = f"an angle jumped {turn:.3g} rad in {dt:.3g} s (angle_jump_max = {s.angle_jump_max:g})"
        self._prev[channel] = (t_ap, (x, xd, z, zd, th, thd, al, ald))
        if bad is not None:
            self.trip(ImplausibleState(f"implausible state at {t_ap:.3f} s: {bad}"))
            return
        tilt = abs(th) if tilt is None else tilt
        if tilt > s.tilt_max_rad:
            self.trip(Crashed(f"tilt {tilt:.2f} rad beyond tilt_max_rad = {s.tilt_max_rad:g}"))
        sink = -zd
        if (z <= 0.0 or z - self.l * math.cos(al) <= 0.0) and sink > s.touchdown_speed_max:
            self.trip(Crashed(f"hit the ground at {sink:.2f} m/s (touchdown_speed_max = {s.touchdown_speed_max:g})"))

    def on_command(self, t_ap: float, thetad: float, tau: float) -> None:
        """The pitch rate of the state acted on and the torque then commanded: the response check (engaged)."""
        if self.engaged_mode is None or self._ignored is not None:
            return
        gain = self._response.add(t_ap, thetad, tau / self.I_theta, self.s.response_excitation_min)
        if gain is not None and gain[0] + RESPONSE_CONFIDENCE * gain[1] < self.s.response_gain_min:
            self._ignored = (f"the pitch responds to {gain[0]:.2f} +- {gain[1]:.2f} of the commanded torque over "
                             f"{self.s.response_window_s:g} s (response_gain_min = {self.s.response_gain_min:g})")

    def on_attitude_command(self, t_ap: float, t_state: float, tilts: tuple, tilts_sp: tuple,
                            rates_ff: tuple, t_attitude: float | None = None) -> None:
        """The attitude response check (engaged): the tilts [rad] of the state acted on, as reported at `t_state`
        (planar: the pitch; 3D: the North and East tilts), and the tilt setpoints [rad] and their rate feedforward
        [rad/s] sent at `t_ap` [s, autopilot time]; `t_attitude`, the attitude sample's own time (default
        `t_state`): a state whose attitude is no newer than the last judged adds nothing."""
        if self.engaged_mode is None or self._ignored is not None or self._tilt is None:
            return
        s = self.s
        rms = self._tilt.add(t_ap, t_state, tilts, tilts_sp, rates_ff, t_attitude)
        if rms is not None and rms > s.attitude_error_max_rad:
            self.attitude_ignored_at = t_ap
            self._ignored = (f"the tilt is {rms:.3f} rad rms off what the commanded attitude gives through the "
                             f"autopilot's attitude loop over {s.attitude_window_s:g} s (attitude_error_max_rad = "
                             f"{s.attitude_error_max_rad:g})")

    # --- the loop and the link (real time) -------------------------------------------------------------------------
    def on_step(self, t_rx: float, latency: float, missed: int) -> None:
        """One control step: its receive time, receive-to-send latency and the periods missed before it."""
        if self.lockstep:
            return
        w, s = self._loop, self.s
        if w.start is None:
            w.restart(t_rx, self.link_counts())
        w.steps += 1
        w.missed += missed
        w.latencies.append(latency)
        if t_rx - w.start < s.degraded_window_s:
            return
        lost, rx = self.link_counts()
        lost, rx = lost - w.lost0, rx - w.rx0
        w.total_steps += w.steps
        w.total_missed += w.missed
        share = w.total_missed / (w.total_steps + w.total_missed)
        if not self.missed_warned and share > s.missed_warn_fraction:
            self.missed_warned = True
            self._warn(f"{100 * share:.1f} % of the control periods missed so far ({w.total_missed} of "
                       f"{w.total_steps + w.total_missed}; missed_warn_fraction = {s.missed_warn_fraction:g})")
        bad = []
        missed_share = w.missed / (w.steps + w.missed)
        if missed_share > s.missed_max_fraction:
            bad.append(f"{100 * missed_share:.0f} % of the periods missed")
        p99 = float(np.percentile(w.latencies, 99))
        if p99 > s.latency_p99_max_s:
            bad.append(f"latency p99 {1e3 * p99:.1f} ms")
        if lost + rx > 0 and lost / (lost + rx) > s.loss_max_fraction:
            bad.append(f"{100 * lost / (lost + rx):.0f} % of the messages lost")
        w.restart(t_rx, self.link_counts())
        if not bad:
            self.degraded_run = 0
            return
        self.degraded_run += 1
        text = f"degraded loop or link over {s.degraded_window_s:g} s: {', '.join(bad)}"
        if self.degraded_run >= s.degraded_windows:
            self.trip(Degraded(f"{text} ({self.degraded_run} windows in a row)"))
        else:
            self._warn(text)

    def as_dict(self) -> dict:
        d = {"verdict": type(self.verdict).__name__ if self.verdict else None, "warnings": self.warnings}
        if self._tilt is not None:
            # How close the attitude response check came (a healthy flight: far below the bound).
            d["attitude_error_max_rad"] = self._tilt.error_max
            d["attitude_error_rms_max_rad"] = self._tilt.rms_max
            # When the evidence was found [s, autopilot time]: the verdict waits for the next heartbeat.
            d["attitude_ignored_at_s"] = self.attitude_ignored_at
        return d


class _LoopWindow:
    """The control steps of the current degraded-check window, and the totals so far."""

    def __init__(self):
        self.start = None
        self.total_steps = self.total_missed = 0

    def restart(self, t_rx: float, counts: tuple) -> None:
        self.start = t_rx
        self.lost0, self.rx0 = counts
        self.steps = self.missed = 0
        self.latencies = []


class _Response:
    """The pitch channel's response to the commanded torque, in blocks of the window.

    The model's pitch dynamics are thetadd = tau / I_theta with nothing else in them but a torque
    disturbance; per block, the measured change of the pitch rate is regressed on the commanded one (with
    an intercept, which takes a steady disturbance torque): a gain near 1 is a vehicle that flies the
    torques, near 0 one that does not.  `add` returns (gain, standard error) at each block end once the
    window is full and the commands vary enough to tell; else None.
    """

    def __init__(self, window_s: float):
        self.block_s = window_s / RESPONSE_BLOCKS
        self.blocks: deque = deque(maxlen=RESPONSE_BLOCKS)  # (commanded, measured) pitch-rate changes
        self.last: tuple | None = None  # (t, thetad, commanded acceleration)
        self.block_t0 = None
        self.cmd = self.meas = 0.0

    def add(self, t: float, thetad: float, accel: float, excitation_min: float):
        last, self.last = self.last, (t, thetad, accel)
        if last is None:
            self.block_t0 = t
            return None
        self.cmd += last[2] * (t - last[0])
        self.meas += thetad - last[1]
        if t - self.block_t0 < self.block_s - 1e-9:
            return None
        self.blocks.append((self.cmd, self.meas))
        self.cmd = self.meas = 0.0
        self.block_t0 = t
        if len(self.blocks) < RESPONSE_BLOCKS:
            return None
        c, m = np.array(self.blocks).T
        dc = c - c.mean()
        var = float(dc @ dc)
        if math.sqrt(var / len(c)) < excitation_min * self.block_s:
            return None
        gain = float(dc @ (m - m.mean())) / var
        resid = m - m.mean() - gain * dc
        se = math.sqrt(float(resid @ resid) / (len(c) - 2) / var)
        return gain, se


class _TiltResponse:
    """The tilt the autopilot's attitude loop should give, per channel (planar: the pitch; 3D: the tilts toward
    North and East), against the reported one.

    The loop is modelled as it is designed, a first-order lag of bandwidth `w` (its attitude P gain, the rate
    loop ideal), each command acting `delay` after it is sent (the setpoint's link delay, plus the rate loop's lag
    1/w_r when it is known)::

        theta_e' = w (theta_sp - theta_e) + q_ff

    started on the reported tilt, each command held until the next acts (the exact solution of the lag).  Its
    error against the reported tilt, at the reported tilt's own time, is the unmodelled part filtered by
    1 / (s + w): millirads for an autopilot that flies the setpoints, the whole difference between the commanded
    and the flown tilt for one that does not.  `add` returns that error's rms (its norm over the channels) over
    the last `window` [s] of states once a window has passed, else None."""

    def __init__(self, w: float, delay: float, window: float):
        self.w = w
        self.delay = delay
        self.window = window
        self.errors: deque = deque()  # (t, squared error) over the window
        self.sum2 = 0.0
        self.rms_max = 0.0
        self.error_max = 0.0
        self.expected: list | None = None
        self.t0 = self.t = 0.0
        self.target: tuple | None = None  # the command in force, as the lag's equilibrium sp + ff / w
        self.pending: deque = deque()  # (when it acts, its equilibrium)
        self.rms: float | None = None

    def _advance(self, t: float) -> None:
        """The expected tilts carried to `t` under the command in force."""
        if self.target is not None and t > self.t:
            k = math.exp(-self.w * (t - self.t))
            self.expected = [c + (e - c) * k for e, c in zip(self.expected, self.target)]
        self.t = max(self.t, t)

    def add(self, t_cmd: float, t_state: float, tilts, tilts_sp, rates_ff, t_sample: float | None = None
            ) -> float | None:
        """The tilts reported at `t_state` (from an attitude sample of `t_sample`, default `t_state`) and the
        command sent at `t_cmd` [s, autopilot time]."""
        t_sample = t_state if t_sample is None else t_sample
        pending = self.pending
        pending.append((t_cmd + self.delay, tuple(float(sp) + float(ff) / self.w
                                                  for sp, ff in zip(tilts_sp, rates_ff))))
        if self.expected is None:
            self.t0 = self.t = t_state
            self.t_sample = t_sample
            self.expected = [float(v) for v in tilts]
            return None
        if t_state <= self.t or t_sample <= self.t_sample:
            return self.rms  # no newer attitude (a sample lost or late): nothing more to judge
        self.t_sample = t_sample
        while pending and pending[0][0] <= t_state:
            t_act, target = pending.popleft()
            self._advance(t_act)
            self.target = target
        self._advance(t_state)
        err2 = sum((float(v) - e) ** 2 for v, e in zip(tilts, self.expected))
        self.error_max = max(self.error_max, math.sqrt(err2))
        errors = self.errors
        errors.append((t_state, err2))
        self.sum2 += err2
        while errors[0][0] <= t_state - self.window + 1e-9:
            self.sum2 -= errors.popleft()[1]
        if t_state - self.t0 < self.window - 1e-9:
            return None
        self.rms = math.sqrt(max(self.sum2, 0.0) / len(errors))
        self.rms_max = max(self.rms_max, self.rms)
        return self.rms
