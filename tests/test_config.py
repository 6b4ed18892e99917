"""Scenario configs: one schema for every program, errors that name the key, extends, overrides, shipped names."""

import argparse
import copy
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from companion import config
from sitl import config as sitl_config
from slungload.errors import ConfigError
from slungload.io.config import (
    apply_overrides, locate, merge, parse_override, read_document, render, shipped_names, validate,
)

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = {"paper", "improved", "lqr", "demo", "transport", "wind", "mismatch", "cascade", "px4", "ardupilot", "demo3d",
           "demo3d_usb"}


def paper():
    return read_document("paper")


def run_cli(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "companion.cli", *args], capture_output=True, text=True, cwd=cwd)


def run_sitl(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "sitl.cli", *args, "--mavlink", "udpout:127.0.0.1:9"],
                          capture_output=True, text=True, cwd=cwd, timeout=60)


def one_clean_line(r, prog, *needles):
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert r.stderr.startswith(f"{prog}: error: "), r.stderr
    for n in needles:
        assert n in r.stderr, r.stderr


def test_every_shipped_config_is_valid():
    assert set(shipped_names()) == SHIPPED
    for name in shipped_names():
        scn = config.load(name)
        if scn.config.world.model == "3d":
            scn.build_controller3d()
        else:
            scn.build_controller()
        assert scn.name == name


def test_paper_scenario_values():
    scn = config.load(ROOT / "configs" / "paper.toml")
    assert (scn.model.M, scn.model.m_c, scn.model.l, scn.model.g, scn.model.I_theta) == (0.5, 0.2, 0.3, 9.8, 0.1)
    assert scn.controller.rate_hz == 1000 and scn.plant_rate_hz == 2000 and scn.duration == 100
    assert [d.channel for d in scn.disturbances] == ["d_x", "d_z"]
    assert scn.disturbance_start == 50.0
    assert scn.controller.sliding.flat.surface == (10.0, 40.0, 80.0, 80.0, 32.0)


def mutate(fn):
    d = copy.deepcopy(paper())
    fn(d)
    return d


BAD = [
    (lambda d: d["vehicle"].update(mass=1.0), "vehicle.mass", "unknown key"),
    (lambda d: d["vehicle"].pop("l"), "vehicle.l", "missing"),
    (lambda d: d["vehicle"].update(M="heavy"), "vehicle.M", "expected a number, got 'heavy'"),
    (lambda d: d["vehicle"].update(M=True), "vehicle.M", "expected a number, got True"),
    (lambda d: d["vehicle"].update(M=-0.5), "vehicle.M", "must be positive, got -0.5"),
    (lambda d: d["vehicle"].update(l=0.0), "vehicle.l", "positive"),
    (lambda d: d["plant"].update(m_c=-1.0), "plant.m_c", "positive"),
    (lambda d: d.update(world={"model": "3D"}), "world.model", "one of planar, 3d"),
    (lambda d: d["vehicle"].update(J=[0.05, 0.1]), "vehicle.J", "expected 3 values"),
    (lambda d: d["vehicle"].update(J=[0.05, 0.0, 0.2]), "vehicle.J[1]", "positive"),
    (lambda d: d["vehicle"].update(J=[0.05, 0.12, 0.2]), "vehicle.J", "must equal the pitch inertia I_theta = 0.1"),
    (lambda d: d["plant"].update(J=[0.05, 0.12, 0.2]), "plant.J", "must equal the pitch inertia I_theta = 0.1"),
    (lambda d: d["vehicle"].update(J=[0.05, 0.1, 0.2]) or d["plant"].update(I_theta=0.12), "plant.I_theta",
     "set plant.J too"),
    (lambda d: d["controller"]["paper"].update(sigma_poles=[-2, -2, 2, -2, -2]), "controller.paper.sigma_poles",
     "not Hurwitz"),
    (lambda d: d["controller"]["paper"].update(sigma_gains=[1, 1, 1, 1, 1]), "controller.paper.sigma_gains",
     "exactly one"),
    (lambda d: d["controller"]["improved"]["flat"].update(poles=[-3.0] * 5), "controller.improved.flat.poles",
     "expected 6 values"),
    (lambda d: d["controller"]["improved"]["flat"].update(rho=-1), "controller.improved.flat.rho",
     "must be >= 0, got -1"),
    (lambda d: d["controller"]["improved"]["altitude"].pop("phi"), "controller.improved.altitude.phi", "missing"),
    (lambda d: d["controller"]["improved"]["altitude"].update(observer=1.0), "controller.improved.altitude.observer",
     "unknown key"),
    (lambda d: d["controller"].update(rate_hz=300.0), "controller.rate_hz", "divide"),
    (lambda d: d["controller"].update(type="pid"), "controller.type", "one of"),
    (lambda d: d["controller"].pop("lqr") and d["controller"].update(type="lqr"), "controller.lqr", "missing"),
    (lambda d: d["reference"]["F"].update(kind="square"), "reference.F.kind", "one of"),
    (lambda d: d["reference"]["F"].update(period=0), "reference.F.period", "positive"),
    (lambda d: d["reference"]["F"].update(value=1.0), "reference.F.value", "unknown key"),
    (lambda d: d["disturbance"][0].update(channel="dx"), "disturbance[0].channel", "did you mean d_x?"),
    (lambda d: d["disturbance"][1].update(seed=1.5), "disturbance[1].seed", "integer"),
    (lambda d: d["disturbance"][1].update(stop=10.0), "disturbance[1].stop", "must be after start"),
    (lambda d: d["initial"].update(mode="state"), "initial.state", "missing"),
    (lambda d: d.update(extra={}), "extra", "unknown section"),
    (lambda d: d["controller"]["improved"]["flat"].update(switching="bang"), "controller.improved.flat.switching",
     "one of"),
    (lambda d: d["sitl"].update(personality="arducopter"), "sitl.personality", "did you mean ardupilot?"),
    (lambda d: d["sitl"].update(lockstep_rate_hz=300.0), "sitl.lockstep_rate_hz", "must divide plant.rate_hz"),
    (lambda d: d.update(mavlink={"setpoint": "torque"}), "mavlink.setpoint", "one of"),
    (lambda d: d.update(mission={"preroll_s": 1.0}), "mission.preroll_s", "must be >= 1.05"),
    (lambda d: d.update(telemetry={"mode": "multicast"}), "telemetry.mode", "one of"),
    (lambda d: d.update(telemetry={"connect": ["tcp/8.8.8.8:7447"]}), "telemetry.connect[0]", "not a loopback"),
    (lambda d: d.update(extends="paper.toml"), "extends", "resolved when a file is read"),
]


