"""What the companion publishes from its control loop: state, reference, control, timing, status, events.

The loop calls `TelemetryPublisher.publish_step` once per control step (after
the setpoint is sent).  The call decides which topics are due (per-topic
rates on the sample time), copies the few numbers it needs, and appends them
to a bounded queue: a few microseconds hot, about 15 us p50 in a sleeping
250 Hz loop on the 2-core test machine (docs/performance.md), no system call,
and it never waits on the network.  A background thread
(`slungload.io.telemetry.Sender`) encodes and publishes under
``slungload/<vehicle>/<topic>``; docs/telemetry.md has the schema.  A 3D flight calls `publish_step3d`
instead: the same topics, their planar fields carrying the North channel (as log.csv does) and the 3D fields
added (NED position and velocity, attitude, cable, the East channel, the swing estimate, the 3D command).
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

from slungload.frames import euler_from_quaternion

from slungload.io.telemetry import (
    DEFAULT_RATES, PACES, SCHEMA, Decimator, PublisherBase, Sender, TelemetryConfig, check_extra, control_body,
    json_number, reference_body, state3d_fields, state_body,
)

__all__ = ["LoopTiming", "TelemetryPublisher"]


class LoopTiming(NamedTuple):
    """The loop's own timing of one step, as it measured it."""

    period: float  # time since the previous step began [s]
    latency: float  # state received to setpoint sent, this step [s]
    overruns: int  # steps so far that overran their period


