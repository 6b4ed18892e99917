"""The companion's configuration: the shared world (`slungload.scenario`) plus the controller.

A scenario file is read, resolved (`extends`, overrides) and validated as a
whole by `slungload.io.config` against `slungload.io.schema`; a bad config fails
before anything runs, with a message that names the key
(`slungload.errors.ConfigError`).  Here the controller is designed from its
table: surfaces from gains or poles (refused if not Hurwitz), and the tables
of every type present are designed too, so switching `controller.type` never
meets a bad table late.  The schema, with units, is in docs/configuration.md
and `companion config show`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from slungload.errors import ConfigError
from slungload.io import config as scenario_files
from slungload.scenario import World

from companion.controllers import (
    Cascade3DController, Cascade3DSettings, CascadeController, CascadeSettings, Channel, Controller, LqrController,
    LqrSettings, SlidingModeController, SlidingModeSettings, paper_settings,
)
from companion.controllers.gains import surface_coefficients


@dataclass(frozen=True)
class ControllerSpec:
    type: str  # paper | improved | lqr | cascade
    rate_hz: float
    sliding: SlidingModeSettings | None = None
    lqr: LqrSettings | None = None
    cascade: CascadeSettings | None = None
    cascade3d: Cascade3DSettings | None = None


@dataclass
class Scenario(World):
    """The world plus the controller that flies it."""

    controller: ControllerSpec = None
    raw: dict = field(repr=False, default_factory=dict)  # the document after extends and overrides
    settings: dict = field(repr=False, default_factory=dict)  # validated companion sections: mavlink, mission, ...
    config: object = field(repr=False, default=None)  # the validated slungload.io.schema.ScenarioConfig

    def build_controller(self) -> Controller:
        c = self.controller
        if c.type == "lqr":
            return LqrController(c.lqr, self.model, c.rate_hz, self.limits.u1_max, self.limits.tau_max)
        if c.type == "cascade":
            return CascadeController(c.cascade, self.model, c.rate_hz, self.limits.u1_max, self.limits.tau_max)
        return SlidingModeController(c.sliding, self.model, c.rate_hz, self.limits.u1_max, self.limits.tau_max,
                                     name=c.type)

    def build_controller3d(self) -> Cascade3DController:
        """The 3D world's controller: the cascade on both horizontal axes, the altitude and the yaw."""
        c = self.controller
        if self.config.world.model != "3d":
            raise ConfigError("world.model", f"the 3D controller flies the 3D world, not {self.config.world.model!r}")
        if c.type != "cascade":
            raise ConfigError("controller.type", f"the 3D world is flown by the cascade, not {c.type!r}")
        if c.cascade3d.body_force and self.settings["estimator"].swing != "imu":
            raise ConfigError("controller.cascade.body_force", "\"estimate\" feeds the swing estimator's force on "
                                                               "the body forward: set estimator.swing = \"imu\"")
        return Cascade3DController(c.cascade3d, self.model, c.rate_hz, self.limits.u1_max)


def _surface(table, gains: str, poles: str, order: int, key: str):
    given = {k: getattr(table, k) for k in (gains, poles) if getattr(table, k) is not None}
    return surface_coefficients(given, gains, poles, order, key)


def _channel(ch, order: int, key: str) -> Channel:
    surface = _surface(ch, "gains", "poles", order + int(ch.integral), key)
    return Channel(surface=tuple(surface), integral=ch.integral, switching=ch.switching, rho=ch.rho, phi=ch.phi,
                   k1=ch.k1, k2=ch.k2, q=ch.q, compensate=ch.compensate,
                   **({"observer": ch.observer} if order == 5 else {}))


def _design(ctype: str, table) -> dict:
    key = f"controller.{ctype}"
    if ctype == "paper":
        gammas = _surface(table, "sigma_gains", "sigma_poles", 5, key)
        return {"sliding": paper_settings(table.lambda_, table.rho, table.rho1, gammas)}
    if ctype == "improved":
        return {"sliding": SlidingModeSettings(altitude=_channel(table.altitude, 1, f"{key}.altitude"),
                                               flat=_channel(table.flat, 5, f"{key}.flat"))}
    if ctype == "cascade":
        cascade = CascadeSettings(flat=tuple(_surface(table, "gains", "poles", 5, key)),
                                  altitude=tuple(_surface(table, "altitude_gains", "altitude_poles", 3, key)),
                                  tilt_max=table.tilt_max, observer=table.observer)
        return {"cascade": cascade, "cascade3d": Cascade3DSettings(cascade, yaw_hold=table.yaw == "hold",
                                                                      body_force=table.body_force == "estimate",
                                                                      body_force_bandwidth=table.body_force_bandwidth)}
    return {"lqr": LqrSettings(q=tuple(table.q), r=tuple(table.r))}


def controller_spec(c) -> ControllerSpec:
    """Design the controller of a validated [controller] (and check the tables of the other types)."""
    spec = {}
    for ctype in ("paper", "improved", "lqr", "cascade"):
        table = getattr(c, ctype)
        if table is not None:
            designed = _design(ctype, table)
            if ctype == c.type:
                spec = designed
    return ControllerSpec(type=c.type, rate_hz=c.rate_hz, **spec)


def build(resolved: scenario_files.Resolved) -> Scenario:
    """The scenario of a validated file."""
    cfg = resolved.config
    world = scenario_files.world(resolved)
    settings = {"mavlink": cfg.mavlink, "mission": cfg.mission, "telemetry": cfg.telemetry.build(),
                "estimator": cfg.estimator}
    return Scenario(**world.__dict__, controller=controller_spec(cfg.controller), raw=resolved.document,
                    settings=settings, config=cfg)


def parse(data: dict, path: str = "<config>") -> Scenario:
    """Validate a parsed TOML document (without `extends`) and build the scenario."""
    return build(scenario_files.Resolved(path, data, scenario_files.validate(data, path)))


def load(path: str | Path, controller: str | None = None, overrides=None) -> Scenario:
    """Read and validate a scenario (a path or a shipped name) with `overrides`, optionally flown by another
    controller type (an override of controller.type; its `[controller.<type>]` table must be in the file)."""
    resolved = scenario_files.load(path, overrides)
    scn = build(resolved)
    if controller is None:
        return scn
    if not isinstance(resolved.document.get("controller"), dict) or controller not in resolved.document["controller"]:
        raise ConfigError(f"controller.{controller}", f"--controller {controller} needs a [controller.{controller}] "
                                                      f"table in {resolved.path}")
    out = build(scenario_files.load(resolved.path, [*_pairs(overrides), ("controller.type", controller)]))
    out.name = f"{scn.name}-{controller}" if controller != scn.controller.type else scn.name
    return out


def _pairs(overrides) -> list:
    return list(overrides.items()) if isinstance(overrides, dict) else list(overrides or ())