def test_world_model_and_inertia_defaults():
    cfg = validate(paper(), "paper.toml")
    assert cfg.world.model == "planar"
    # J defaults to I_theta about all three axes; the world's J to the vehicle's, or to a replaced plant.I_theta.
    assert cfg.vehicle.inertia() == (0.1, 0.1, 0.1) and cfg.plant.inertia(cfg.vehicle) == (0.1, 0.1, 0.1)
    cfg = validate(mutate(lambda d: d.update(world={"model": "3d"}) or d["vehicle"].update(J=[0.05, 0.1, 0.2])),
                   "paper.toml")
    assert cfg.world.model == "3d"
    assert cfg.vehicle.inertia() == (0.05, 0.1, 0.2) and cfg.plant.inertia(cfg.vehicle) == (0.05, 0.1, 0.2)
    cfg = validate(mutate(lambda d: d["plant"].update(I_theta=0.12)), "paper.toml")
    assert cfg.plant.inertia(cfg.vehicle) == (0.12, 0.12, 0.12)
    cfg = validate(mutate(lambda d: d["plant"].update(J=[0.06, 0.1, 0.3])), "paper.toml")
    assert cfg.plant.inertia(cfg.vehicle) == (0.06, 0.1, 0.3) and cfg.vehicle.inertia() == (0.1, 0.1, 0.1)


@pytest.mark.parametrize("fn,key,words", BAD)
def test_bad_config_names_the_key(fn, key, words):
    with pytest.raises(ConfigError) as exc:
        config.parse(mutate(fn))
    assert exc.value.key == key, str(exc.value)
    assert words in str(exc.value)


def test_a_typo_is_named_with_a_suggestion_not_only_the_key_it_hides():
    d = mutate(lambda d: d["controller"]["paper"].update(rhoo1=d["controller"]["paper"].pop("rho1")))
    with pytest.raises(ConfigError) as exc:
        config.parse(d)
    assert str(exc.value) == "controller.paper.rhoo1: unknown key (did you mean rho1?)"
    d = mutate(lambda d: d.update(controlller=d.pop("controller")))
    with pytest.raises(ConfigError) as exc:
        config.parse(d)
    assert str(exc.value) == "controlller: unknown section (did you mean controller?)"
    with pytest.raises(ConfigError) as exc:
        config.parse(mutate(lambda d: d["sitl"].setdefault("failsafe", {}).update(ofboard_loss_s=1.0)))
    assert str(exc.value) == "sitl.failsafe.ofboard_loss_s: unknown key (did you mean offboard_loss_s?)"