class TelemetryPublisher(PublisherBase):
    """The companion's telemetry: call from the control loop; never blocks; safe without a router; closeable.

    ``TelemetryPublisher(config, vehicle_id)``: `config` is a
    `TelemetryConfig` (the scenario's ``[telemetry]``, then
    ``slungload.io.telemetry.apply_arguments`` for the CLI flags); `vehicle_id`
    overrides ``config.vehicle_id``.  With ``config.enabled`` false every
    method is a no-op.
    """

    def __init__(self, config: TelemetryConfig | None = None, vehicle_id: str | None = None, *,
                 pace: str = "sample"):
        """`pace` = "wall" judges the topic rates on the wall clock instead of the sample time: for a loop that
        runs faster than real time (lockstep), so live consumers get the configured rate of their own time."""
        if pace not in PACES:
            raise ValueError(f"pace must be one of {PACES}, got {pace!r}")
        self._wall_paced = pace == "wall"
        self.config = config or TelemetryConfig()
        rates = {**DEFAULT_RATES, **self.config.rates}
        self._sender = None
        if self.config.enabled:
            self._sender = Sender(self.config, vehicle_id, "companion", {
                "state": _either(state_body, state3d_body), "reference": _either(reference_body, reference3d_body),
                "control": _either(control_body, control3d_body), "timing": self._timing_body,
            })
        self.vehicle_id = self._sender.vehicle_id if self._sender else (vehicle_id or self.config.vehicle_id)
        self._state = Decimator(rates["state"])
        self._reference = Decimator(rates["reference"])
        self._control = Decimator(rates["control"])
        self._timing = Decimator(rates["timing"])
        self._status_on = rates["status"] > 0
        self._steps = 0
        self._period_max = 0.0
        self._latency_max = 0.0
        self._last_t = None

    def publish_step(self, t: float, state, reference=None, command=None, timing=None) -> None:
        """Hand one control step to telemetry.

        `t` the sample time [s]; `state` the 8 paper-frame values the
        controller acted on; `reference` a `slungload.references` sample (or
        None); `command` the controller's `Command` (or None); `timing` a
        `LoopTiming` (or any (period, latency, overruns), or None).  Arrays are
        copied, so the loop may reuse its buffers.
        """
        self._submit(t, timing, state, reference, command, _as_list, _as_list, _as_is)

    def publish_step3d(self, t: float, state3, channels, reference: dict | None = None, command: dict | None = None,
                       errors: dict | None = None, estimate: dict | None = None, timing=None) -> None:
        """Hand one control step of a 3D flight to telemetry (docs/telemetry.md, "3D flights").

        `t` the sample time [s]; `state3` the 19-vector the controller acted on (`slungload.plant3d` layout);
        `channels` its ``(north8, east8, yaw, yawd)`` (`slungload.frames.channels_from_state3d`); then plain
        dicts, every key optional (unknown keys are refused), each value a float or, where the field has
        derivatives, a sequence (value, derivative 1, ...):

        - `reference`: ``F_n``, ``F_e`` [m, m/s, ...], ``z`` [m, ...], ``yaw`` [rad, rad/s];
        - `command`: ``thrust`` [N], ``q_sp`` (w, x, y, z), ``rates`` (p, q, r) [rad/s], ``theta_n_sp``,
          ``theta_e_sp`` [rad], ``sat_thrust``, ``sat_tilt`` (bool); published with `errors`: ``e_Fn``,
          ``e_Fe``, ``e_z`` [m];
        - `estimate` (the swing estimator's): ``alpha_n``, ``alpha_e``, ``alpha_n_sigma``, ``alpha_e_sigma``
          [rad], ``m_c`` [kg], ``f_n``, ``f_e`` [N].

        Everything is copied, so the loop may reuse its buffers; the payloads are built in the sender thread.
        """
        self._submit(t, timing, (state3, channels, estimate), reference,
                     None if command is None else (command, errors), _state3d_raw, _dicts3d_raw, _dicts3d_raw)

    def _submit(self, t: float, timing, state, reference, command, copy_state, copy_reference, copy_command):
        """Hand over the step's samples that are due, each copied by its `copy_*` (the caller keeps its buffers)."""
        s = self._sender
        if s is None:
            return
        self._steps += 1
        self._last_t = t
        wall = time.time()
        if timing is not None:
            # The timing topic is decimated: carry the worst step of the window, not just the last one.
            if timing[0] > self._period_max:
                self._period_max = timing[0]
            if timing[1] > self._latency_max:
                self._latency_max = timing[1]
        due = []
        tp = time.monotonic() if self._wall_paced else t  # the clock the rates are judged on
        if self._state.due(tp):
            due.append(("state", copy_state(state)))
        if reference is not None and self._reference.due(tp):
            due.append(("reference", copy_reference(reference)))
        if command is not None and self._control.due(tp):
            due.append(("control", copy_command(command)))
        if self._timing.due(tp):
            due.append(("timing", (timing, self._period_max, self._latency_max, self._steps)))
            self._period_max = self._latency_max = 0.0
        if due:
            s.submit_step(t, wall, due)

    def _timing_body(self, raw) -> dict:
        timing, period_max, latency_max, steps = raw
        period, latency, overruns = timing if timing is not None else (None, None, None)
        return {"period": json_number(period), "period_max": json_number(period_max) if timing is not None else None,
                "latency": json_number(latency), "latency_max": json_number(latency_max) if timing is not None else None,
                "overruns": None if overruns is None else int(overruns), "steps": steps,
                "dropped": self._sender.dropped}

    def status(self, *, link: str | None = None, session: str | None = None, mode: str | None = None,
               armed: bool | None = None, t: float | None = None, **extra) -> None:
        """Update the status (fields left None keep their value) and publish it now; it is repeated at ``rates.status``.

        `extra` fields (strings, booleans, finite numbers) are published too.
        """
        if self._sender is None or not self._status_on:
            return
        fields = {k: v for k, v in (("link", link), ("session", session), ("mode", mode), ("armed", armed))
                  if v is not None}
        for k in ("link", "session", "mode"):
            if k in fields and not isinstance(fields[k], str):
                raise TypeError(f"status {k} must be a string, got {fields[k]!r}")
        if "armed" in fields:
            fields["armed"] = bool(fields["armed"])
        fields.update(check_extra(extra))
        self._sender.submit("status", self._last_t if t is None else t, time.time(), fields)


    def follow_status(self, read) -> None:
        """Keep the status's fields (e.g. mode, armed) on what `read()` returns, as it changes.

        `read` is called from the telemetry thread every few tens of milliseconds and returns a dict of
        status fields (None: unknown, left as is); a change is published at once, so the status follows
        the vehicle even when someone else (a ground station) changes its mode.
        """
        if self._sender is not None and self._status_on:
            self._sender.follow_status(read)


# ------------------------------------------------------------------------------------------------------ 3D bodies

class _Raw3D(tuple):
    """A 3D step's raw sample (what `publish_step3d` copied): the topic's 3D body builds its payload."""


def _either(planar, body3d):
    """A topic's body: `body3d` for a 3D step's sample, `planar` for the others."""
    return lambda raw: body3d(*raw) if type(raw) is _Raw3D else planar(raw)


def _as_list(values) -> list:
    return values.tolist() if hasattr(values, "tolist") else list(values)


def _as_is(command):
    return command  # a Command is immutable: no copy needed


def _state3d_raw(raw) -> _Raw3D:
    state3, (north, east, yaw, yawd), estimate = raw
    return _Raw3D((_floats(state3), _floats(north), _floats(east), yaw, yawd, _copy(estimate)))


def _dicts3d_raw(raw) -> _Raw3D:
    """A reference dict, or a (command, errors) pair of dicts, copied."""
    return _Raw3D((_copy(raw),)) if isinstance(raw, dict) else _Raw3D(tuple(map(_copy, raw)))


