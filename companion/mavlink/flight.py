"""Fly a scenario over MAVLink: the control loop as a state handler, and the mission around it.

The mission, in small verbs with deadlines (after pymavlink's guided_flight example):

    connect -> identify -> normalization -> streams -> state -> [arm -> take off -> hold]
            -> pre-roll (setpoints streaming) -> OFFBOARD/GUIDED -> fly -> hold or land

and a `finally` that leaves the vehicle safe (hold or land, per config) on
completion, on Ctrl-C/SIGTERM and on any error: while the mode change is
pending the control loop keeps streaming, so an offboard vehicle never starves.

The control loop is `FlightLoop.__call__`, run by `Session.pump` on each new
complete state set: the same code in lockstep (one step per state set the SITL
sends after each setpoint) and in real time (one step per state set the
autopilot streams).  Its hot path appends to an in-memory log and a telemetry
queue; nothing else.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from slungload import flatness
from slungload.contract import Normalization
from slungload.references import REF_F, REF_Z

from companion.controllers.base import OUT_EF, OUT_EZ, OUT_S, OUT_SIGMA, OUT_TAU, OUT_U1, Controller, command_from
from companion.flightlog import FlightLog
from companion.mavlink.adapters import SetpointAdapter, SetpointError
from companion.mavlink.session import Refused, Session, SessionError, Timeout
from companion.telemetry import LoopTiming

NAN = math.nan


@dataclass
class LoopStats:
    steps: int = 0
    skipped_stale: int = 0
    skipped_nonfinite: int = 0
    refused_setpoints: int = 0
    overruns: int = 0  # receive-to-send latency above one period
    missed: int = 0  # state sets arriving more than 1.5 periods apart (real time)
    latencies: list = field(default_factory=list)

    def as_dict(self) -> dict:
        lat = np.array(self.latencies) if self.latencies else np.array([np.nan])
        pct = lambda q: float(np.percentile(lat, q)) if self.latencies else None  # noqa: E731
        return {"steps": self.steps, "skipped_stale": self.skipped_stale, "skipped_nonfinite": self.skipped_nonfinite,
                "refused_setpoints": self.refused_setpoints, "overruns": self.overruns, "missed_periods": self.missed,
                "overrun_fraction": self.overruns / self.steps if self.steps else None,
                "latency_p50_s": pct(50), "latency_p90_s": pct(90), "latency_p99_s": pct(99),
                "latency_max_s": float(lat.max()) if self.latencies else None}


class FlightLoop:
    """The control step: state -> controller -> setpoint, logged; t = 0 at the first state after engagement."""

    def __init__(self, session: Session, controller: Controller, reference, adapter: SetpointAdapter,
                 model_p: np.ndarray, lockstep: bool, log: FlightLog, telemetry=None, clock=time.monotonic):
        self.session = session
        self.controller = controller
        self.reference = reference
        self.adapter = adapter
        self.p = model_p
        self.lockstep = lockstep
        self.log = log
        self.telemetry = telemetry
        self.clock = clock
        self.period = 1.0 / controller.rate_hz
        self.t0: float | None = None
        self.t = 0.0
        self.stats = LoopStats()
        self.last_rx: float | None = None
        self.stop_reason: str | None = None
        self.duration = math.inf  # the mission length: wall_end marks when the loop got there
        self.wall_start: float | None = None
        self.wall_end: float | None = None
        self._xref = np.zeros(8)

    def finished(self, now: float) -> bool:
        """The mission is over (its duration flown) or must stop; checked between state sets too.

        In real time a source that stops sending leaves no new complete set to run the step on, so
        staleness is also checked here, on the wall clock.
        """
        if self.stop_reason is not None:
            return True
        if not self.lockstep and self.t0 is not None:
            stale = self.session.assembler.stale_sources(now)
            if stale:
                self.stats.skipped_stale += 1
                self.stop_reason = f"stale state ({', '.join(stale)} older than " \
                                   f"{self.session.assembler.max_age_s:g} s)"
                return True
        return self.t >= self.duration - 0.5 * self.period

    def __call__(self, t_ap: float, t_rx: float, state: np.ndarray) -> None:
        if self.t0 is None:
            self.t0 = t_ap
            self.wall_start = self.clock()
        t = t_ap - self.t0
        if self.stop_reason is not None:
            return  # stopped: no more commands from this loop
        if not self.lockstep and self.session.assembler.stale_sources(self.clock()):
            self.stats.skipped_stale += 1
            self.stop_reason = "stale state"
            return
        if not math.isfinite(float(state.sum())):  # a nan or inf anywhere makes the sum non-finite
            self.stats.skipped_nonfinite += 1
            self.stop_reason = "non-finite state"
            return
        ref = self.reference.sample(t)
        out = self.controller.compute(t, state, ref)
        u1, tau = float(out[OUT_U1]), float(out[OUT_TAU])
        flatness.state_from_flag(ref[REF_F:REF_F + 6], ref[REF_Z], ref[REF_Z + 1], self.p, self._xref)
        try:
            msg = self.adapter.build(int(round(t_ap * 1000)), u1, tau, state, thetad_ff=float(self._xref[5]))
        except SetpointError as exc:
            self.stats.refused_setpoints += 1
            self.stop_reason = f"setpoint refused: {exc}"
            return
        self.session.send(msg)
        t_sent = self.clock()
        latency = t_sent - t_rx
        period = t_rx - self.last_rx if self.last_rx is not None else NAN
        self.last_rx = t_rx
        st = self.stats
        st.steps += 1
        st.latencies.append(latency)
        if latency > self.period:
            st.overruns += 1
        if not self.lockstep and period > 1.5 * self.period:
            st.missed += 1
        self.t = t
        if self.wall_end is None and t >= self.duration - 0.5 * self.period:
            self.wall_end = t_sent
        e_F = float(out[OUT_EF])
        self.log.append((t, *state.tolist(), u1, tau, NAN, NAN, NAN, ref[REF_F] + e_F, ref[REF_F], ref[REF_Z],
                         e_F, float(out[OUT_EZ]), float(out[OUT_S]), float(out[OUT_SIGMA]), latency, period))
        if self.telemetry is not None:
            self.telemetry.publish_step(t, state, ref, command_from(out), LoopTiming(period, latency, st.overruns))


class Neutral:
    """A harmless setpoint per state set: hover thrust, no torque (pre-roll, and the lockstep clock between phases)."""

    def __init__(self, session: Session, adapter: SetpointAdapter, hover_thrust: float):
        self.session = session
        self.adapter = adapter
        self.hover_thrust = hover_thrust
        self.sent = 0
        self.first_t: float | None = None
        self.last_t: float | None = None

    def __call__(self, t_ap, t_rx, state):
        if not math.isfinite(float(state.sum())):
            return
        try:
            msg = self.adapter.build(int(round(t_ap * 1000)), self.hover_thrust, 0.0, state)
        except SetpointError:
            return
        self.session.send(msg)
        self.sent += 1
        self.first_t = t_ap if self.first_t is None else self.first_t
        self.last_t = t_ap

    def streamed_for(self) -> float:
        return 0.0 if self.first_t is None else self.last_t - self.first_t


def normalization(session: Session, hover_thrust: float, tau_max: float, hover_throttle: float) -> tuple:
    """Thrust normalization: from the config, or from the autopilot's hover throttle parameter."""
    if hover_throttle > 0:
        return Normalization.from_hover(hover_thrust, hover_throttle, tau_max), "config mavlink.hover_throttle"
    name = {"px4": "MPC_THR_HOVER", "ardupilot": "MOT_THST_HOVER"}.get(session.autopilot)
    value = session.read_param(name) if name else None
    if value is None or not 0.0 < value < 1.0:
        raise SessionError(f"cannot get the hover throttle: parameter {name or '(none for this autopilot)'} "
                           f"{'not readable' if value is None else f'= {value}'}; set mavlink.hover_throttle")
    return Normalization.from_hover(hover_thrust, value, tau_max), f"autopilot parameter {name} = {value:.3f}"


def wait_state(session: Session, timeout: float) -> None:
    session.wait(lambda: session.assembler.complete(), timeout,
                 "a complete state (LOCAL_POSITION_NED, ATTITUDE, DEBUG_VECT PAYLOAD); missing: "
                 + ", ".join(s for s in ("position", "attitude", "payload") if s not in session.assembler.samples))


def stream_for(session: Session, neutral: Neutral, seconds: float, lockstep: bool) -> None:
    """Stream neutral setpoints for `seconds` of autopilot time (the offboard signal PX4 wants before OFFBOARD)."""
    session.on_state = neutral
    neutral.first_t = None
    budget = seconds * (50.0 if lockstep else 3.0) + 5.0  # wall-clock deadline, generous for a slow lockstep link
    session.wait(lambda: neutral.streamed_for() >= seconds, budget, f"{seconds:g} s of setpoint streaming")


def leave_safe(session: Session, action: str, modes: dict, keep_streaming) -> str:
    """Switch to hold or land while the control loop keeps streaming; return what happened."""
    target = modes["land" if action == "land" else "hold"]
    session.on_state = keep_streaming
    try:
        session.set_mode(target)
        return f"switched to {target}"
    except (Refused, Timeout) as exc:
        return f"could not switch to {target}: {exc}"