@pytest.mark.parametrize("key", ["controller.rate_hz", "vehicle.M", "plant.rate_hz", "reference.z.offset",
                                 "disturbance[0].low", "sitl.lockstep_rate_hz", "sitl.noise.position",
                                 "mavlink.link_lost_s", "telemetry.flush_interval", "controller.improved.flat.q"])
@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_nan_and_inf_are_refused_everywhere(key, value):
    doc = apply_overrides(paper(), {key: value})
    for load in (config.parse, lambda d: validate(d, "paper.toml")):
        with pytest.raises(ConfigError) as exc:
            load(doc)
        assert exc.value.key == key and "must be finite" in str(exc.value)


def test_every_program_validates_the_whole_scenario(tmp_path):
    typo = tmp_path / "typo.toml"
    typo.write_text('extends = "paper"\n[controller.paper]\nrhoo1 = 1.0\n')
    with pytest.raises(ConfigError, match=r"controller\.paper\.rhoo1: unknown key \(did you mean rho1\?\)"):
        sitl_config.load(typo)
    one_clean_line(run_sitl("--config", str(typo)), "sitl", "controller.paper.rhoo1: unknown key (did you mean rho1?)")
    # rate_hz = nan used to fall back to a 250 Hz lockstep in the SITL.
    nan = tmp_path / "nan.toml"
    nan.write_text('extends = "paper"\n[controller]\nrate_hz = nan\n')
    one_clean_line(run_sitl("--config", str(nan)), "sitl", "controller.rate_hz: must be finite, got nan")
    one_clean_line(run_cli("simulate", "--config", "paper", "--set", "sitl.personality=arducopter", "--out",
                           str(tmp_path / "o")), "companion", "sitl.personality: must be one of px4, ardupilot")
    assert not (tmp_path / "o").exists()


# ----------------------------------------------------------------------------------------------------- extends

def test_extends_merges_tables_and_replaces_arrays(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "base.toml").write_text('extends = "paper"\nname = "base"\n[controller]\ntype = "improved"\n'
                                                '[controller.improved.flat]\nq = 10.0\n')
    child = tmp_path / "child.toml"
    child.write_text('extends = "sub/base.toml"\n[controller.improved.flat]\nobserver = 5.0\n'
                     '[[disturbance]]\nchannel = "fx"\nkind = "constant"\nvalue = 0.1\n'
                     '[reference.z]\nkind = "hold"\nvalue = 2.0\n')
    doc = read_document(child)
    assert doc["name"] == "child"  # the stem; a name is not inherited
    flat = doc["controller"]["improved"]["flat"]
    assert (flat["q"], flat["observer"], flat["rho"]) == (10.0, 5.0, 1.0)  # base, child, paper: merged key by key
    assert doc["controller"]["type"] == "improved" and doc["controller"]["paper"] == paper()["controller"]["paper"]
    assert doc["disturbance"] == [{"channel": "fx", "kind": "constant", "value": 0.1}]  # arrays replaced whole
    assert doc["reference"]["z"] == {"kind": "hold", "value": 2.0}  # a new kind replaces its table whole
    assert doc["reference"]["F"] == paper()["reference"]["F"]
    scn = config.load(child)
    assert scn.name == "child" and scn.controller.sliding.flat.observer == 5.0 and len(scn.disturbances) == 1


def test_merge_keeps_its_inputs():
    base = {"a": {"b": 1, "c": [1, 2]}, "d": 1}
    over = {"a": {"c": [3]}, "e": 2}
    assert merge(base, over) == {"a": {"b": 1, "c": [3]}, "d": 1, "e": 2}
    assert base == {"a": {"b": 1, "c": [1, 2]}, "d": 1} and over == {"a": {"c": [3]}, "e": 2}


def test_extends_cycles_and_bad_bases_are_refused(tmp_path):
    (tmp_path / "a.toml").write_text('extends = "b.toml"\n')
    (tmp_path / "b.toml").write_text('extends = "a.toml"\n')
    with pytest.raises(ConfigError) as exc:
        read_document(tmp_path / "a.toml")
    assert exc.value.key == "extends" and "cycle" in str(exc.value) and "b.toml" in str(exc.value)
    (tmp_path / "self.toml").write_text('extends = "self.toml"\n')
    with pytest.raises(ConfigError, match="cycle"):
        read_document(tmp_path / "self.toml")
    (tmp_path / "nobase.toml").write_text('extends = "nope.toml"\n')
    with pytest.raises(ConfigError, match="cannot read config nope.toml"):
        read_document(tmp_path / "nobase.toml")
    (tmp_path / "num.toml").write_text("extends = 3\n")
    with pytest.raises(ConfigError, match="extends: expected a file name"):
        read_document(tmp_path / "num.toml")
    one_clean_line(run_cli("config", "show", str(tmp_path / "a.toml")), "companion", "extends: cycle")


