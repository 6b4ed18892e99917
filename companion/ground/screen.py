"""The monitor's dashboard as text: plain ANSI on a terminal, plain text (optionally ASCII only) elsewhere.

`render(board, now, ...)` draws every vehicle of a `companion.ground.board.Board`: each source LIVE or
STALE with its run, a conflict when two runs of one source publish as one vehicle, the status, per-topic
rates, ages and losses, the loop's timing, the errors and angles with sparklines (a 3D flight's position,
yaw, East and horizontal errors and both cable angles with the swing estimate too), the commands with bars,
and the last events, each with who said it and in which run.
"""

from __future__ import annotations

import math
from datetime import datetime

from companion.ground.board import Board, EventView, VehicleView
from slungload.io.telemetry import HEADER, SCHEMA, SOURCES, TOPICS, key_expr

EVENTS_SHOWN = 6  # the last events drawn per vehicle
SPARK = "▁▂▃▄▅▆▇█"
SPARK_ASCII = "_.-~=+*#"
# Status fields shown on their own: the rest of a status sample are the extra fields a companion adds.
_STATUS_KNOWN = {f.name for f in HEADER} | {f.name for f in SCHEMA["status"]}


def sparkline(values, unicode: bool = True) -> str:
    chars = SPARK if unicode else SPARK_ASCII
    finite = [v for v in values if v is not None and math.isfinite(v)]
    if not finite:
        return ""
    lo, hi = min(finite), max(finite)
    out = []
    for v in values:
        if v is None or not math.isfinite(v):
            out.append(" ")
        elif hi - lo <= 1e-12 * max(1.0, abs(hi)):
            out.append(chars[len(chars) // 2])
        else:
            out.append(chars[min(len(chars) - 1, int((v - lo) / (hi - lo) * len(chars)))])
    return "".join(out)


def bar(value, lo: float, hi: float, width: int = 20, unicode: bool = True) -> str:
    """``[####------]`` for value in [lo, hi]; a range around 0 is drawn from a centre mark."""
    if value is None or not math.isfinite(value) or hi <= lo:
        return "[" + " " * width + "]"
    full, empty = ("█", "·") if unicode else ("#", "-")
    pos = lambda x: int(round((min(max(x, lo), hi) - lo) / (hi - lo) * width))  # noqa: E731
    cells = [empty] * width
    if lo < 0 < hi:
        a, b = sorted((pos(0.0), pos(value)))
        for i in range(a, b):
            cells[i] = full
        c = min(width - 1, pos(0.0))
        cells[c] = "|" if cells[c] == empty else cells[c]
    else:
        for i in range(pos(value)):
            cells[i] = full
    return "[" + "".join(cells) + "]"


def _fmt(v, spec: str, scale: float = 1.0, none: str = "-") -> str:
    if v is None or not isinstance(v, (int, float)) or not math.isfinite(v):
        return none
    return format(v * scale, spec)


class Style:
    def __init__(self, color: bool, unicode: bool):
        self.color, self.unicode = color, unicode

    def paint(self, text: str, code: str) -> str:
        return f"\x1b[{code}m{text}\x1b[0m" if self.color else text

    def state(self, state: str) -> str:
        return self.paint(state.upper(), {"live": "32;1", "stale": "33;1", "absent": "2"}[state])


def _who(source: str, run: str) -> str:
    return f"{source} {run}"


def render_event(ev: EventView, style: Style) -> str:
    """``12:00:01 [info] sitl 1a2b3c4d: Mode OFFBOARD (also via companion 5e6f7a8b)``: who said it, in which run."""
    d = ev.sample
    when = datetime.fromtimestamp(d["wall"]).strftime("%H:%M:%S")
    sev = d["severity"]
    code = {"warning": "33", "error": "31", "critical": "31;1"}.get(sev)
    who = _who(d["source"], d["run"])
    if ev.origin != d["source"]:
        who = f"{ev.origin} via {who}"
    also = f" (also via {', '.join(_who(*r) for r in ev.via)})" if ev.via else ""
    return f"  {when} {style.paint(f'[{sev}]', code) if code else f'[{sev}]'} {who}: {d['text']}{also}"


def render_vehicle(v: VehicleView, now: float, stale_after: float, style: Style) -> list[str]:
    u = style.unicode
    lines = []
    head = [style.paint(v.vehicle, "1")]
    for src in SOURCES:
        state = v.source_state(src, now, stale_after)
        if state == "absent":
            continue
        stream = v.stream(src)
        part = f"{src} {style.state(state)}"
        if state == "stale":
            part += f" (silent {now - stream.last_rx:.1f} s)"
        part += f" run {stream.run}"
        if v.restarts.get(src):
            part += f" restarts {v.restarts[src]}"
        head.append(part)
    st = v.latest("state") or {}
    head.append(f"t {_fmt(st.get('t'), '.3f')} s")
    lines.append("  ".join(head))
    conflicts = v.conflicts(now, stale_after)
    for src, runs in conflicts.items():
        lines.append("  " + style.paint(f"CONFLICT: {len(runs)} live {src} runs publish as {v.vehicle}: "
                                        f"{runs[0].run} (shown), {', '.join(r.run for r in runs[1:])}; their data "
                                        f"are kept apart: give each its own vehicle id", "31;1"))
    for src in SOURCES:
        stream = v.stream(src)
        status = stream.latest("status") if stream else None
        if status is None:
            continue
        armed = {True: "yes", False: "no"}.get(status.get("armed"), "-")
        extra = [f"{k} {status[k]}" for k in status if k not in _STATUS_KNOWN]
        lines.append(f"  {src}  link {status.get('link') or '-'}   session {status.get('session') or '-'}   "
                     f"mode {status.get('mode') or '-'}   armed {armed}" + ("   " + "   ".join(extra) if extra else ""))
    lines.append(style.paint("  source     topic        rate/s     age s      recv    lost", "2"))
    for src in SOURCES:
        stream = v.stream(src)
        for name in TOPICS:
            tv = stream.topics.get(name) if stream else None
            if tv is None:
                continue
            age = now - tv.last_rx
            age_txt = f"{age:9.3f}"
            if age > stale_after and name not in ("events", "status"):
                age_txt = style.paint(age_txt, "33")
            lines.append(f"  {src:10s} {name:10s} {_fmt(tv.rate(now), '8.1f'):>8s} {age_txt} {tv.count:9d} "
                         f"{tv.lost:7d}")
    tm = v.latest("timing")
    if tm is not None:
        lines.append(f"  loop  period {_fmt(tm['period'], '.2f', 1e3)} ms (max {_fmt(tm['period_max'], '.2f', 1e3)})"
                     f"   latency {_fmt(tm['latency'], '.3f', 1e3)} ms (max {_fmt(tm['latency_max'], '.3f', 1e3)})"
                     f"   overruns {tm['overruns'] if tm['overruns'] is not None else '-'}"
                     f"   telemetry dropped {tm['dropped']}")
    ctl = v.latest("control") or {}
    tr = v.latest("truth") or {}
    hist = v.history

    def row(label, value, unit, spec, scale=1.0, truth_key=None, extra=""):
        txt = f"  {label:6s} {_fmt(value, spec, scale):>11s} {unit:5s}"
        if truth_key and tr.get(truth_key) is not None:
            txt += f" truth {_fmt(tr[truth_key], spec, scale)}"
        txt += extra
        spark = sparkline(hist.get(label, ()), u)
        return txt + ("  " + spark if spark else "")

    if ctl:
        lines.append(row("e_F", ctl.get("e_F"), "mm", "+.3f", 1e3))
        lines.append(row("e_z", ctl.get("e_z"), "mm", "+.3f", 1e3))
    if st.get("p_n") is not None:
        lines.extend(_lines3d(v, st, ctl, row, u))
    if st or tr:
        lines.append(row("alpha", st.get("alpha", tr.get("alpha")), "rad", "+.4f",
                         truth_key="alpha" if st else None))
        lines.append(row("theta", st.get("theta", tr.get("theta")), "rad", "+.4f",
                         truth_key="theta" if st else None))
    if ctl:
        u1s = [x for x in hist.get("u1", ()) if x is not None] + [ctl.get("u1") or 0.0]
        taus = [abs(x) for x in hist.get("tau", ()) if x is not None] + [abs(ctl.get("tau") or 0.0)]
        u1_hi = max(1e-9, 1.25 * max(u1s))
        tau_hi = max(1e-9, 1.25 * max(taus))
        sat_u1 = style.paint(" SAT", "31;1") if ctl.get("sat_u1") else ""
        sat_tau = style.paint(" SAT", "31;1") if ctl.get("sat_tau") else ""
        lines.append(row("u1", ctl.get("u1"), "N", ".3f",
                         extra=" " + bar(ctl.get("u1"), 0.0, u1_hi, 16, u) + f" 0..{u1_hi:.3g}" + sat_u1))
        lines.append(row("tau", ctl.get("tau"), "N m", "+.4f",
                         extra=" " + bar(ctl.get("tau"), -tau_hi, tau_hi, 16, u) + f" {'±' if u else '+/-'}{tau_hi:.3g}" + sat_tau))
    if st and tr and conflicts:
        # Which companion flies which SITL is unknown while two of either publish as one vehicle.
        lines.append("  estimate - truth   not compared while the vehicle id is in conflict")
    elif st and tr:
        dx = None if st.get("x") is None or tr.get("x") is None else st["x"] - tr["x"]
        dz = None if st.get("z") is None or tr.get("z") is None else st["z"] - tr["z"]
        lines.append(f"  estimate - truth   x {_fmt(dx, '+.2f', 1e3)} mm   z {_fmt(dz, '+.2f', 1e3)} mm")
    lines.extend(render_event(ev, style) for ev in v.events[-EVENTS_SHOWN:])
    return lines


def _lines3d(v: VehicleView, st: dict, ctl: dict, row, unicode: bool) -> list[str]:
    """A 3D flight's lines: position NED, yaw and its reference, the East and horizontal errors, both cable
    angles with the swing estimate and its 1-sigma (the planar rows below show the North channel)."""
    ref = v.latest("reference") or {}
    yaw_d = (ref.get("yaw_d") or [None])[0]
    east = st.get("east") or [None] * 8
    out = [f"  pos    N {_fmt(st.get('p_n'), '+.3f')}  E {_fmt(st.get('p_e'), '+.3f')}  "
           f"D {_fmt(st.get('p_d'), '+.3f')} m   v N {_fmt(st.get('v_n'), '+.3f')}  E {_fmt(st.get('v_e'), '+.3f')}  "
           f"D {_fmt(st.get('v_d'), '+.3f')} m/s",
           row("yaw", st.get("yaw"), "rad", "+.4f", extra=f" ref {_fmt(yaw_d, '+.4f')}")]
    if ctl:
        out.append(row("e_Fe", ctl.get("e_Fe"), "mm", "+.3f", 1e3))
        out.append(row("e_h", ctl.get("e_h"), "mm", ".3f", 1e3))
    for axis in ("n", "e"):
        est, sigma = st.get(f"alpha_{axis}_est"), st.get(f"alpha_{axis}_sigma")
        pm = "±" if unicode else "+/-"
        extra = f" est {_fmt(est, '+.4f')} {pm} {_fmt(sigma, '.4f')}" if est is not None or sigma is not None else ""
        out.append(row(f"alpha_{axis}", st.get(f"alpha_{axis}"), "rad", "+.4f", extra=extra))
    out.append(row("theta_e", east[4], "rad", "+.4f"))
    if st.get("m_c_est") is not None or st.get("f_n_est") is not None:
        out.append(f"  estimate  m_c {_fmt(st.get('m_c_est'), '.3f')} kg   force on the body N "
                   f"{_fmt(st.get('f_n_est'), '+.3f')}  E {_fmt(st.get('f_e_est'), '+.3f')} N")
    return out


def render(board: Board, now: float, where: str, connected: bool, style: Style, width: int = 120) -> str:
    """The dashboard as text (`now` on the monotonic clock)."""
    with board.lock:
        conn = style.paint("connected", "32") if connected else style.paint("not connected", "33;1")
        head = (f"slungload monitor  {where} {conn}  {datetime.now().strftime('%H:%M:%S')}  "
                f"vehicles {len(board.vehicles)}  samples {board.samples}  malformed {board.malformed}")
        lines = [style.paint(head, "1"), ("─" if style.unicode else "-") * min(width, 100)]
        if board.last_malformed:
            lines.append(f"last malformed: {board.last_malformed}")
        if not board.vehicles:
            lines.append(f"waiting for telemetry on {key_expr(board.vehicle, '*')} ...")
        for name in sorted(board.vehicles):
            lines.extend(render_vehicle(board.vehicles[name], now, board.stale_after, style))
            lines.append("")
    # Cut to the terminal width (escape codes count nothing on screen, so only plain lines are cut exactly).
    return "\n".join(line if style.color or len(line) <= width else line[:width] for line in lines)
