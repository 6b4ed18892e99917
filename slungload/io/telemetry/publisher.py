"""What every telemetry-publishing program shares (`PublisherBase`: events, counters, close), and the SITL's
`TruthPublisher`.  The companion's control-loop publisher is `companion.telemetry.TelemetryPublisher`.
"""

from __future__ import annotations

import time

from slungload.io.telemetry.config import DEFAULT_RATES, PACES, TelemetryConfig
from slungload.io.telemetry.schema import ORIGINS, SEVERITIES, truth_body
from slungload.io.telemetry.sender import Decimator, Sender


class PublisherBase:
    """What every publishing program shares: events, counters, close (a context manager).

    Subclasses set ``_sender`` (a `Sender`, or None when telemetry is off) and ``_last_t``.
    """

    _sender: "Sender | None" = None
    _last_t = None

    def event(self, text: str, severity: str = "info", *, t: float | None = None, origin: str | None = None) -> None:
        """Publish an event now (severity: debug, info, notice, warning, error, critical).

        `text` is the bare message: the payload names who said it (`origin`, default this program; "autopilot"
        for a STATUSTEXT relayed from the autopilot), and the monitor shows that and the publisher's run.
        """
        if severity not in SEVERITIES:
            raise ValueError(f"severity must be one of {', '.join(SEVERITIES)}, got {severity!r}")
        if origin is not None and origin not in ORIGINS:
            raise ValueError(f"origin must be one of {', '.join(ORIGINS)}, got {origin!r}")
        if self._sender is not None:
            self._sender.submit("events", self._last_t if t is None else t, time.time(),
                                {"text": str(text), "severity": severity, "origin": origin or self._sender.source})

    def stats(self) -> dict:
        """Counters: published, dropped (queue full or unreachable), queued, connected, run id, last error."""
        return self._sender.stats() if self._sender else {"enabled": False}

    def close(self, timeout: float = 2.0) -> None:
        """Publish what is queued (within `timeout`) and close the session; idempotent."""
        if self._sender is not None:
            self._sender.close(timeout)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class TruthPublisher(PublisherBase):
    """The SITL's true state on ``slungload/<vehicle>/truth`` (and its events), rate-limited on the sample time.

    Call `publish` every physics or controller step; steps beyond
    ``rates.truth`` are skipped at the cost of a comparison.  Never blocks;
    safe without a router (reported once); `close` when done.
    """

    def __init__(self, config: TelemetryConfig | None = None, vehicle_id: str | None = None, *,
                 pace: str = "sample"):
        """`pace` = "wall": the truth rate is judged on the wall clock (lockstep runs faster than real time)."""
        if pace not in PACES:
            raise ValueError(f"pace must be one of {PACES}, got {pace!r}")
        self._wall_paced = pace == "wall"
        self.config = config or TelemetryConfig()
        self._sender = None
        if self.config.enabled:
            self._sender = Sender(self.config, vehicle_id, "sitl", {"truth": truth_body})
        self._truth = Decimator(self.config.rates.get("truth", DEFAULT_RATES["truth"]))
        self.vehicle_id = self._sender.vehicle_id if self._sender else (vehicle_id or self.config.vehicle_id)
        self._last_t = None

    def publish(self, t: float, state, disturbance=None) -> None:
        """`state` = [x, xd, z, zd, theta, thetad, alpha, alphad] (paper frame, SI) and `disturbance` = [fx N, fz N,
        tau N m] or None; in a 3D world the 19-vector (slungload.plant3d, NED / FRD) and [f_n, f_e, f_d N, tau_x,
        tau_y, tau_z N m] or None."""
        if self._sender is None or not self._truth.due(time.monotonic() if self._wall_paced else t):
            return
        self._last_t = t
        values = state.tolist() if hasattr(state, "tolist") else list(state)
        dist = None if disturbance is None else (
            disturbance.tolist() if hasattr(disturbance, "tolist") else list(disturbance))
        self._sender.submit("truth", t, time.time(), (values, dist))