def test_shipped_configs_state_only_what_differs_and_resolve_as_before():
    lines = {n: [ln for ln in (ROOT / "configs" / f"{n}.toml").read_text().splitlines()
                 if ln.strip() and not ln.startswith("#")] for n in SHIPPED}
    assert all(len(lines[n]) <= 3 for n in ("improved", "lqr"))
    for name in SHIPPED - {"paper"}:
        assert lines[name][0].startswith("extends = "), name
    base = paper()
    for name in ("improved", "lqr"):
        doc = read_document(name)
        assert doc["controller"].pop("type") == name and doc.pop("name") == name
        expected = copy.deepcopy(base)
        expected["controller"].pop("type"), expected.pop("name")
        assert doc == expected


# --------------------------------------------------------------------------------------------------- overrides

def test_overrides_change_the_document_before_validation(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('extends = "paper"\n[controller]\nrate_hz = 300.0\n')  # does not divide 2000 Hz
    with pytest.raises(ConfigError, match="controller.rate_hz: must divide"):
        config.load(bad)
    scn = config.load(bad, overrides={"controller.rate_hz": 500, "controller.type": "lqr",
                                      "sitl.lockstep_rate_hz": 500, "disturbance[1].seed": 7})
    assert scn.controller.rate_hz == 500 and scn.controller.type == "lqr" and scn.disturbances[1].seed == 7
    assert scn.config.sitl.lockstep_rate_hz == 500
    assert bad.read_text() == 'extends = "paper"\n[controller]\nrate_hz = 300.0\n'
    with pytest.raises(ConfigError, match=r"^sitl\.lockstep_rate_hz: must divide plant\.rate_hz"):
        config.load("paper", overrides=[("sitl.lockstep_rate_hz", 300)])
    with pytest.raises(ConfigError, match=r"^disturbance\[5\]: no such element \(the array has 2\)"):
        apply_overrides(paper(), {"disturbance[5].seed": 1})
    with pytest.raises(ConfigError, match=r"^controller\.type: is not a table"):
        apply_overrides(paper(), {"controller.type.x": 1})
    doc = paper()
    apply_overrides(doc, {"vehicle.M": 1.0})
    assert doc["vehicle"]["M"] == 0.5  # a copy is changed


def test_set_values_are_toml_values_or_strings():
    assert parse_override("sitl.lockstep_rate_hz=500") == ("sitl.lockstep_rate_hz", 500)
    assert parse_override("controller.type=lqr") == ("controller.type", "lqr")
    assert parse_override('controller.type="lqr"') == ("controller.type", "lqr")
    assert parse_override("initial.state=[0, 0, 2, 0, 0, 0, 0, 0]")[1] == [0, 0, 2, 0, 0, 0, 0, 0]
    assert parse_override("telemetry.enabled=false") == ("telemetry.enabled", False)
    assert parse_override("a.b = 1.5") == ("a.b", 1.5)
    for bad in ("novalue", "=3"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_override(bad)


def test_controller_flag_is_an_override_with_its_own_error(tmp_path):
    scn = config.load("paper", "lqr", overrides={"simulation.duration": 5.0})
    assert scn.controller.type == "lqr" and scn.name == "paper-lqr" and scn.duration == 5.0
    assert config.load("improved", "improved").name == "improved"
    text = (ROOT / "configs" / "paper.toml").read_text()
    cut = tmp_path / "nolqr.toml"
    cut.write_text(re.sub(r"\[controller\.lqr\].*?\n\n", "", text, flags=re.S))
    assert "controller.lqr" not in cut.read_text()
    with pytest.raises(ConfigError) as exc:
        config.load(cut, "lqr")
    assert exc.value.key == "controller.lqr" and "--controller lqr needs a [controller.lqr] table" in str(exc.value)


def test_set_on_every_command_that_takes_a_config(tmp_path):
    r = run_cli("simulate", "--config", "paper", "--set", "simulation.duration=0.2", "--set",
                "controller.type=lqr", "--out", str(tmp_path / "o"), "--no-plots")
    assert r.returncode == 0, r.stderr
    assert "controller lqr" in r.stderr and "0.2 s" in r.stderr
    one_clean_line(run_cli("run", "--connect", "udpout:127.0.0.1:9", "--config", "demo", "--set",
                           "mavlink.setpoint=torque"), "companion", "mavlink.setpoint: must be one of")
    one_clean_line(run_cli("demo", "--out", str(tmp_path / "d"), "--set", "controller.rate_hz=300"), "companion",
                   "controller.rate_hz: must divide")
    one_clean_line(run_sitl("--config", "paper", "--set", "sitl.noise.position=-1"), "sitl",
                   "sitl.noise.position: must be >= 0, got -1")
    r = run_cli("simulate", "--config", "paper", "--set", "novalue", "--out", str(tmp_path / "o2"))
    assert r.returncode == 2 and "expected KEY=VALUE" in r.stderr and "Traceback" not in r.stderr


# ------------------------------------------------------------------------------------------ shipped, and shown

def test_configs_are_named_by_path_or_shipped_name(tmp_path):
    assert locate("paper") == locate("paper.toml") == locate(ROOT / "configs" / "paper.toml").resolve()
    assert config.load("wind").config == config.load(ROOT / "configs" / "wind.toml").config
    with pytest.raises(ConfigError) as exc:
        locate("papr")
    assert "cannot read config papr" in str(exc.value) and "paper" in str(exc.value)
    local = tmp_path / "paper"  # a file given by path wins over the shipped name
    local.write_text('extends = "paper.toml"\nname = "mine"\n')
    assert config.load(local).name == "mine"
    r = run_cli("config", "show", "transport", cwd=tmp_path)  # outside the checkout
    assert r.returncode == 0, r.stderr
    assert 'name = "transport"' in r.stdout


def test_config_show_prints_every_leaf_with_its_unit_as_toml_that_flies_the_same():
    r = run_cli("config", "show", "mismatch", "--set", "controller.improved.flat.observer=12.5")
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert re.search(r"^\[plant\]\n(#.*\n)*m_c = 0\.25 +# kg, payload mass", out, re.M), out
    assert re.search(r"^observer = 12\.5 +# rad/s, bandwidth of the swing disturbance observer", out, re.M)
    assert re.search(r"^offboard_loss_s = 1\.0 +# s, PX4 COM_OF_LOSS_T$", out, re.M)  # a default, shown
    assert re.search(r"^lockstep_rate_hz = 1000\.0 +# Hz, ", out, re.M)  # resolved from controller.rate_hz
    assert not re.search(r"^extends", out, re.M)
    for name in SHIPPED:
        resolved = config.load(name)
        shown = tomllib.loads(render(resolved.config))
        assert validate(shown, f"{name}.toml") == resolved.config, name


def test_every_package_is_installed():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(project["packages"])
    on_disk = {".".join(p.parent.relative_to(ROOT).parts) for top in ("companion", "sitl", "slungload")
               for p in (ROOT / top).rglob("__init__.py")}
    assert on_disk | {"slungload.configs"} == listed
    assert project["package-dir"] == {"slungload.configs": "configs"}


def test_cli_reports_a_bad_config_without_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text((ROOT / "configs" / "paper.toml").read_text().replace("M = 0.5 ", "M = -0.5 "))
    out = run_cli("simulate", "--config", str(bad), "--out", str(tmp_path / "o"))
    one_clean_line(out, "companion", "vehicle.M: must be positive")
    assert not (tmp_path / "o").exists()  # nothing ran


def test_cli_reports_unreadable_and_invalid_toml(tmp_path):
    f = tmp_path / "x.toml"
    f.write_text("[vehicle\nM=1")
    one_clean_line(run_cli("simulate", "--config", str(f), "--out", str(tmp_path / "o")), "companion",
                   "not valid TOML")
    one_clean_line(run_cli("simulate", "--config", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o")),
                   "companion", "cannot read config")


def test_cli_rejects_bad_arguments():
    out = run_cli("simulate", "--config", "configs/paper.toml", "--out", "/tmp/x", "--duration", "-3")
    assert out.returncode == 2 and "--duration" in out.stderr and "Traceback" not in out.stderr


def test_results_groups_configs_by_their_resolved_documents():
    from companion.studies.results import _scenario_key

    groups = {}
    for name in sorted(SHIPPED):
        groups.setdefault(_scenario_key(ROOT / "configs" / f"{name}.toml"), []).append(name)
    assert sorted(groups.values()) == [["ardupilot"], ["cascade"], ["demo"], ["demo3d"], ["demo3d_usb"],
                                       ["improved", "lqr", "paper"],
                                       ["mismatch"], ["px4"], ["transport"], ["wind"]]
