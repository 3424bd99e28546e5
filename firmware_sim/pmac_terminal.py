"""The PMAC's host-command processor: executes :mod:`protocols.pmac_ascii` commands on a Pmac.

Pure and deterministic: no I/O, no threads, no clock. The caller says how far the
device has advanced (``now_ns``) and passes an :class:`~firmware_sim.base.Outputs`
for the notes; :mod:`bridge.runtime.host_link` calls it inside the node loop between two
``advance`` calls, tests call it directly between advances of a bare :class:`Pmac`.
A change takes effect at the PMAC's next loop tick, ``t_eff = ceil(now / T)·T``, and
every change is noted at that time (``host link: I330=50000 …``).

Controller state kept here (one :class:`PmacTerminal` per PMAC, shared by every
port): the program store (``PROG n``, seeded with the catalogue programs and the
PMAC's loaded one), the coordinate system's program pointer, the open program buffer
(one at a time, owned by the session that opened it), P-variables, the communication
I-variables I3 and I6, and the host-link motor I-variables In22 (jog speed) and In28
(in-position band). Per port (:class:`Session`): the addressed motor ``#n`` and
coordinate system ``&n``, both sticky as on a PMAC.

Units on the link are a PMAC's: positions, following errors and jog targets in
encoder counts (the harness encoder: 0.001 µm = 1 nm per count), velocities in
counts per loop period (the 752 Hz motion-program loop is this PMAC's servo cycle),
jog speed in counts/ms. Gains and limits keep the engineering units of
:data:`firmware_sim.pmac.I_VARIABLE_SUFFIXES`. Tables in docs/pmac-host-link.md.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from decimal import Decimal

from firmware_sim.base import DeviceState, Outputs
from firmware_sim.motion import (
    PROGRAM_NAMES,
    ArcSweep,
    DepthProfile,
    Dwell,
    Groove,
    LinearMove,
    ProfileKind,
    Program,
    ProgramError,
    SetMode,
    SpindleOn,
    Step,
    TouchOff,
    catalogue_program,
    mode_from_text,
    mode_to_text,
)
from firmware_sim.pmac import Axis, IVariables, Pmac, PmacError
from protocols.frames import Mode, StreamCodec
from protocols.pmac_ascii import (
    Abort,
    BadLine,
    Begin,
    ClearBuffer,
    CloseBuffer,
    Command,
    CommandError,
    ControlChar,
    ControlKey,
    DeleteProg,
    ErrorCode,
    Jog,
    JogKind,
    Kill,
    Line,
    ListProg,
    OpenProg,
    Quit,
    ReadVar,
    Report,
    ReportKind,
    Run,
    SelectCoord,
    SelectMotor,
    Statement,
    VarKind,
    WriteVar,
    format_reply,
    format_statement,
    format_status,
    format_tenths,
    format_value,
    parse_line,
)

__all__ = ["JOG_TRAVEL_M", "M_SUFFIXES", "P_CONSTANTS", "PmacTerminal", "Session", "statement_from_step", "step_from_statement"]

MOTORS = (1, 2, 3)
#: ``J+``/``J-`` jog this far (m) unless stopped first: a PMAC jogs until J/ or a limit.
JOG_TRAVEL_M = 1.0
#: P-variables that are the motion program's constants (live; see Pmac.set_constant).
P_CONSTANTS: dict[int, tuple[str, str]] = {
    1: ("pmac.alpha", "eq. 7 filter coefficient alpha"),
    2: ("pmac.multiplication_factor", "pmac-only multiplication factor"),
    3: ("pmac.pmac_only_apply", "pmac-only: apply the prediction (0/1)"),
    4: ("pmac.compensation", "compensation mode: 0 none, 1 depth, 2 deflection, 3 pmac-only"),
    5: ("pmac.axial_stiffness_n_per_m", "tool stiffness model k_a [N/m]"),
    6: ("pmac.radial_stiffness_n_per_m", "tool stiffness model k_r [N/m]"),
    7: ("pmac.tilt_deg", "tool tilt phi [deg]"),
    8: ("pmac.daq_um_per_volt", "scale of the DAQ's analog out [um/V]"),
    9: ("pmac.force_n_per_volt", "scale of the force channels [N/V]"),
}
P_VARIABLES = 1024  # P0..P1023
#: Default jog speed, counts/ms (1 mm/s at 1 nm/count): a modelling choice.
JOG_SPEED_COUNTS_PER_MS = 1000.0
#: Default in-position band, counts (1 µm): a modelling choice.
IN_POSITION_COUNTS = 1000.0
#: M-variables per motor n (Mn01 ...), read-only; Mn05 for n = 1..4 are the ACC-28A channels.
M_SUFFIXES: dict[int, str] = {
    1: "encoder position [counts], an input",
    2: "servo DAC output [DAC counts], written by the servo loop",
    40: "in-position bit",
    41: "warning following-error bit",
    42: "fatal following-error bit",
    61: "commanded position [counts], written by the motion program",
}
#: PMAC I10 unit: 1/8,388,608 ms.
I10_PER_MS = 8_388_608


@dataclass
class Session:
    """One host port: its addressed motor and coordinate system."""

    id: int
    motor: int = 1
    cs: int = 1


@dataclass
class _OpenBuffer:
    session: int
    number: int
    steps: list[Step] = field(default_factory=list)


class PmacTerminal:
    """Executes host command lines against ``pmac`` (see the module docstring)."""

    def __init__(self, pmac: Pmac) -> None:
        if not isinstance(pmac, Pmac):
            raise TypeError(f"PmacTerminal needs a firmware_sim.pmac.Pmac, got {type(pmac).__name__}")
        self.pmac = pmac
        p = pmac.params
        self.programs: dict[int, Program] = {}
        for name in PROGRAM_NAMES:
            prog = catalogue_program(name, length_mm=p.f("pmac.groove_length_mm"),
                                     depth_um=p.f("pmac.groove_depth_um"),
                                     feed_mm_per_min=p.f("pmac.feed_mm_per_min"), spindle_rpm=p.i("pmac.spindle_rpm"))
            self.programs[prog.number] = prog
        self.programs[pmac.program.number] = pmac.program
        self.pointer = pmac.program.number  # &1's program pointer (B n)
        self.p_vars = [0.0] * P_VARIABLES
        self.i3 = 2
        self.i6 = 1
        self.jog_speed = [JOG_SPEED_COUNTS_PER_MS] * 3  # In22, counts/ms
        self.in_position = [IN_POSITION_COUNTS] * 3  # In28, counts
        self.prejog_m: list[float | None] = [None, None, None]
        self.buffer: _OpenBuffer | None = None
        self.last_error = ""  # why the last refused line was refused (the wire carries only ERRnnn)
        self._ids = itertools.count(1)

    # --- sessions ----------------------------------------------------------------------------

    def new_session(self) -> Session:
        return Session(next(self._ids))

    def end_session(self, session: Session) -> None:
        """A port closed: a program buffer it left open is discarded (not stored)."""
        if self.buffer is not None and self.buffer.session == session.id:
            self.buffer = None

    # --- entry points --------------------------------------------------------------------------

    def handle(self, session: Session, event: Line | ControlChar | BadLine, now_ns: int, outputs: Outputs) -> bytes:
        """Answer one event of :class:`protocols.pmac_ascii.LineAssembler`."""
        if isinstance(event, BadLine):
            return self._reply([], event.code)
        if isinstance(event, ControlChar):
            try:
                return self._reply(self._control(event.key, now_ns, outputs))
            except CommandError as exc:
                return self._reply([], exc.code)
        return self.execute_line(session, event.text, now_ns, outputs)

    def execute_line(self, session: Session, text: str, now_ns: int, outputs: Outputs) -> bytes:
        """Parse and run one command line; return the reply bytes.

        The line is parsed, and its program statements converted to steps, before
        anything runs: a malformed line changes nothing. Commands then run in order;
        the first refusal stops the line (earlier commands have taken effect, as on a
        PMAC) and is answered with its error number after the data so far.
        """
        self.last_error = ""
        try:
            cmds = parse_line(text, buffer_open=self._owns_buffer(session))
            steps = {i: step_from_statement(c) for i, c in enumerate(cmds) if isinstance(c, Statement)}
        except CommandError as exc:
            self.last_error = exc.message
            return self._reply([], exc.code)
        lines: list[str] = []
        t_eff = self._effective_ns(now_ns)
        for i, cmd in enumerate(cmds):
            try:
                lines += self._execute(session, cmd, steps.get(i), t_eff, outputs)
            except CommandError as exc:
                self.last_error = exc.message
                return self._reply(lines, exc.code)
        return self._reply(lines)

    # --- helpers -------------------------------------------------------------------------------

    def _reply(self, lines: list[str], error: ErrorCode | None = None) -> bytes:
        return format_reply(lines, error, i3=self.i3, i6=self.i6)

    def _effective_ns(self, now_ns: int) -> int:
        period = self.pmac.loop_period_ns
        return -(-int(now_ns) // period) * period

    def _owns_buffer(self, session: Session) -> bool:
        return self.buffer is not None and self.buffer.session == session.id

    @property
    def _running(self) -> bool:
        """A program runs, or starts at the next tick (R sent)."""
        return self.pmac.state is DeviceState.RUNNING or self.pmac.run_pending

    def _counts(self, metres: float) -> float:
        return metres / self.pmac.m_per_count

    def _max_counts(self) -> float:
        """Largest position magnitude, counts: what the 32-bit encoder input can report.

        A jog target or band beyond it could never be reached or told apart, so it is
        refused (ERR003) instead of driving the axis into a fatal following error.
        """
        _, lo, hi = StreamCodec(self.pmac.harness.wire("encoder")).count_range()
        return float(min(-lo, hi))

    def _max_jog_speed(self) -> float:
        """Fastest jog, counts/ms: the controller's top programmed feed (``pmac.feed_mm_per_min``'s maximum)."""
        top_mm_per_min = self.pmac.params.decls["pmac.feed_mm_per_min"].maximum
        assert top_mm_per_min is not None  # declared with a range (firmware_sim/pmac.py)
        return top_mm_per_min * 1e-3 / 60.0 / self.pmac.m_per_count * 1e-3

    @staticmethod
    def _note(outputs: Outputs, t_ns: int, text: str) -> None:
        outputs.note(t_ns, f"host link: {text} (from t = {t_ns * 1e-9:.6f} s)")

    def _not_running(self, what: str) -> None:
        if self._running:
            raise CommandError(ErrorCode.NOT_ALLOWED_WHILE_RUNNING,
                               f"{what} is not allowed while program {self.pmac.program.name!r} runs: abort it (A)")

    # --- commands ------------------------------------------------------------------------------

    def _execute(self, session: Session, cmd: Command, step: Step | None, t: int, outputs: Outputs) -> list[str]:
        if isinstance(cmd, SelectMotor):
            if cmd.motor not in MOTORS:
                raise CommandError(ErrorCode.DATA_ERROR, f"motor #{cmd.motor} does not exist: #1 (x), #2 (y), #3 (z)")
            session.motor = cmd.motor
            return []
        if isinstance(cmd, SelectCoord):
            if cmd.cs != 1:
                raise CommandError(ErrorCode.DATA_ERROR, f"coordinate system &{cmd.cs} does not exist: only &1 "
                                                         "(#1->X, #2->Y, #3->Z)")
            session.cs = cmd.cs
            return []
        if isinstance(cmd, ReadVar):
            return [self._read_var(cmd.kind, n) for n in range(cmd.first, cmd.last + 1)]
        if isinstance(cmd, WriteVar):
            for n in range(cmd.first, cmd.last + 1):  # every member must exist before any is set
                self._read_var(cmd.kind, n)
            for n in range(cmd.first, cmd.last + 1):
                self._write_var(cmd.kind, n, cmd.value, t, outputs)
            return []
        if isinstance(cmd, Jog):
            self._jog(session.motor, cmd, t, outputs)
            return []
        if isinstance(cmd, Kill):
            self._not_running(f"#{session.motor}K")
            self.pmac.kill(Axis(session.motor - 1))
            self._note(outputs, t, f"#{session.motor}K motor killed")
            return []
        if isinstance(cmd, Begin):
            self._not_running("B")
            n = self.pointer if cmd.program is None else cmd.program
            if n not in self.programs:
                raise CommandError(ErrorCode.NOT_VALID_PROGRAM, f"PROG {n} does not exist (stored: {self._stored()})")
            self.pointer = n
            return []
        if isinstance(cmd, Run):
            self._run(t, outputs)
            return []
        if isinstance(cmd, Abort):
            self._abort(t, outputs, "A")
            return []
        if isinstance(cmd, Quit):
            if self._running:
                self.pmac.quit_program()
                self._note(outputs, t, f"Q: program quits at the end of step {self.pmac.engine.step_index}")
            return []
        if isinstance(cmd, Report):
            return [self._report(cmd.kind, session.motor)]
        if isinstance(cmd, OpenProg | CloseBuffer | ClearBuffer | ListProg | DeleteProg | Statement):
            return self._buffer_command(session, cmd, step, t, outputs)
        raise CommandError(ErrorCode.DATA_ERROR, f"command {cmd!r} is not emulated")  # pragma: no cover

    def _stored(self) -> str:
        return ", ".join(str(n) for n in sorted(self.programs)) or "none"

    def _run(self, t: int, outputs: Outputs) -> None:
        pm = self.pmac
        self._not_running("R")
        if self.pointer not in self.programs:
            raise CommandError(ErrorCode.NOT_VALID_PROGRAM, f"&1 points to PROG {self.pointer}, which does not exist: "
                                                            f"B n first (stored: {self._stored()})")
        if self.buffer is not None and self.buffer.number == self.pointer:
            raise CommandError(ErrorCode.BUFFER_IN_USE, f"PROG {self.pointer} is open for editing: CLOSE it first")
        killed = [m for m in MOTORS if pm.killed[m - 1]]
        if killed or pm.state is DeviceState.FAULT:
            why = f"motor(s) {', '.join(f'#{m}' for m in killed)} open-loop" if killed else f"FAULT ({pm.fault_text})"
            raise CommandError(ErrorCode.MOTOR_OPEN_LOOP, f"cannot run: {why}; close the loops with #nJ/ "
                                                          "(after a program error: <CTRL-K>, then #nJ/)")
        try:
            pm.load_program(self.programs[self.pointer])
            pm.run_program()
        except PmacError as exc:
            raise CommandError(ErrorCode.NOT_ALLOWED_WHILE_RUNNING, str(exc)) from None
        self._note(outputs, t, f"R: PROG {self.pointer} ({pm.program.name!r}) started")

    def _abort(self, t: int, outputs: Outputs, what: str) -> None:
        pm = self.pmac
        if self._running:
            pm.abort_program()
            self._note(outputs, t, f"{what}: program {pm.program.name!r} aborted")
        for a in Axis:
            if pm.jog_active(a) and not pm.killed[a]:
                pm.jog(a, position_m=pm.desired_m(a))
                self._note(outputs, t, f"{what}: motor {a.motor} jog stopped")

    def _control(self, key: ControlKey, now_ns: int, outputs: Outputs) -> list[str]:
        t = self._effective_ns(now_ns)
        pm = self.pmac
        if key is ControlKey.ABORT_ALL:
            self._abort(t, outputs, "<CTRL-A>")
            return []
        if key is ControlKey.KILL_ALL:
            if self._running:
                pm.abort_program()
            for a in Axis:
                pm.kill(a)
            self._note(outputs, t, "<CTRL-K> all motors killed")
            return []
        if key is ControlKey.MOTOR_STATUS_ALL:
            return [" ".join(self._report(ReportKind.MOTOR_STATUS, m) for m in MOTORS)]
        if key is ControlKey.CS_STATUS_ALL:
            return [self._report(ReportKind.CS_STATUS, 1)]
        kind = {ControlKey.POSITION_ALL: ReportKind.POSITION, ControlKey.VELOCITY_ALL: ReportKind.VELOCITY,
                ControlKey.FOLLOWING_ERROR_ALL: ReportKind.FOLLOWING_ERROR}[key]
        return [" ".join(self._report(kind, m) for m in MOTORS)]

    # --- jogging -------------------------------------------------------------------------------

    def _jog(self, motor: int, cmd: Jog, t: int, outputs: Outputs) -> None:
        pm = self.pmac
        ax = Axis(motor - 1)
        self._not_running(f"#{motor}{cmd.kind.value.split('{')[0]}")
        if cmd.kind is JogKind.STOP:
            if pm.killed[ax]:
                pm.enable(ax)
                self._note(outputs, t, f"#{motor}J/ loop closed at the encoder position")
            elif pm.jog_active(ax):
                pm.jog(ax, position_m=pm.desired_m(ax))
                self._note(outputs, t, f"#{motor}J/ jog stopped")
            return
        if pm.killed[ax]:
            raise CommandError(ErrorCode.MOTOR_OPEN_LOOP, f"motor #{motor} is killed (open loop): close it with "
                                                          f"#{motor}J/ first")
        speed = self.jog_speed[ax] * 1e3 * pm.m_per_count  # counts/ms -> m/s
        here = pm.desired_m(ax)
        if cmd.kind in (JogKind.PLUS, JogKind.MINUS):
            if speed <= 0:
                raise CommandError(ErrorCode.DATA_ERROR, f"J+/J- need a jog speed: set I{motor}22 > 0 counts/ms")
            target = here + (JOG_TRAVEL_M if cmd.kind is JogKind.PLUS else -JOG_TRAVEL_M)
        elif cmd.kind is JogKind.TO_PREJOG:
            pre = self.prejog_m[ax]
            target = pre if pre is not None else here
        elif cmd.kind is JogKind.TO:
            target = float(cmd.counts or 0.0) * pm.m_per_count
        else:
            target = here + float(cmd.counts or 0.0) * pm.m_per_count
        top = self._max_counts()
        if not abs(self._counts(target)) <= top:  # also refuses inf and nan
            raise CommandError(ErrorCode.DATA_ERROR, f"#{motor} jog target {format_tenths(self._counts(target))} "
                                                     f"counts is beyond the encoder's range ±{format_value(top)} "
                                                     "counts")
        try:
            pm.jog(ax, position_m=target, speed_m_per_s=speed if speed > 0 else None)
        except PmacError as exc:
            raise CommandError(ErrorCode.DATA_ERROR, str(exc)) from None
        if cmd.kind is not JogKind.TO_PREJOG:
            self.prejog_m[ax] = here
        how = f"at {format_value(self.jog_speed[ax])} counts/ms" if speed > 0 else "as a setpoint step"
        aim = "continuously" if cmd.kind in (JogKind.PLUS, JogKind.MINUS) else f"to {format_tenths(self._counts(target))} counts"
        self._note(outputs, t, f"#{motor}{cmd.kind.value.split('{')[0]} jog {aim} {how}")

    # --- variables -----------------------------------------------------------------------------

    def _read_var(self, kind: VarKind, n: int) -> str:
        if kind is VarKind.I:
            return format_value(self._get_i(n))
        if kind is VarKind.P:
            return format_value(self._get_p(n))
        return format_value(self._get_m(n))

    def _write_var(self, kind: VarKind, n: int, value: float, t: int, outputs: Outputs) -> None:
        old = self._read_var(kind, n)
        if kind is VarKind.I:
            what = self._set_i(n, value)
        elif kind is VarKind.P:
            what = self._set_p(n, value)
        else:
            raise CommandError(ErrorCode.DATA_ERROR, f"M{n} is read-only here: {self._m_describe(n)}")
        self._note(outputs, t, f"{kind.value}{n}={format_value(value)} ({what}; was {old})")

    # I-variables: the host-link ones here, the motor ones in the Pmac

    def _i_local(self, n: int) -> tuple[str, Callable[[], float]] | None:
        motor, suffix = divmod(n, 100)
        table: dict[int, tuple[str, Callable[[], float]]] = {
            3: ("I/O handshake control (0..3)", lambda: float(self.i3)),
            6: ("error reporting mode (0..3)", lambda: float(self.i6)),
            10: ("servo (motion-program loop) period [1/8388608 ms], read-only",
                 lambda: float(round(self.pmac.loop_period_ns * 1e-6 * I10_PER_MS))),
        }
        if n in table:
            return table[n]
        if motor in MOTORS and suffix == 22:
            return f"motor {motor} jog speed [counts/ms]", lambda: self.jog_speed[motor - 1]
        if motor in MOTORS and suffix == 28:
            return f"motor {motor} in-position band [counts]", lambda: self.in_position[motor - 1]
        return None

    def _get_i(self, n: int) -> float:
        local = self._i_local(n)
        if local is not None:
            return local[1]()
        try:
            return float(self.pmac.i_variables[n])
        except PmacError as exc:
            raise CommandError(ErrorCode.DATA_ERROR, f"{exc}; host link: I3, I6, I10, In22, In28") from None

    def _set_i(self, n: int, value: float) -> str:
        local = self._i_local(n)
        if local is None:
            try:
                self.pmac.i_variables[n] = value
            except PmacError as exc:
                raise CommandError(ErrorCode.DATA_ERROR, str(exc)) from None
            return IVariables.describe(n)
        what = local[0]
        if n in (3, 6):
            if value not in (0.0, 1.0, 2.0, 3.0):
                raise CommandError(ErrorCode.DATA_ERROR, f"I{n} must be 0, 1, 2 or 3, got {format_value(value)}")
            if n == 3:
                self.i3 = int(value)
            else:
                self.i6 = int(value)
        elif n == 10:
            raise CommandError(ErrorCode.DATA_ERROR, "I10 is fixed by the harness's servo wire rate (pmac.loop_hz)")
        elif not (value >= 0 and math.isfinite(value)):
            raise CommandError(ErrorCode.DATA_ERROR, f"I{n} ({what}) must be >= 0, got {format_value(value)}")
        elif value > (top := self._max_jog_speed() if n % 100 == 22 else self._max_counts()):
            raise CommandError(ErrorCode.DATA_ERROR, f"I{n} ({what}) must be <= {format_value(top)}, got "
                                                     f"{format_value(value)}")
        elif n % 100 == 22:
            self.jog_speed[n // 100 - 1] = float(value)
        else:
            self.in_position[n // 100 - 1] = float(value)
        return f"I{n}: {what}"

    # P-variables: P1..P9 the program's constants, the rest general purpose

    def _get_p(self, n: int) -> float:
        if not 0 <= n < P_VARIABLES:
            raise CommandError(ErrorCode.DATA_ERROR, f"P{n} does not exist: P0..P{P_VARIABLES - 1}")
        if n in P_CONSTANTS:
            key = P_CONSTANTS[n][0]
            v = self.pmac.constant(key)
            if key == "pmac.compensation":
                return float(int(mode_from_text(str(v))))
            return float(v)
        return self.p_vars[n]

    def _set_p(self, n: int, value: float) -> str:
        if n not in P_CONSTANTS:
            self.p_vars[n] = float(value)
            return f"P{n}: general purpose"
        key, what = P_CONSTANTS[n]
        v: float | str | bool = value
        if key == "pmac.compensation":
            self._not_running(f"P{n}= (compensation mode)")
            if value not in [float(m) for m in Mode]:
                raise CommandError(ErrorCode.DATA_ERROR, f"P{n} ({what}) must be 0..3, got {format_value(value)}")
            v = mode_to_text(Mode(int(value)))
        elif key == "pmac.pmac_only_apply":
            if value not in (0.0, 1.0):
                raise CommandError(ErrorCode.DATA_ERROR, f"P{n} ({what}) must be 0 or 1, got {format_value(value)}")
            v = bool(value)
        try:
            self.pmac.set_constant(key, v)
        except PmacError as exc:
            raise CommandError(ErrorCode.DATA_ERROR, str(exc)) from None
        return f"P{n}: {what} ({key})"

    # M-variables: read-only views of the hardware

    def _m_describe(self, n: int) -> str | None:
        motor, suffix = divmod(n, 100)
        if suffix == 5 and 1 <= motor <= 4:
            return f"ACC-28A channel {motor} ({self.pmac.acc28a.CHANNELS[motor - 1]}) [ADC counts], an input"
        if motor in MOTORS and suffix in M_SUFFIXES:
            return f"motor {motor} {M_SUFFIXES[suffix]}"
        return None

    def _get_m(self, n: int) -> float:
        if self._m_describe(n) is None:
            have = ", ".join(f"Mn{s:02d}" for s in M_SUFFIXES)
            raise CommandError(ErrorCode.DATA_ERROR, f"M{n} is not mapped (mapped: {have} for n = 1..3, "
                                                     "M105..M405 the ACC-28A channels)")
        pm = self.pmac
        motor, suffix = divmod(n, 100)
        if suffix == 5:
            return float(round(pm.adc_volts()[motor - 1] / pm.acc28a.converter.volts_per_count))
        a = Axis(motor - 1)
        if suffix == 1:
            return float(round(self._counts(pm.position_m(a))))
        if suffix == 2:
            return float(round(pm.servo_v[a] / pm.dac.volts_per_count))
        if suffix == 40:
            return float(self._in_position(motor))
        if suffix in (41, 42):
            return float(pm.following_error_flags(a)[suffix - 41])
        return self._counts(pm.desired_m(a))

    # --- reports -------------------------------------------------------------------------------

    def _current_step(self) -> Step | None:
        eng = self.pmac.engine
        if not self._running or eng.step_index >= len(eng.program.steps):
            return None
        return eng.program.steps[eng.step_index]

    def _moving(self, m: int) -> bool:
        """Commanded velocity not zero: a program move step runs, or a jog is under way."""
        step = self._current_step()
        program_move = self._running and not isinstance(step, Dwell | SetMode | SpindleOn)
        return program_move or self.pmac.jog_active(Axis(m - 1))

    def _in_position(self, m: int) -> bool:
        pm = self.pmac
        a = Axis(m - 1)
        return (not pm.killed[a] and not self._running and not self._moving(m)
                and abs(self._counts(pm.following_error_m(a))) < self.in_position[a])

    def _motor_status(self, m: int) -> tuple[int, int]:
        """The two 24-bit motor status words (Turbo PMAC bit layout; docs/pmac-host-link.md)."""
        pm = self.pmac
        a = Axis(m - 1)
        killed = pm.killed[a]
        warn, fatal = pm.following_error_flags(a)
        w1 = 1 << 23  # motor activated
        if not killed:
            w1 |= 1 << 19  # amplifier enabled
        else:
            w1 |= 1 << 18  # open-loop mode
        if self._running or pm.jog_active(a):
            w1 |= 1 << 17  # move timer active
        if isinstance(self._current_step(), Dwell):
            w1 |= 1 << 15  # dwell in progress
        if not killed and not self._moving(m):
            w1 |= 1 << 13  # desired velocity zero
        w2 = 1 << 15  # assigned to a coordinate system (bits 20-23 = 0: &1)
        w2 |= (fatal << 2) | (warn << 1) | int(self._in_position(m))
        return w1, w2

    def _cs_status(self) -> tuple[int, int, int]:
        """The three 24-bit status words of &1 (Turbo PMAC bit layout)."""
        pm = self.pmac
        w1 = (1 << 23) | (1 << 21) | (1 << 19)  # Z, Y, X used in the feedrate (path) calculation
        if self._running:
            w1 |= (1 << 4) | 1  # continuous motion request, running program
        flags = [pm.following_error_flags(Axis(m - 1)) for m in MOTORS]
        w2 = 0
        if pm.state is DeviceState.FAULT and not all(pm.killed):
            w2 |= 1 << 22  # run-time error (program error)
        if any(f for _, f in flags):
            w2 |= 1 << 19  # fatal following error
        if any(w for w, _ in flags):
            w2 |= 1 << 18  # warning following error
        if all(self._in_position(m) for m in MOTORS):
            w2 |= 1 << 17  # in position
        return w1, w2, 0

    def _report(self, kind: ReportKind, m: int) -> str:
        pm = self.pmac
        a = Axis(m - 1)
        if kind is ReportKind.POSITION:
            return format_tenths(self._counts(pm.position_m(a)))
        if kind is ReportKind.VELOCITY:
            return format_tenths(self._counts(pm.velocity_m_per_s(a) * pm.period_s))
        if kind is ReportKind.FOLLOWING_ERROR:
            return format_tenths(0.0 if pm.killed[a] else self._counts(pm.following_error_m(a)))
        if kind is ReportKind.MOTOR_STATUS:
            return format_status(self._motor_status(m))
        return format_status(self._cs_status())

    # --- program buffers -----------------------------------------------------------------------

    def _buffer_command(self, session: Session, cmd: Command, step: Step | None, t: int,
                        outputs: Outputs) -> list[str]:
        pm = self.pmac
        if isinstance(cmd, OpenProg):
            if self.buffer is not None and not (self.buffer.session == session.id and self.buffer.number == cmd.number):
                raise CommandError(ErrorCode.BUFFER_IN_USE, f"PROG {self.buffer.number} is open (port "
                                                            f"{self.buffer.session}): CLOSE it first")
            if not 1 <= cmd.number <= 32767:
                raise CommandError(ErrorCode.DATA_ERROR, f"PROG {cmd.number}: program numbers are 1..32767")
            if self._running and pm.program.number == cmd.number:
                raise CommandError(ErrorCode.NOT_ALLOWED_WHILE_RUNNING, f"PROG {cmd.number} is running: abort it (A)")
            if self.buffer is None:
                old = self.programs.get(cmd.number)
                self.buffer = _OpenBuffer(session.id, cmd.number, list(old.steps) if old else [])
            return []
        if isinstance(cmd, CloseBuffer):
            if self.buffer is not None and self.buffer.session == session.id:
                b, self.buffer = self.buffer, None
                self.programs[b.number] = Program(f"PROG {b.number}", tuple(b.steps), b.number, "stored by the host")
                self._note(outputs, t, f"CLOSE: PROG {b.number} stored ({len(b.steps)} steps)")
            return []
        if isinstance(cmd, ClearBuffer):
            assert self.buffer is not None  # parse_line allows CLEAR only in an open buffer
            self.buffer.steps.clear()
            return []
        if isinstance(cmd, Statement):
            assert self.buffer is not None and step is not None  # ditto; converted before execution
            self.buffer.steps.append(step)
            return []
        if isinstance(cmd, ListProg):
            prog = self._program(cmd.number)
            return [format_statement(statement_from_step(s)) for s in prog.steps]
        assert isinstance(cmd, DeleteProg)
        self._program(cmd.number)
        if self._running and pm.program.number == cmd.number:
            raise CommandError(ErrorCode.NOT_ALLOWED_WHILE_RUNNING, f"PROG {cmd.number} is running: abort it (A)")
        if self.buffer is not None and self.buffer.number == cmd.number:
            raise CommandError(ErrorCode.BUFFER_IN_USE, f"PROG {cmd.number} is open for editing: CLOSE it first")
        del self.programs[cmd.number]
        self._note(outputs, t, f"DELETE PROG {cmd.number}")
        return []

    def _program(self, number: int) -> Program:
        if number not in self.programs:
            raise CommandError(ErrorCode.DATA_ERROR, f"PROG {number} does not exist (stored: {self._stored()})")
        return self.programs[number]


# --- statements <-> motion steps -----------------------------------------------------------------


def _ms_to_s(d: Decimal) -> float:
    return float(d.scaleb(-3))


def _s_to_ms(v: float) -> Decimal:
    return Decimal(repr(float(v))).scaleb(3)


def _dec(v: float) -> Decimal:
    return Decimal(repr(float(v)))


def _integer(d: Decimal, what: str) -> int:
    if d != d.to_integral_value():
        raise ProgramError(f"{what} must be a whole number, got {d}")
    return int(d)


def _num(st: Statement, name: str) -> Decimal | None:
    v = st.arg(name)
    return v if isinstance(v, Decimal) else None


def step_from_statement(st: Statement) -> Step:
    """The motion step a program statement means (units in docs/pmac-host-link.md).

    Raises CommandError ERR003 if the values are out of range (the motion module's
    ProgramError text says which).
    """
    try:
        return _step_from_statement(st)
    except ProgramError as exc:
        raise CommandError(ErrorCode.DATA_ERROR, f"{format_statement(st)}: {exc}") from None


def _step_from_statement(st: Statement) -> Step:
    k = st.keyword
    if k == "SPINDLE":
        assert isinstance(st.value, Decimal)
        return SpindleOn(_integer(st.value, "SPINDLE rpm"))
    if k == "DWELL":
        assert isinstance(st.value, Decimal)
        return Dwell(_ms_to_s(st.value))
    if k == "MODE":
        return SetMode(mode_from_text(str(st.value)))
    if k == "LINEAR":
        f = _num(st, "F")
        assert f is not None  # required by the grammar
        x, y, z = (None if (v := _num(st, a)) is None else float(v) for a in "XYZ")
        return LinearMove(float(f), x_mm=x, y_mm=y, z_mm=z, relative=st.arg("INC") is True)
    if k in ("GROOVE", "SINEGROOVE"):
        length, feed, depth = _num(st, "L"), _num(st, "F"), _num(st, "DEPTH")
        assert length is not None and feed is not None and depth is not None  # required
        periods = _num(st, "PERIODS")
        sine = k == "SINEGROOVE" or st.arg("PROFILE") == "SINE"
        profile = DepthProfile(ProfileKind.MODIFIED_SINE if sine else ProfileKind.LINEAR_RAMP, float(depth),
                               periods=1 if periods is None else _integer(periods, f"{k} PERIODS"),
                               start_depth_um=float(_num(st, "START") or 0))
        if length == 0:
            raise ProgramError(f"{k} L must not be 0 (the sign of L is the direction)")
        return Groove(float(abs(length)), float(feed), profile, direction=1 if length > 0 else -1)
    if k == "ARCSWEEP":
        r, ball, a0, a1, f = (_num(st, a) for a in ("R", "BALL", "FROM", "TO", "F"))
        assert r is not None and ball is not None and a0 is not None and a1 is not None and f is not None
        return ArcSweep(float(r), float(ball), float(a0), float(a1), float(f), float(_num(st, "CY") or 0),
                        float(_num(st, "CZ") or 0))
    assert k == "TOUCHOFF"
    d = TouchOff()
    step, force, wait, travel = (_num(st, a) for a in ("STEP", "FORCE", "WAIT", "TRAVEL"))
    return TouchOff(step_um=d.step_um if step is None else float(step),
                    threshold_n=d.threshold_n if force is None else float(force),
                    step_dwell_s=d.step_dwell_s if wait is None else _ms_to_s(wait),
                    max_travel_um=d.max_travel_um if travel is None else float(travel))


def statement_from_step(step: Step) -> Statement:
    """The canonical statement of a step (``LIST PROG``); :func:`step_from_statement` inverts it exactly."""
    if isinstance(step, SpindleOn):
        return Statement("SPINDLE", Decimal(step.rpm))
    if isinstance(step, Dwell):
        return Statement("DWELL", _s_to_ms(step.seconds))
    if isinstance(step, SetMode):
        return Statement("MODE", mode_to_text(step.mode).upper())
    if isinstance(step, LinearMove):
        args: list[tuple[str, Decimal | str | bool]] = [
            (a, _dec(v)) for a, v in zip("XYZ", (step.x_mm, step.y_mm, step.z_mm), strict=True) if v is not None]
        args.append(("F", _dec(step.feed_mm_per_min)))
        if step.relative:
            args.append(("INC", True))
        return Statement("LINEAR", None, tuple(args))
    if isinstance(step, Groove):
        p = step.profile
        args = [("L", _dec(step.direction * step.length_mm)), ("F", _dec(step.feed_mm_per_min)),
                ("DEPTH", _dec(p.depth_um))]
        if p.start_depth_um != 0:
            args.append(("START", _dec(p.start_depth_um)))
        if p.kind is ProfileKind.MODIFIED_SINE:
            return Statement("SINEGROOVE", None, (*args, ("PERIODS", Decimal(p.periods))))
        if p.periods != 1:
            args.append(("PERIODS", Decimal(p.periods)))
        args.append(("PROFILE", "RAMP"))
        return Statement("GROOVE", None, tuple(args))
    if isinstance(step, ArcSweep):
        return Statement("ARCSWEEP", None, (
            ("R", _dec(step.path_radius_mm)), ("BALL", _dec(step.tool_radius_mm)), ("CY", _dec(step.centre_y_mm)),
            ("CZ", _dec(step.centre_z_mm)), ("FROM", _dec(step.start_deg)), ("TO", _dec(step.end_deg)),
            ("F", _dec(step.feed_mm_per_min))))
    assert isinstance(step, TouchOff)
    d = TouchOff()
    args = []
    for name, v, dv, conv in (("STEP", step.step_um, d.step_um, _dec), ("FORCE", step.threshold_n, d.threshold_n, _dec),
                              ("WAIT", step.step_dwell_s, d.step_dwell_s, _s_to_ms),
                              ("TRAVEL", step.max_travel_um, d.max_travel_um, _dec)):
        if v != dv:
            args.append((name, conv(v)))
    return Statement("TOUCHOFF", None, tuple(args))
