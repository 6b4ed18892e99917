"""The companion's configuration: the shared world (`slungload.scenario`) plus the controller.

A bad config fails before anything runs, with a message that names the key
(`slungload.errors.ConfigError`).  The schema, with units, is documented in
docs/configuration.md and in the shipped files under configs/.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from slungload.io.config import MISSING, Section, read_document
from slungload.errors import ConfigError
from slungload.scenario import World, parse_world
from slungload.io.telemetry import parse_section as parse_telemetry

from companion.controllers import (
    Channel, Controller, LqrController, LqrSettings, SlidingModeController, SlidingModeSettings, paper_settings,
)
from companion.controllers.gains import surface_coefficients
from companion.controllers.sliding import SWITCHING

CONTROLLER_TYPES = ("paper", "improved", "lqr")


@dataclass(frozen=True)
class ControllerSpec:
    type: str  # paper | improved | lqr
    rate_hz: float
    sliding: SlidingModeSettings | None = None
    lqr: LqrSettings | None = None


@dataclass
class Scenario(World):
    """The world plus the controller that flies it."""

    controller: ControllerSpec = None
    raw: dict = field(repr=False, default_factory=dict)  # the document as read
    settings: dict = field(repr=False, default_factory=dict)  # validated companion sections: mavlink, mission, ...

    def build_controller(self) -> Controller:
        c = self.controller
        if c.type == "lqr":
            return LqrController(c.lqr, self.model, c.rate_hz, self.limits.u1_max, self.limits.tau_max)
        return SlidingModeController(c.sliding, self.model, c.rate_hz, self.limits.u1_max, self.limits.tau_max,
                                     name=c.type)


def _channel(sec: Section, order: int) -> Channel:
    integral = sec.boolean("integral", False)
    surface = surface_coefficients(sec.data, "gains", "poles", order + int(integral), sec.path)
    sec.raw("gains", None), sec.raw("poles", None)
    switching = sec.string("switching", choices=tuple(SWITCHING))
    ch = Channel(
        surface=tuple(surface), integral=integral, switching=switching,
        rho=sec.number("rho", 0.0 if switching == "super_twisting" else MISSING, nonneg=True),
        phi=sec.number("phi", 1.0 if switching != "boundary" else MISSING, positive=True),
        k1=sec.number("k1", 0.0 if switching != "super_twisting" else MISSING, nonneg=True),
        k2=sec.number("k2", 0.0 if switching != "super_twisting" else MISSING, nonneg=True),
        q=sec.number("q", 0.0, nonneg=True),
        compensate=sec.boolean("compensate", True),
        **({"observer": sec.number("observer", 0.0, nonneg=True)} if order == 5 else {}),
    )
    sec.done()
    return ch


def _controller_table(sub: Section, ctype: str) -> dict:
    if ctype == "paper":
        lam = sub.number("lambda", positive=True)
        gammas = surface_coefficients(sub.data, "sigma_gains", "sigma_poles", 5, sub.path)
        sub.raw("sigma_gains", None), sub.raw("sigma_poles", None)
        out = {"sliding": paper_settings(lam, sub.number("rho", positive=True), sub.number("rho1", positive=True),
                                         gammas)}
    elif ctype == "improved":
        out = {"sliding": SlidingModeSettings(altitude=_channel(sub.table("altitude"), 1),
                                              flat=_channel(sub.table("flat"), 5))}
    else:
        out = {"lqr": LqrSettings(q=tuple(sub.numbers("q", 10)), r=tuple(sub.numbers("r", 2)))}
    sub.done()
    return out


def parse_controller(sec: Section, plant_rate: float) -> ControllerSpec:
    ctype = sec.string("type", choices=CONTROLLER_TYPES)
    rate = sec.number("rate_hz", positive=True)
    ratio = plant_rate / rate
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ConfigError(sec.key("rate_hz"),
                          f"controller rate {rate:g} Hz must divide the plant rate {plant_rate:g} Hz")
    # Tables for the other types may stay in the file (users switch `type`); they are validated too.
    spec = {}
    for other in CONTROLLER_TYPES:
        sub = sec.table(other, required=other == ctype)
        if sub is not None:
            table = _controller_table(sub, other)
            if other == ctype:
                spec = table
    sec.done()
    return ControllerSpec(type=ctype, rate_hz=rate, **spec)


def _mavlink_sections() -> dict:
    from companion.mavlink.settings import parse_mavlink, parse_mission

    return {"mavlink": parse_mavlink, "mission": parse_mission}


# Sections the companion owns besides [controller]: name -> validator(Section) returning its settings.
OTHER_SECTIONS: dict[str, object] = {"telemetry": parse_telemetry}


def parse(data: dict, path: str = "<config>") -> Scenario:
    """Validate a parsed TOML document and build the scenario."""
    world = parse_world(data, path)
    top = Section(data, "")
    controller = parse_controller(top.table("controller"), world.plant_rate_hz)
    settings = {}
    for sect, validate in {**_mavlink_sections(), **OTHER_SECTIONS}.items():
        settings[sect] = validate(Section(data.get(sect, {}), sect))
    return Scenario(**world.__dict__, controller=controller, raw=data, settings=settings)


def load(path: str | Path, controller: str | None = None) -> Scenario:
    """Read and validate a TOML config file, optionally flown by another controller type.

    With `controller`, its `[controller.<type>]` table must be in the file.
    """
    if controller is None:
        return parse(read_document(path), str(path))
    scn = parse(read_document(path), str(path))  # validate the file as it is first
    data = read_document(path)
    data["controller"]["type"] = controller
    if controller not in data["controller"]:
        raise ConfigError(f"controller.{controller}", f"--controller {controller} needs a [controller.{controller}] "
                                                      f"table in {path}")
    out = parse(data, str(path))
    out.name = f"{scn.name}-{controller}" if controller != scn.controller.type else scn.name
    return out
