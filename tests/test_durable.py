"""Durable logs (issue 12): the background writer (slungload.io.durable), log.csv, truth.csv and .tlog
streamed through it byte for byte as before, where a cut .tlog ends, `companion report` on a run cut short,
companions SIGKILLed mid-flight (benchmarks/kill_logs.py, bounded) and a SIGKILLed SITL."""

import os
import threading
import time

from types import SimpleNamespace

import numpy as np
import pytest

from benchmarks import kill_logs
from companion.flightlog import FLIGHT_COLUMNS, FlightLog
from companion.paths import shipped_config
from companion.ground import report
from companion.runlog import write_log
from sitl.log import TRUTH_COLUMNS, TruthLog
from slungload.io import durable
from slungload.io.dialect import mavlink
from slungload.io.ports import free_udp_port
from slungload.io.processes import stop
from slungload.io.durable import FLUSH_INTERVAL_S, DurableWriter
from slungload.io.tlog import TlogEnd, TlogWriter, tlog_end
from tests.procs import companion, sitl


def lines(item) -> bytes:
    return f"{item}\n".encode()


def wait_for(predicate, what: str, timeout: float = 30.0) -> None:
    """Until `predicate()`; the deadline only keeps a broken writer from hanging the suite."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout} s")
        time.sleep(0.01)


def test_the_writer_thread_writes_without_being_asked(tmp_path):
    assert FLUSH_INTERVAL_S <= 1.0  # issue 12: flushed at least once a second
    path = tmp_path / "a.log"
    out = DurableWriter(path, lines, header=b"head\n", capacity=1000)  # never half full: only the interval wakes it
    try:
        for i in range(10):
            assert out.put(i)
        # Nothing closes, flushes or fills the writer: its thread alone puts the rows in the file.
        wait_for(lambda: path.read_bytes().count(b"\n") == 11, "the rows in the file")
        assert path.read_bytes() == b"head\n" + b"".join(lines(i) for i in range(10))
        assert out.written == 10
    finally:
        out.close()


def test_a_full_queue_drops_and_counts_and_never_blocks(tmp_path, monkeypatch):
    stuck, inside = threading.Event(), threading.Event()

    def encode(item):
        inside.set()
        stuck.wait()  # the disk stalls: the writer thread is inside its drain
        return lines(item)

    out = DurableWriter(tmp_path / "a.log", encode, capacity=8)
    try:
        assert out.put(0)
        wait_for(inside.is_set, "the writer inside its drain")
        accepted = [out.put(i) for i in range(1, 21)]  # returns at once: the writer is stuck
        assert accepted == [True] * 8 + [False] * 12
        assert out.dropped == 12
    finally:
        stuck.set()
        out.close()
    assert out.written == 9 and out.stats()["dropped"] == 12 and out.stats()["lost"] == 0
    assert (tmp_path / "a.log").read_bytes() == b"".join(lines(i) for i in range(9))
    assert not out.put(99) and out.dropped == 13  # closed: refused, counted
    assert out.problem() == "a.log: 13 dropped (queue full), 0 lost"


def test_close_writes_the_rest_and_fsyncs(tmp_path, monkeypatch):
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(durable.os, "fsync", lambda fd: synced.append(fd) or real_fsync(fd))
    out = DurableWriter(tmp_path / "a.log", lines, interval_s=3600.0)  # the thread never wakes on its own
    for i in range(5):
        out.put(i)
    fd = out._fd
    out.close()
    assert synced == [fd]
    assert (tmp_path / "a.log").read_bytes() == b"".join(lines(i) for i in range(5))
    out.close()  # idempotent
    assert synced == [fd]


def test_a_failing_disk_is_reported_not_raised(tmp_path, monkeypatch):
    out = DurableWriter(tmp_path / "a.log", lines, interval_s=3600.0)

    def full(fd, data):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(durable.os, "write", full)
    for i in range(5):
        out.put(i)
    out.close()
    assert out.stats()["error"] == "write: No space left on device"
    assert out.lost == 5 and out.written == 0
    assert out.problem() == "a.log: 0 dropped (queue full), 5 lost (write: No space left on device)"


def odd_rows(n: int, columns: int) -> np.ndarray:
    rng = np.random.default_rng(3)
    rows = rng.normal(size=(n, columns)) * 10.0 ** rng.integers(-12, 12, size=(n, columns))
    rows[0, 1], rows[1, 2], rows[2, 3], rows[3, 0] = np.nan, -0.0, np.inf, 1e300
    return rows


def test_a_streamed_flight_log_is_byte_identical_to_one_written_at_the_end(tmp_path):
    rows = odd_rows(300, len(FLIGHT_COLUMNS))
    log = FlightLog(FLIGHT_COLUMNS, tmp_path / "streamed.csv")
    for row in rows:
        log.append(tuple(row))
    log.close()
    write_log(tmp_path / "at_once.csv", rows, FLIGHT_COLUMNS)
    assert (tmp_path / "streamed.csv").read_bytes() == (tmp_path / "at_once.csv").read_bytes()
    assert log.out.stats()["written"] == 300 and log.out.problem() is None


def test_the_truth_log_keeps_17_digits(tmp_path):
    rows = odd_rows(50, len(TRUTH_COLUMNS))
    truth = TruthLog(tmp_path / "truth.csv")
    truth.attach(SimpleNamespace(body=SimpleNamespace(is_3d=False)))  # a planar vehicle's columns
    for r in rows:
        truth.add(tuple(r))
    truth.close()
    with open(tmp_path / "expected.csv", "w") as fh:
        fh.write(",".join(TRUTH_COLUMNS) + "\n")
        np.savetxt(fh, rows, fmt="%.17g", delimiter=",")
    assert (tmp_path / "truth.csv").read_bytes() == (tmp_path / "expected.csv").read_bytes()
    assert truth.stats()["written"] == 50


def write_tlog(path, n: int) -> list[int]:
    """n HEARTBEATs and SYSTEM_TIMEs; the offsets where each record ends."""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    tlog = TlogWriter(path)
    for i in range(n):
        msg = mav.heartbeat_encode(2, 12, 0, 0, 0) if i % 2 else mav.system_time_encode(i, i)
        tlog.write(msg.pack(mav), usec=1_000_000 * (i + 1))
    tlog.close()
    data, ends, ofs = path.read_bytes(), [], 0
    while ofs < len(data):
        ofs += 8 + (12 + data[ofs + 9])
        ends.append(ofs)
    return ends


def test_tlog_end_says_where_a_cut_log_ends(tmp_path):
    path = tmp_path / "s.tlog"
    ends = write_tlog(path, 6)
    assert tlog_end(path) == TlogEnd(6, 1.0, 6.0, 0)
    data = path.read_bytes()
    for cut, expect in ((ends[3] + 5, (4, 1.0, 4.0, 5)),  # in a stamp
                        (ends[3] + 10, (4, 1.0, 4.0, 10)),  # in a header
                        (ends[4] - 1, (4, 1.0, 4.0, ends[4] - 1 - ends[3])),  # one byte short
                        (ends[0] - 1, (0, None, None, ends[0] - 1)), (0, (0, None, None, 0))):
        path.write_bytes(data[:cut])
        assert tlog_end(path) == TlogEnd(*expect), cut
    path.write_bytes(data[:ends[1]] + b"\x00" * 30)  # zeros after a crash: no record
    assert tlog_end(path) == TlogEnd(2, 1.0, 2.0, 30)


def test_a_signed_record_is_framed_with_its_signature(tmp_path):
    path = tmp_path / "s.tlog"
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.signing.secret_key = bytes(32)
    mav.signing.sign_outgoing = True
    tlog = TlogWriter(path)
    for _ in range(3):
        tlog.write(mav.heartbeat_encode(2, 12, 0, 0, 0).pack(mav), usec=5_000_000)
    tlog.close()
    assert path.read_bytes()[10] & mavlink.MAVLINK_IFLAG_SIGNED
    assert tlog_end(path) == TlogEnd(3, 5.0, 5.0, 0)


def cut_run(tmp_path, rows: int = 400):
    """A run directory as a SIGKILL leaves it: log.csv and session.tlog cut mid-record, no summary.json."""
    run = tmp_path / "run"
    run.mkdir()
    log = FlightLog(FLIGHT_COLUMNS, run / "log.csv")
    for i in range(rows):
        log.append((i * 0.002, *np.sin(np.arange(len(FLIGHT_COLUMNS) - 1) + i)))
    log.close()
    data = (run / "log.csv").read_bytes()
    (run / "log.csv").write_bytes(data[: data.rfind(b"\n", 0, len(data) - 1) + 40])  # 40 bytes of the last row
    ends = write_tlog(run / "session.tlog", 10)
    tl = (run / "session.tlog").read_bytes()
    (run / "session.tlog").write_bytes(tl[: ends[6] + 11])
    return run


def test_a_log_cut_mid_row_is_read_up_to_its_last_complete_row(tmp_path):
    run = cut_run(tmp_path)
    log, cut = report.load_log(run / "log.csv")
    assert cut and len(log["t"]) == 399 and log["t"][-1] == pytest.approx(398 * 0.002)
    notes = report.log_ends(run, log, cut, finished=False)
    assert notes == ["log ends at t = 0.80 s, truncated: last row incomplete (left out)",
                     "no summary.json: the run did not finish (killed?)",
                     "session.tlog: 7 messages over 6.00 s, truncated: last record incomplete (11 bytes left out)"]
    assert report.log_ends(run, log, False, finished=True) == []


def test_companion_report_renders_a_run_cut_short_and_says_where_it_ends(tmp_path):
    run = cut_run(tmp_path)
    r = companion("report", "--no-animation", str(run), timeout=300)
    assert r.returncode == 0, r.stderr
    assert "warning: log ends at t = 0.80 s, truncated: last row incomplete" in r.stderr
    assert "session.tlog: 7 messages" in r.stderr and "Traceback" not in r.stderr
    assert (run / "figures" / "fig02_flat_output.png").exists()


def test_a_header_cut_short_is_one_clean_line(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "log.csv").write_text(",".join(FLIGHT_COLUMNS) + "\n0.0,1.5,2")
    r = companion("report", "--no-animation", str(run), timeout=300)
    assert r.returncode != 0 and "has no complete rows" in r.stderr and "Traceback" not in r.stderr


def test_sigkilled_companions_keep_logs_that_report_reads(tmp_path, capsys):
    """benchmarks/kill_logs.py, bounded: 3 lockstep flights, each companion SIGKILLed 0.5-2 s into its flight.

    What is checked is what a kill leaves, not how fast the machine was: rows and records up to near the kill
    on disk, every complete row a row, and `companion report` reading each run.  The figures of the full
    benchmark are in docs/reliability.md."""
    results = kill_logs.run(3, seed=1, window=(0.5, 2.0), config="demo", out=tmp_path)
    for r in results:
        assert r["report"] is None, r["report"]
        assert r["rows"] is not None and r["rows"] > 0  # log.csv was written during the flight
        assert 0.0 <= r["log_lost_flight_s"] < r["flight_s"] and 0.0 <= r["tlog_lost_flight_s"] < r["flight_s"]
    for i in range(3):
        log, _ = report.load_log(tmp_path / f"flight{i:02d}" / "log.csv")
        assert np.isfinite(log["x"]).all()
        assert tlog_end(tmp_path / f"flight{i:02d}" / "session.tlog").messages > 1000


def test_a_sigkilled_sitl_keeps_its_truth_and_tlog(tmp_path):
    """The SITL's logs are streamed too: SIGKILLed mid-flight (lockstep), its truth.csv and link0.tlog hold
    the flight up to about the kill, and the companion's run still ends with its logs and summary."""
    port = free_udp_port()
    with sitl(shipped_config("demo"), f"udpin:127.0.0.1:{port}", log_dir=tmp_path / "sitl") as proc:
        comp = companion("run", "--connect", f"udpout:127.0.0.1:{port}", "--config", "demo", "--log", str(tmp_path),
                         "--lockstep", "--duration", "1000", "--quiet", background=True)
        try:
            kill_logs.wait_rows(comp, tmp_path / "log.csv", 120)
            time.sleep(1.0)
            proc.kill()  # SIGKILL: no exit path of the SITL runs
            proc.wait(30)
            comp.communicate(timeout=120)
        finally:
            stop(comp)
    header, rows, _ = report.read_csv(tmp_path / "sitl" / "truth.csv")
    assert header == list(TRUTH_COLUMNS) and len(rows) > 100  # rows on disk, not only at exit
    assert tlog_end(tmp_path / "sitl" / "link0.tlog").messages > 1000
    assert not (tmp_path / "sitl" / "status.json").exists()  # written at exit: it really was killed
    assert comp.returncode != 0 and (tmp_path / "summary.json").exists()
    log, cut = report.load_log(tmp_path / "log.csv")
    assert not cut and len(log["t"]) > 100
