"""A bad config fails before anything runs, with a message that names the key."""

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from companion import config
from slungload.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent


def paper():
    return tomllib.loads((ROOT / "configs" / "paper.toml").read_text())


def test_every_shipped_config_is_valid():
    paths = sorted((ROOT / "configs").glob("*.toml"))
    assert {p.stem for p in paths} >= {"paper", "improved", "lqr", "transport", "wind", "mismatch"}
    for p in paths:
        scn = config.load(p)
        scn.build_controller()


def test_paper_scenario_values():
    scn = config.load(ROOT / "configs" / "paper.toml")
    assert (scn.model.M, scn.model.m_c, scn.model.l, scn.model.g, scn.model.I_theta) == (0.5, 0.2, 0.3, 9.8, 0.1)
    assert scn.controller.rate_hz == 1000 and scn.plant_rate_hz == 2000 and scn.duration == 100
    assert [d.channel for d in scn.disturbances] == ["d_x", "d_z"]
    assert scn.disturbance_start == 50.0
    assert scn.controller.sliding.flat.surface == (10.0, 40.0, 80.0, 80.0, 32.0)


def mutate(fn):
    d = paper()
    fn(d)
    return d


BAD = [
    (lambda d: d["vehicle"].update(mass=1.0), "vehicle.mass", "unknown key"),
    (lambda d: d["vehicle"].pop("l"), "vehicle.l", "missing"),
    (lambda d: d["vehicle"].update(M="heavy"), "vehicle.M", "expected a number"),
    (lambda d: d["vehicle"].update(M=-0.5), "vehicle.M", "positive"),
    (lambda d: d["vehicle"].update(l=0.0), "vehicle.l", "positive"),
    (lambda d: d["plant"].update(m_c=-1.0), "plant.m_c", "positive"),
    (lambda d: d["controller"]["paper"].update(sigma_poles=[-2, -2, 2, -2, -2]), "controller.paper.sigma_poles",
     "not Hurwitz"),
    (lambda d: d["controller"]["paper"].update(sigma_gains=[1, 1, 1, 1, 1]), "controller.paper.sigma_gains",
     "exactly one"),
    (lambda d: d["controller"].update(rate_hz=300.0), "controller.rate_hz", "divide"),
    (lambda d: d["controller"].update(type="pid"), "controller.type", "one of"),
    (lambda d: d["reference"]["F"].update(kind="square"), "reference.F.kind", "one of"),
    (lambda d: d["reference"]["F"].update(period=0), "reference.F.period", "positive"),
    (lambda d: d["disturbance"][0].update(channel="dx"), "disturbance[0].channel", "one of"),
    (lambda d: d["disturbance"][1].update(seed=1.5), "disturbance[1].seed", "integer"),
    (lambda d: d["initial"].update(mode="state"), "initial.state", "missing"),
    (lambda d: d.update(extra={}), "extra", "unknown key"),
    (lambda d: d["controller"]["improved"]["flat"].update(switching="bang"), "controller.improved.flat.switching",
     "one of"),
]


@pytest.mark.parametrize("fn,key,words", BAD)
def test_bad_config_names_the_key(fn, key, words):
    with pytest.raises(ConfigError) as exc:
        config.parse(mutate(fn))
    assert exc.value.key == key
    assert words in str(exc.value)


def test_cli_reports_a_bad_config_without_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text((ROOT / "configs" / "paper.toml").read_text().replace("M = 0.5 ", "M = -0.5 "))
    out = subprocess.run([sys.executable, "-m", "companion.cli", "simulate", "--config", str(bad), "--out",
                          str(tmp_path / "o")], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 2
    assert "vehicle.M: must be positive" in out.stderr
    assert "Traceback" not in out.stderr
    assert not (tmp_path / "o").exists()  # nothing ran


def test_cli_reports_unreadable_and_invalid_toml(tmp_path):
    for text, words in (("[vehicle\nM=1", "not valid TOML"),):
        f = tmp_path / "x.toml"
        f.write_text(text)
        out = subprocess.run([sys.executable, "-m", "companion.cli", "simulate", "--config", str(f), "--out",
                              str(tmp_path / "o")], capture_output=True, text=True, cwd=ROOT)
        assert out.returncode == 2 and words in out.stderr and "Traceback" not in out.stderr
    out = subprocess.run([sys.executable, "-m", "companion.cli", "simulate", "--config", str(tmp_path / "nope.toml"),
                          "--out", str(tmp_path / "o")], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 2 and "cannot read config" in out.stderr


def test_cli_rejects_bad_arguments():
    out = subprocess.run([sys.executable, "-m", "companion.cli", "simulate", "--config", "configs/paper.toml",
                          "--out", "/tmp/x", "--duration", "-3"], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 2 and "--duration" in out.stderr and "Traceback" not in out.stderr
