"""The SITL's configuration: the world and the `[sitl]` settings of a scenario validated as a whole.

The scenario file is read and validated by `slungload.io.config` against the
one schema (`slungload.io.schema`, where the `[sitl]` keys are defined with
their units; docs/sitl.md lists them), so the SITL refuses a typo in
`[controller]` as the companion does.  The settings are the schema's mutable
`SitlSettings`, so a PARAM_SET changes the running SITL.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from slungload.io import config as scenario_files
from slungload.io.schema import SitlSettings
from slungload.io.telemetry import TelemetryConfig
from slungload.scenario import World


@dataclass
class SitlConfig:
    world: World
    settings: SitlSettings  # lockstep_rate_hz defaults to [controller].rate_hz
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)  # [telemetry]: where the truth goes


def load(source, overrides=None) -> SitlConfig:
    """Read and validate a scenario (a path or a shipped name) with `overrides` (dotted key -> value)."""
    resolved = scenario_files.load(source, overrides)
    cfg = resolved.config
    return SitlConfig(world=scenario_files.world(resolved), settings=cfg.sitl, telemetry=cfg.telemetry.build())
