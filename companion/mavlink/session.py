"""A MAVLink session with one autopilot, in small verbs: connect, request streams, read params, set mode, arm.

One reader dispatches every message (``recv_match(type=...)`` would throw the
others away): `pump()` reads what has arrived and hands each message to the
state assembler, the ACK and parameter tables, the STATUSTEXT log (texts
reassembled from their MAVLink 2 chunks), the TIMESYNC estimator and the flight
watchdog (companion.mavlink.watchdog).  Every wait has a deadline that raises a
`SessionError` saying what did not happen, and the link-lost check and the
watchdog's verdict run inside every pump.
"""

from __future__ import annotations

import math
import time
from collections import Counter, deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

from slungload.errors import CompanionError
from slungload.io.dialect import mavlink, mavutil  # first: it sets MAVLINK20 before pymavlink loads
from slungload.io.waiter import InputWaiter

from companion.mavlink.state import StateAssembler
from companion.mavlink.timesync import TimeSync

if TYPE_CHECKING:  # the schema (pydantic) is imported when a config is validated, not to build a parser
    from slungload.io.schema import MavlinkSettings

# Exit codes of `companion run` (docs/mavlink.md).
EXIT_LINK_LOST = 3
EXIT_REFUSED = 4
EXIT_TIMEOUT = 5

HEARTBEAT_ASK_S = 0.1  # while connecting: how often to ask for the autopilot's heartbeat
STATUSTEXT_CHUNK = 50  # characters of STATUSTEXT.text: a longer text comes in chunks sharing an `id`
STATUSTEXT_FLUSH_S = 1.0  # a chunked text whose last chunk never came is shown as it is after this long

