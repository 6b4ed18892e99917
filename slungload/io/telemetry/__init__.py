"""Telemetry over zenoh, shared by the companion and the SITL (docs/telemetry.md); it never imports `companion`.

One concern per module:

* `config`: the ``[telemetry]`` section (`TelemetryConfig`, `validate`) and the publishing programs' flags (`add_arguments`, `apply_arguments`);
* `session`: `zenoh_config`, the one place a zenoh configuration is made (scouting off, loopback only
  unless allowed; the endpoint grammar is `slungload.io.endpoints`);
* `schema`: key expressions, topics, typed fields, `encode` and the checking `decode`;
* `sender`: `Decimator` (a topic's rate) and `Sender` (a background thread fed by a bounded queue, which also
  answers queries for the latest status and the recent events);
* `publisher`: `PublisherBase` and the SITL's `TruthPublisher` (``slungload/<vehicle>/truth``).

The companion's control-loop publisher is `companion.telemetry.TelemetryPublisher`.  The names other
modules use are exported here.
"""

from slungload.io.telemetry.config import (
    DEFAULT_ENDPOINT, DEFAULT_RATES, DEFAULT_VEHICLE, MODES, PACES, TelemetryConfig, add_arguments, apply_arguments,
    check_vehicle_id, validate,
)
from slungload.io.telemetry.publisher import PublisherBase, TruthPublisher
from slungload.io.telemetry.schema import (
    DIST_FIELDS, EVENT_HISTORY, HEADER, KEY_PREFIX, ORIGINS, QUERYABLE_TOPICS, SCHEMA, SCHEMA_VERSION, SEVERITIES,
    SOURCES, STATE_FIELDS, TOPICS, Field, Kind, PayloadError, check_extra, control_body, decode, encode, json_number, key_expr, reference_body, state3d_fields,
    state_body, truth_body,
)
from slungload.io.telemetry.sender import Decimator, Sender
from slungload.io.telemetry.session import RETRY_S, error_text, zenoh_config

__all__ = [
    "DEFAULT_ENDPOINT", "DEFAULT_RATES", "DEFAULT_VEHICLE", "MODES", "PACES", "TelemetryConfig", "add_arguments",
    "apply_arguments", "check_vehicle_id", "validate",
    "PublisherBase", "TruthPublisher",
    "DIST_FIELDS", "EVENT_HISTORY", "HEADER", "KEY_PREFIX", "ORIGINS", "QUERYABLE_TOPICS", "SCHEMA", "SCHEMA_VERSION",
    "SEVERITIES", "SOURCES", "STATE_FIELDS", "TOPICS", "Field", "Kind", "PayloadError", "check_extra", "control_body", "decode", "encode", "json_number",
    "key_expr", "reference_body", "state3d_fields", "state_body", "truth_body",
    "Decimator", "Sender",
    "RETRY_S", "error_text", "zenoh_config",
]
