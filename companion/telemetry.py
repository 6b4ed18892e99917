"""What the companion publishes from its control loop: state, reference, control, timing, status, events.

The loop calls `TelemetryPublisher.publish_step` once per control step (after
the setpoint is sent).  The call decides which topics are due (per-topic
rates on the sample time), copies the few numbers it needs, and appends them
to a bounded queue: a few microseconds hot, about 15 us p50 in a sleeping
250 Hz loop on the 2-core test machine (docs/performance.md), no system call,
and it never waits on the network.  A background thread
(`slungload.io.telemetry.Sender`) encodes and publishes under
``slungload/<vehicle>/<topic>``; docs/telemetry.md has the schema.
"""

from __future__ import annotations

import time
from typing import NamedTuple

from slungload.io.telemetry import (
    DEFAULT_RATES, PACES, Decimator, PublisherBase, Sender, TelemetryConfig, check_extra, control_body, json_number,
    reference_body, state_body,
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
                "state": state_body, "reference": reference_body, "control": control_body, "timing": self._timing_body,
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
            due.append(("state", state.tolist() if hasattr(state, "tolist") else list(state)))
        if reference is not None and self._reference.due(tp):
            due.append(("reference", reference.tolist() if hasattr(reference, "tolist") else list(reference)))
        if command is not None and self._control.due(tp):
            due.append(("control", command))  # a Command is immutable: no copy needed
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
