"""companion.progress: the status line on a terminal, periodic lines elsewhere, fed a fake clock and stream."""

import argparse
import io
import sys
from types import SimpleNamespace

import pytest

from companion.flightlog import FLIGHT_COLUMNS, FlightLog
from companion.progress import ERASE, FlightProgress, Progress, add_argument, flight_warnings


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


class Stream(io.StringIO):
    def __init__(self, tty: bool):
        super().__init__()
        self.tty = tty

    def isatty(self):
        return self.tty


def test_plain_lines_every_tenth_of_the_flight_or_every_five_wall_seconds():
    clock, out = Clock(), Stream(tty=False)
    p = Progress("demo", 100.0, "auto", out, clock)
    assert p.style == "plain"
    p.update(0.0, steps=0, mode="OFFBOARD", e_F=0.0, e_z=0.0)
    assert out.getvalue() == ""  # the start is no news
    clock.now += 1.0
    p.update(5.0, steps=2500, mode="OFFBOARD", e_F=0.0012, e_z=-0.0003)
    assert out.getvalue() == ""  # neither 10 % nor 5 s yet
    clock.now += 1.0
    p.update(10.0, steps=5000, mode="OFFBOARD", e_F=0.0012, e_z=-0.0003)
    line, = out.getvalue().splitlines()
    assert line.startswith("demo: t   10.00 / 100 s ( 10 %)  OFFBOARD")
    assert "e_F   +1.200 mm" in line and "e_z   -0.300 mm" in line
    assert "loop   2500 Hz" in line and "5.0x real time" in line  # 5000 steps, 10 s flown in 2 s of wall
    clock.now += 5.0  # a slow stretch: a line after 5 s of wall time although only 1 % more was flown
    p.update(11.0, steps=5500, mode="LOITER")
    last = out.getvalue().splitlines()[-1]
    assert "t   11.00" in last and "LOITER" in last and "loop    100 Hz" in last and "0.2x real time" in last
    assert "e_F" not in last  # not given: not shown
    p.close()
    assert len(out.getvalue().splitlines()) == 2  # the last update was shown already


def test_plain_close_shows_the_end_with_rates_over_the_whole_run():
    clock, out = Clock(), Stream(tty=False)
    p = Progress("simulate", 20.0, "plain", out, clock)
    p.update(0.0, steps=0)
    clock.now += 5.0
    p.update(1.0, steps=1000)  # 5 s of wall: a line
    clock.now += 0.5
    p.update(1.5, steps=1500)  # no line: 7.5 % and 0.5 s
    assert len(out.getvalue().splitlines()) == 1
    p.close()
    last = out.getvalue().splitlines()[-1]
    assert "t    1.50 / 20 s (  8 %)" in last and "loop    273 Hz" in last and "0.3x real time" in last


def test_tty_redraws_in_place_at_most_five_times_a_second():
    clock, out = Clock(), Stream(tty=True)
    p = Progress("run", 10.0, "auto", out, clock)
    assert p.style == "tty"
    p.update(0.0, steps=0, mode="OFFBOARD", e_F=0.0, e_z=0.0)
    first = out.getvalue()
    assert first.startswith("\rrun: t    0.00 / 10 s") and first.endswith("\x1b[K") and "\n" not in first
    assert "real time" not in first  # nothing ran yet: no rates
    clock.now += 0.1
    p.update(0.05, steps=25)
    assert out.getvalue() == first  # 0.1 s after the last draw: not redrawn
    clock.now += 0.15
    p.update(0.1, steps=50, mode="OFFBOARD")
    text = out.getvalue()[len(first):]
    assert text.startswith("\rrun: t    0.10 / 10 s") and "loop    200 Hz" in text and "0.4x real time" in text
    assert "\n" not in out.getvalue()
    p.close()
    assert out.getvalue().endswith("\n") and out.getvalue().count("\n") == 1


def test_tty_line_is_erased_before_other_output_and_drawn_again_after(monkeypatch):
    clock, out = Clock(), Stream(tty=True)
    monkeypatch.setattr(sys, "stderr", out)
    p = Progress("demo", 10.0, "auto", None, clock)
    p.update(1.0, steps=10)
    print("companion: autopilot: something", file=sys.stderr)  # the flight's events go through sys.stderr
    assert out.getvalue().endswith("\x1b[K" + ERASE + "companion: autopilot: something\n")
    p.update(1.01, steps=11)  # right after: drawn again at once, below the event
    assert out.getvalue().endswith("\n\rdemo: t    1.01 / 10 s ( 10 %)\x1b[K")
    p.close()
    assert sys.stderr is out  # restored


def test_off_writes_nothing_and_quiet_means_off():
    clock, out = Clock(), Stream(tty=True)
    p = Progress("run", 10.0, "off", out, clock)
    p.update(0.0, steps=0)
    clock.now += 10
    p.update(5.0, steps=10)
    p.close()
    assert out.getvalue() == ""
    parser = argparse.ArgumentParser()
    add_argument(parser)
    assert parser.parse_args(["--quiet"]).progress == "off"
    assert parser.parse_args([]).progress == "auto"
    assert parser.parse_args(["--progress", "plain"]).progress == "plain"
    with pytest.raises(SystemExit):
        parser.parse_args(["--quiet", "--progress", "tty"])


def test_flight_progress_reads_the_loop_the_mode_and_the_last_logged_errors():
    clock, out = Clock(), Stream(tty=False)
    log = FlightLog(FLIGHT_COLUMNS)
    loop = SimpleNamespace(t0=None, t=0.0, stats=SimpleNamespace(steps=0))
    flight = SimpleNamespace(loop=loop, log=log, duration=10.0, session=SimpleNamespace(mode="OFFBOARD"))
    hook = FlightProgress("run", "plain", out, clock)
    hook(flight)  # not engaged yet: nothing
    assert hook.progress is None
    row = dict.fromkeys(FLIGHT_COLUMNS, 0.0)
    for k in range(501):
        loop.t0, loop.t, loop.stats.steps = 0.0, k * 0.002, k
        row.update(t=loop.t, e_F=1e-6 * k, e_z=-2e-6 * k)
        log.append(tuple(row[c] for c in FLIGHT_COLUMNS))
        clock.now += 0.001
        hook(flight)
    line, = out.getvalue().splitlines()  # at 10 % (1.0 s); e_F and e_z of the row logged then
    assert "t    1.00 / 10 s ( 10 %)  OFFBOARD  e_F   +0.500 mm  e_z   -1.000 mm  loop   1000 Hz" in line
    flight.session.mode = "LOITER"
    loop.t, loop.stats.steps = 2.0, 1001  # the teardown went on streaming: the last line shows where it ended
    hook.close()
    assert "t    2.00 / 10 s ( 20 %)  LOITER" in out.getvalue().splitlines()[-1]


def test_the_watchdogs_warnings_are_repeated_at_the_end_of_a_flight():
    # The 1 % rule itself is the watchdog's (tests/test_watchdog.py); the end of a flight repeats what it said.
    said = ["12.0 % of the control periods missed so far (120 of 1000; missed_warn_fraction = 0.01)"]
    assert flight_warnings({"watchdog": {"verdict": None, "warnings": said}}) == said
    assert flight_warnings({"watchdog": None}) == [] and flight_warnings({}) == []