def _floats(values) -> tuple:
    return tuple(values.tolist() if hasattr(values, "tolist") else values)


def _copy(d: dict | None) -> dict | None:
    """A shallow copy of a caller's dict with its sequences copied (the loop may reuse its arrays)."""
    if d is None:
        return None
    return {k: (_floats(v) if hasattr(v, "__len__") else v) for k, v in d.items()}


def _take(d: dict | None, what: str, keys) -> dict:
    """`d` (None: empty) checked to hold only `keys`."""
    d = d or {}
    unknown = set(d) - set(keys)
    if unknown:
        raise ValueError(f"publish_step3d {what}: unknown key(s) {', '.join(sorted(unknown))}; "
                         f"known: {', '.join(keys)}")
    return d


def _series(value, length: int, name: str) -> list:
    """A field of `length` values (value, derivatives...) from a float or a sequence, padded with null."""
    if value is None:
        return [None] * length
    values = [value] if not hasattr(value, "__len__") else list(value)
    if len(values) > length:
        raise ValueError(f"publish_step3d reference {name}: at most {length} values, got {len(values)}")
    return [json_number(v) for v in values] + [None] * (length - len(values))


def _numbers(values) -> list:
    return [json_number(v) for v in values]


_LENGTH = {f.name: f.length for topic in ("state", "reference", "control") for f in SCHEMA[topic]}
ESTIMATE_KEYS = ("alpha_n", "alpha_e", "alpha_n_sigma", "alpha_e_sigma", "m_c", "f_n", "f_e")
REFERENCE_KEYS = {"F_n": "F_d", "F_e": "F_e_d", "z": "z_d", "yaw": "yaw_d"}  # -> the reference topic's field
COMMAND_KEYS = ("thrust", "q_sp", "rates", "theta_n_sp", "theta_e_sp", "sat_thrust", "sat_tilt")
ERROR_KEYS = ("e_Fn", "e_Fe", "e_z")


def state3d_body(s3, north, east, yaw, yawd, estimate) -> dict:
    """The state topic of a 3D step: the North channel in the planar fields, then the 3D fields."""
    if len(s3) != 19 or len(north) != 8 or len(east) != 8:
        raise ValueError(f"a 3D state has 19 values and two channels of 8, got {len(s3)}, {len(north)}, "
                         f"{len(east)}")
    est = _take(estimate, "estimate", ESTIMATE_KEYS)
    body = state_body(north)
    body.update(state3d_fields(s3, east, yaw, yawd))
    body.update({f"{k}_est" if not k.endswith("_sigma") else k: json_number(est.get(k)) for k in ESTIMATE_KEYS})
    return body


def reference3d_body(reference) -> dict:
    ref = _take(reference, "reference", tuple(REFERENCE_KEYS))
    return {field: _series(ref.get(key), _LENGTH[field], key) for key, field in REFERENCE_KEYS.items()}


def control3d_body(command, errors) -> dict:
    """The control topic of a 3D step: thrust as u1, the North error as e_F (no torque: the autopilot's)."""
    cmd = _take(command, "command", COMMAND_KEYS)
    err = _take(errors, "errors", ERROR_KEYS)
    e_n, e_e = json_number(err.get("e_Fn")), json_number(err.get("e_Fe"))
    q_sp = cmd.get("q_sp")
    rates = cmd.get("rates")
    if q_sp is not None and len(q_sp) != 4 or rates is not None and len(rates) != 3:
        raise ValueError("publish_step3d command: q_sp has 4 values (w, x, y, z), rates 3 (p, q, r)")
    roll, pitch, yaw = euler_from_quaternion(*q_sp) if q_sp is not None else (None, None, None)
    return {"u1": json_number(cmd.get("thrust")), "tau": None, "s": None, "sigma": None, "e_F": e_n,
            "e_z": json_number(err.get("e_z")), "sat_u1": bool(cmd.get("sat_thrust", False)), "sat_tau": False,
            "e_Fe": e_e, "e_h": math.hypot(e_n, e_e) if e_n is not None and e_e is not None else None,
            "theta_n_sp": json_number(cmd.get("theta_n_sp")), "theta_e_sp": json_number(cmd.get("theta_e_sp")),
            "q_sp": None if q_sp is None else _numbers(q_sp), "roll_sp": json_number(roll),
            "pitch_sp": json_number(pitch), "yaw_sp": json_number(yaw),
            "rates_sp": None if rates is None else _numbers(rates), "sat_tilt": bool(cmd.get("sat_tilt", False))}