AUTOPILOTS = {mavlink.MAV_AUTOPILOT_PX4: "px4", mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot"}
# The modes a mission uses, by autopilot: (hold, offboard, land).  Hold holds altitude without RC: PX4
# AUTO.LOITER; ArduCopter BRAKE (its LOITER follows the RC throttle stick, which without a pilot sits low: the
# vehicle descends).
MODES = {"px4": {"hold": "LOITER", "offboard": "OFFBOARD", "land": "LAND"},
         "ardupilot": {"hold": "BRAKE", "offboard": "GUIDED", "land": "LAND"}}
ACK_NAMES = {v: k.replace("MAV_RESULT_", "") for k, v in vars(mavlink).items()
             if k.startswith("MAV_RESULT_") and isinstance(v, int) and k != "MAV_RESULT_ENUM_END"}


class SessionError(CompanionError):
    exit_code = 1


class LinkLost(SessionError):
    exit_code = EXIT_LINK_LOST


class Refused(SessionError):
    exit_code = EXIT_REFUSED


class Timeout(SessionError):
    exit_code = EXIT_TIMEOUT


@dataclass
class Ack:
    result: int
    t: float


class Session:
    def __init__(self, link, settings: MavlinkSettings, clock=time.monotonic, on_event=None,
                 busy_poll: bool = False, watchdog=None, lockstep: bool = False):
        self.link = link
        # Lockstep with the SITL on another CPU: spin briefly for its next state set instead of sleeping.
        self.waiter = InputWaiter(busy_poll)
        self.settings = settings
        self.clock = clock
        self.on_event = on_event or (lambda text, severity: None)
        self.lockstep = lockstep
        self.assembler = StateAssembler(max_age_s=settings.stale_after_s, lockstep=lockstep)
        self.target_system = settings.target_system
        self.target_component = settings.target_component
        # The system whose GLOBAL_POSITION_INT is the payload's position (`[estimator] payload_system_id`, 0: none):
        # handed to the assembler past the other-system filter; the rest of what it sends is dropped.
        self.payload_system = 0
        self.heartbeat = None
        self.home = None  # the autopilot's newest HOME_POSITION
        self.autopilot: str | None = None
        self.last_rx = None
        self.acks: dict[int, Ack] = {}
        self.params: dict[str, float] = {}
        self.statustext: deque = deque(maxlen=64)  # (receive time, severity, whole text)
        self._chunks: dict[int, tuple] = {}  # STATUSTEXT id -> (first receive time, severity, {chunk_seq: text})
        self.watchdog = watchdog  # a companion.mavlink.watchdog.Watchdog, fed by the reader; None: nothing judged
        self.signing = None  # the link's slungload.io.signing.Signing: connect() refuses an unsigned autopilot
        self.timesync = TimeSync()
        self.counts: Counter = Counter()
        self._next_heartbeat = -math.inf
        self._next_timesync = -math.inf
        # Called with (t_autopilot, t_received, state, ages) at each step (`StateAssembler.take`): in real time
        # once per `step_period_s` of our clock while the state is complete, in lockstep for each tick of the
        # SITL's clock (state None while incomplete: every tick is answered).  The mission swaps it (idle
        # keep-alive in lockstep, pre-roll stream, the control loop).
        self.on_state = None
        self.step_period_s = 0.02  # real time: the control period (the mission sets it)
        self._next_step = -math.inf

    # --- the reader -------------------------------------------------------------------------------------------
    @property
    def mav(self):
        return self.link.mav

    def send(self, msg) -> None:
        self.link.send(msg)
        self.counts["sent"] += 1

    def pump(self, timeout: float = 0.0) -> int:
        """Read and dispatch what has arrived (waiting at most `timeout` s for the first, and in real time not
        past the next control step); return the count."""
        msgs = self.link.poll()
        if not msgs and timeout > 0:
            if self.on_state is not None and not self.lockstep:
                timeout = min(timeout, max(0.0, self._next_step - self.clock()))
            fd = self.link.fileno()
            self.waiter.wait(() if fd is None else (fd,), timeout)
            msgs = self.link.poll()
        now = self.clock()
        for m in msgs:
            self._dispatch(m, now)
        if self.on_state is not None:
            if self.lockstep:
                if self.assembler.has_new_step():
                    self.on_state(*self.assembler.take())
            elif now >= self._next_step:
                # On our clock, in phase; after a stall the next step is a period from now (the loop counts
                # what it missed from its steps' spacing).  The step is at the autopilot's time now.
                nxt = self._next_step + self.step_period_s
                self._next_step = nxt if nxt > now else now + self.step_period_s
                t_ap, t_rx, state, ages = self.assembler.take(self.autopilot_now(), now)
                if state is not None:
                    self.on_state(t_ap, t_rx, state, ages)
        self._housekeeping(now)
        return len(msgs)

    def now_ns(self) -> int:
        """Our clock for TIMESYNC [ns]: the monotonic clock; in lockstep the SITL's tick (the clock both share)."""
        if self.lockstep:
            tick = self.assembler.tick
            return 0 if tick is None else int(round(tick.t_ap * 1e9))
        return time.monotonic_ns()

    def autopilot_now(self) -> float:
        """The autopilot's clock now [s]: the lockstep tick, or our clock plus the TIMESYNC offset (real time).

        Before the first TIMESYNC reply, the newest attitude sample's time plus the time since it arrived.
        """
        if self.lockstep:
            tick = self.assembler.tick
            return 0.0 if tick is None else tick.t_ap
        off = self.timesync.offset_ns
        if off is not None:
            return (time.monotonic_ns() + off) * 1e-9
        att = self.assembler.samples.get("attitude")
        return math.nan if att is None else att.t_ap + (self.clock() - att.t_rx)

    def _dispatch(self, m, now: float) -> None:
        mtype = m.get_type()
        wd = self.watchdog
        if mtype == "BAD_DATA":
            self.counts["bad_data"] += 1
            return
        if self.target_system and m.get_srcSystem() != self.target_system:
            if self.payload_system and m.get_srcSystem() == self.payload_system and mtype == "GLOBAL_POSITION_INT":
                self.counts["payload_position"] += 1
                self.assembler.on_payload_position(m)
                return
            self.counts["other_system"] += 1
            return
        self.last_rx = now
        self.counts[mtype] += 1
        if mtype == "HEARTBEAT":
            if m.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                return  # a ground station or another companion, not the autopilot
            if not self.target_system:
                self.target_system = m.get_srcSystem()
                self.target_component = m.get_srcComponent()
            if m.get_srcComponent() == self.target_component:
                self.heartbeat = m
                self.autopilot = AUTOPILOTS.get(m.autopilot, "generic")
                if wd is not None:
                    wd.on_heartbeat(self.mode, self.armed, m.system_status)
        elif mtype == "COMMAND_ACK":
            self.acks[m.command] = Ack(m.result, now)
        elif mtype == "STATUSTEXT":
            self._on_statustext(m, now)
        elif mtype == "HOME_POSITION":
            self.home = m  # NAV_TAKEOFF's altitude is above home or AMSL (slungload.frames.takeoff_param7)
        elif mtype == "EXTENDED_SYS_STATE":
            if wd is not None:
                wd.on_landed_state(m.landed_state)
        elif mtype == "PARAM_VALUE":
            pid = m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else m.param_id.decode().rstrip("\x00")
            self.params[pid] = float(m.param_value)
        elif mtype == "TIMESYNC":
            if not self.timesync.on_reply(m, self.now_ns()) and m.tc1 == 0:
                self.send(self.mav.timesync_encode(self.now_ns(), m.ts1))
        else:
            if wd is not None and mtype == "ATTITUDE_QUATERNION":
                wd.on_quaternion((m.q1, m.q2, m.q3, m.q4))
            src = self.assembler.on_message(m, now)
            if wd is not None and src is not None:
                wd.on_sample(src, self.assembler.samples[src].t_ap, now)

    def _on_statustext(self, m, now: float) -> None:
        """A whole text: at once if it is one chunk (id 0); else when its last chunk (shorter than 50
        characters) has come, or after STATUSTEXT_FLUSH_S with what came."""
        text = m.text.rstrip("\x00") if isinstance(m.text, str) else m.text.decode("utf-8", "replace")
        chunk_id = getattr(m, "id", 0)
        if not chunk_id:
            self._statustext(now, m.severity, text)
            return
        t0, severity, parts = self._chunks.setdefault(chunk_id, (now, m.severity, {}))
        parts[m.chunk_seq] = text
        if len(text) < STATUSTEXT_CHUNK:
            del self._chunks[chunk_id]
            self._statustext(now, severity, "".join(parts[k] for k in sorted(parts)))

    def _flush_chunks(self, now: float) -> None:
        for chunk_id, (t0, severity, parts) in list(self._chunks.items()):
            if now - t0 > STATUSTEXT_FLUSH_S:
                del self._chunks[chunk_id]
                self._statustext(now, severity, "".join(parts[k] for k in sorted(parts)))

    def _statustext(self, now: float, severity: int, text: str) -> None:
        self.statustext.append((now, severity, text))
        self.on_event(text, severity)
        if self.watchdog is not None:
            self.watchdog.on_statustext(severity, text)

    def _housekeeping(self, now: float) -> None:
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + 1.0
            self.send(self.mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                                0, 0, mavlink.MAV_STATE_ACTIVE))
        # Lockstep: the tick is our clock, and TIMESYNC runs on it (once a second of autopilot time), so the round
        # trips measured, and the predictor's delay taken from them, are the same on every run however the wall
        # clock went.
        tick = self.assembler.tick
        clock_known = not self.lockstep or tick is not None
        sync_now = tick.t_ap if self.lockstep and tick is not None else now
        if self.heartbeat is not None and clock_known and sync_now >= self._next_timesync:
            self._next_timesync = sync_now + 1.0
            self.send(self.timesync.request(self.mav, self.now_ns()))
        if self._chunks:
            self._flush_chunks(now)
        if self.last_rx is not None and now - self.last_rx > self.settings.link_lost_s:
            raise LinkLost(f"autopilot link lost: nothing received for {now - self.last_rx:.1f} s "
                           f"(link_lost_s = {self.settings.link_lost_s:g})")
        if self.watchdog is not None:
            self.watchdog.check()

    def wait(self, predicate, timeout: float, what: str, error=Timeout):
        """Pump until `predicate()` is true; raise `error` naming `what` after `timeout` s."""
        deadline = self.clock() + timeout
        while True:
            value = predicate()
            if value:
                return value
            if self.clock() >= deadline:
                raise error(f"timed out after {timeout:g} s waiting for {what}")
            self.pump(0.005)

    # --- verbs ----------------------------------------------------------------------------------------------
    def connect(self) -> str:
        """Wait for the autopilot's heartbeat; return its kind (px4, ardupilot, generic).

        Meanwhile it asks for one (MAV_CMD_REQUEST_MESSAGE, broadcast) every HEARTBEAT_ASK_S: an autopilot
        that only now hears of us (a UDP server learns its peers from their first datagram) answers at
        once instead of at its next 1 Hz heartbeat."""
        next_ask = -math.inf

        def heard() -> bool:
            nonlocal next_ask
            if self.heartbeat is not None:
                return True
            if self.signing is not None:
                self._check_signed()
            now = self.clock()
            if now >= next_ask:
                next_ask = now + HEARTBEAT_ASK_S
                self.send(self.mav.command_long_encode(0, 0, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                                       mavlink.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0))
            return False

        self.wait(heard, self.settings.heartbeat_timeout_s, "the autopilot's heartbeat")
        return self.autopilot

    def _check_signed(self) -> None:
        """Raise if a heartbeat from the autopilot (our target, its component) was refused by the signing."""
        why, sysid, compid = self.signing.last_refused.get(mavlink.MAVLINK_MSG_ID_HEARTBEAT, (None, 0, 0))
        if why is not None and compid == self.target_component and self.target_system in (0, sysid):
            what = {"unsigned": "unsigned", "bad_signature": "signed with another key"}.get(why, "replayed")
            raise Refused(f"the autopilot's heartbeat is {what}: with --signing-key the companion flies only an "
                          "autopilot that signs with the same key (docs/security.md); nothing was commanded")

    @property
    def armed(self) -> bool:
        return bool(self.heartbeat and self.heartbeat.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def mode(self) -> str:
        return mavutil.mode_string_v10(self.heartbeat) if self.heartbeat is not None else "?"

    def wait_naming(self, predicate, timeout: float, describe):
        """`wait`, naming what did not happen as `describe()` says at the deadline, not when the wait began."""
        try:
            return self.wait(predicate, timeout, "")
        except Timeout:
            raise Timeout(f"timed out after {timeout:g} s waiting for {describe()}") from None

    def reason_since(self, since: float, grace: float = 0.3) -> str:
        """The autopilot's STATUSTEXTs since `since` (a command's send time), waiting up to `grace` s for one:
        an autopilot may send its reason just after the COMMAND_ACK."""
        end = self.clock() + grace
        while self.clock() < end and not any(when >= since for when, _, _ in self.statustext):
            self.pump(0.01)
        return self.latest_reason(since)

    def latest_reason(self, since: float) -> str:
        texts = [t for (when, sev, t) in self.statustext if when >= since]
        return "; ".join(texts[-3:]) if texts else "no reason given"

    def command(self, command: int, *params: float, timeout: float | None = None, retries: int = 3) -> int:
        """COMMAND_LONG with retries (confirmation counts up); return the ACK result."""
        timeout = self.settings.command_timeout_s if timeout is None else timeout
        p = list(params) + [0.0] * (7 - len(params))
        for confirmation in range(retries):
            self.acks.pop(command, None)
            self.send(self.mav.command_long_encode(self.target_system, self.target_component, command, confirmation,
                                                   *p))
            try:
                return self.wait(lambda: self.acks.get(command), timeout, "ACK").result
            except Timeout:
                continue
        raise Timeout(f"no COMMAND_ACK for command {command} after {retries} tries of {timeout:g} s")

    def request_message_interval(self, msg_id: int, rate_hz: float) -> bool:
        """Ask for a stream; True if the autopilot accepted it."""
        result = self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / rate_hz)
        return result == mavlink.MAV_RESULT_ACCEPTED

    def request_data_stream(self, stream_id: int, rate_hz: float) -> None:
        """Legacy stream request (ArduPilot still takes it; no ACK)."""
        self.send(self.mav.request_data_stream_encode(self.target_system, self.target_component, stream_id,
                                                      int(round(rate_hz)), 1))

    def read_param(self, name: str, timeout: float = 2.0) -> float | None:
        self.params.pop(name, None)
        for _ in range(3):
            self.send(self.mav.param_request_read_encode(self.target_system, self.target_component,
                                                         name.encode(), -1))
            try:
                return self.wait(lambda: name in self.params, timeout / 3, f"parameter {name}") and self.params[name]
            except Timeout:
                continue
        return None

    def mode_command(self, name: str) -> tuple[int, int, int]:
        """(base_mode, custom_mode main, sub) for DO_SET_MODE on this autopilot."""
        if self.autopilot == "px4":
            base, main, sub = mavutil.px4_map[name]
            return mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub
        numbers = {v: k for k, v in mavutil.mode_mapping_acm.items()}
        return mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, numbers[name], 0

    def set_mode(self, name: str, timeout: float = 3.0, confirm: bool = False) -> None:
        """Switch mode; raise Refused with the autopilot's reason.

        PX4 and ArduPilot answer ACCEPTED once the mode has changed; with `confirm` the heartbeat (1 Hz)
        must also show it.
        """
        t0 = self.clock()
        base, main, sub = self.mode_command(name)
        result = self.command(mavlink.MAV_CMD_DO_SET_MODE, base, main, sub)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise Refused(f"mode {name} refused ({ACK_NAMES.get(result, result)}): {self.reason_since(t0)}")
        if confirm:
            self.wait(lambda: self.mode == name, timeout, f"mode {name} in the heartbeat")

    def request_mode(self, name: str, timeout: float, every: float) -> int:
        """Ask for mode `name` until it is accepted, again every `every` s while refused (an estimator getting
        ready), for up to `timeout` s; return the number of requests.  Raise the last refusal, with how long."""
        t0 = self.clock()
        attempts = 0
        while True:
            attempts += 1
            try:
                self.set_mode(name)
                return attempts
            except Refused as exc:
                if self.clock() + every > t0 + timeout:
                    raise Refused(f"{exc} (asked {attempts} times over {self.clock() - t0:.1f} s)") from None
            self._sleep(every)

    def arm(self, timeout: float | None = None, force: bool = False) -> None:
        """Arm, retrying while the autopilot refuses (estimator warm-up); raise Refused with its reasons."""
        timeout = self.settings.arm_timeout_s if timeout is None else timeout
        t0 = self.clock()
        deadline = t0 + timeout
        while True:
            result = self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196 if force else 0)
            if result == mavlink.MAV_RESULT_ACCEPTED:
                self.wait(lambda: self.armed, 3.0, "the armed flag in the heartbeat")
                return
            if self.clock() >= deadline:
                raise Refused(f"arming refused for {timeout:g} s ({ACK_NAMES.get(result, result)}): "
                              f"{self.latest_reason(t0)}")
            self._sleep(1.0)

    def disarm(self) -> int:
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0)

    def _sleep(self, seconds: float) -> None:
        """Keep pumping (heartbeats, link check) while waiting."""
        end = self.clock() + seconds
        while self.clock() < end:
            self.pump(0.01)
