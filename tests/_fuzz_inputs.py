"""Seeded fuzz loops over the line protocols and the config: SLCAN, the PMAC host link, rig TOML / --set.

Used by tests/test_fuzz.py (a few thousand inputs each in CI) and benchmarks/fuzz_inputs.py
(long runs). Each loop feeds damaged variants of valid inputs (tests/_fuzz.py) and checks
that every input is either taken or refused the documented way — SLCAN: BEL; host link:
``<BELL>ERRnnn``; config: a HilbridgeError (one line on the command line) — and that
nothing else escapes. What escapes is counted as a traceback and kept for the report.
"""

from __future__ import annotations

import random
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from _fuzz import mutate

from bridge.experiments.registry import experiment_rig
from bridge.rig.config import parse_sets
from bridge.transports.slcan_adapter import SlcanSession
from firmware_sim.pmac import Pmac
from firmware_sim.pmac_terminal import PmacTerminal
from firmware_sim.testing import ArrayInputs, CollectOutputs
from protocols.errors import HilbridgeError
from protocols.pmac_ascii import ACK, BELL, ControlChar, LineAssembler
from protocols.slcan import BEL, OK, SlcanError, SlcanFrame, encode_frame, parse_frame
from protocols.wires import thesis_harness


@dataclass
class FuzzCounts:
    inputs: int = 0
    accepted: int = 0
    refused: int = 0
    tracebacks: int = 0
    failures: list[str] = field(default_factory=list)

    def failed(self, what: str, keep: int = 5) -> None:
        self.tracebacks += 1
        if len(self.failures) < keep:
            self.failures.append(f"{what}\n{traceback.format_exc(limit=6)}")


# --- SLCAN ------------------------------------------------------------------------------------

SLCAN_CORPUS = (b"S6", b"S8", b"Y2", b"s031C", b"O", b"L", b"C", b"V", b"v", b"N", b"F", b"Z0", b"Z1",
                b"t1230", b"t12381122334455667788", b"T1234567F2AABB", b"r1234", b"R1ABCDEF08",
                b"d123F" + b"00" * 64, b"b7FF9" + b"11" * 12, b"D1FFFFFFF0", b"B0000000012ABCD")


def fuzz_slcan(n: int, seed: int = 0) -> FuzzCounts:
    """``n`` damaged command lines into one SLCAN session (state carried over, as on a line).

    A line is answered BEL (refused) or as Lawicel does; a transmitted frame is exactly
    what the line says (it re-encodes to a line that parses back to the same frame).
    """
    rng = random.Random(f"slcan-{seed}")
    sent: list[SlcanFrame] = []
    session = SlcanSession(sent.append, lambda: 12_345)
    c = FuzzCounts()
    for _ in range(n):
        line = mutate(rng.choice(SLCAN_CORPUS), rng, text=True).replace(b"\r", b"")
        if rng.random() < 0.3:  # keep the channel open often enough for transmits to be tried
            session.handle_line(b"O")
        c.inputs += 1
        try:
            before = len(sent)
            reply, frame = session.handle_line(line)
            if reply == BEL:
                assert frame is None and len(sent) == before, (line, reply)
                c.refused += 1
                continue
            c.accepted += 1
            if frame is not None:
                assert reply in (b"z\r", b"Z\r") and sent[-1] is frame, (line, reply)
                again, _ = parse_frame(encode_frame(frame)[:-1])
                assert again == frame, (line, frame, again)
            else:
                assert reply == OK or reply.endswith(b"\r"), (line, reply)
        except Exception:  # the fuzz target: anything else is a bug
            c.failed(f"slcan line {line!r}")
    return c


def fuzz_slcan_frames(n: int, seed: int = 0) -> FuzzCounts:
    """``n`` damaged frame lines (as an adapter sends them) into :func:`parse_frame`."""
    rng = random.Random(f"slcan-frames-{seed}")
    frames = [x for x in SLCAN_CORPUS if x[:1] in b"tTrRdDbB"]
    c = FuzzCounts()
    for _ in range(n):
        line = mutate(rng.choice(frames) + b"1A2B", rng, text=True)
        ts = rng.random() < 0.5
        c.inputs += 1
        try:
            frame, stamp = parse_frame(line, timestamp=ts)
            c.accepted += 1
            assert parse_frame(encode_frame(frame, stamp)[:-1], timestamp=ts) == (frame, stamp), line
        except SlcanError:
            c.refused += 1
        except Exception:  # the fuzz target
            c.failed(f"slcan frame {line!r}")
    return c


# --- the PMAC host link -------------------------------------------------------------------------

HOST_LINK_CORPUS = (b"I322=1000", b"I322", b"#3J=1000", b"#3J^-500", b"#1J+", b"#1J/", b"J-", b"#2K", b"#2J/",
                    b"P", b"V", b"F", b"?", b"??", b"I330=52000 #3P", b"I130..133", b"I3=3", b"I6=1", b"I3=2",
                    b"P1=0.99", b"P4=2", b"P100=-1.5", b"P0..3", b"M105", b"M301..302", b"&1B1R", b"A", b"Q",
                    b"OPEN PROG 7", b"LINEAR X1 F100", b"DWELL 10", b"GROOVE L2 F100 DEPTH10", b"CLOSE", b"CLEAR",
                    b"LIST PROG 1", b"DELETE PROG 7", b"B7", b"R", b"I128=$FF", b"\x01", b"\x02", b"\x0b", b"\x10",
                    b"\x18", b"I110", b"#4", b"&2")


def fuzz_host_link(n: int, seed: int = 0) -> FuzzCounts:
    """``n`` damaged byte chunks through the line assembler and the terminal of a running PMAC.

    Every event must be answered (``<ACK>``, data + ``<ACK>``, ``<BELL>…``, or nothing for
    <CTRL-X>) and the PMAC must go on advancing its loop after every command.
    """
    rng = random.Random(f"host-link-{seed}")
    h = thesis_harness()
    pm = Pmac(Pmac.default_params({"pmac.autostart": False, "pmac.hold_after_end": True}), h)
    period = pm.loop_period_ns
    samples = n * period // h.wire("force").period_ns + 1000  # one loop period per input
    inputs = ArrayInputs(h, {"force": np.zeros((samples, 3)), "daq_out": np.zeros((samples, 1)),
                             "encoder": np.zeros((samples // 4 + 1000, 3))})
    out = CollectOutputs()
    term = PmacTerminal(pm)
    session = term.new_session()
    asm = LineAssembler()
    t_ns = 0
    c = FuzzCounts()
    for _ in range(n):
        chunk = mutate(rng.choice(HOST_LINK_CORPUS), rng, text=True) + rng.choice((b"\r", b"\r\n", b"\n", b""))
        c.inputs += 1
        try:
            for event in asm.feed(chunk):
                reply = term.handle(session, event, t_ns, out)
                assert isinstance(reply, bytes), reply
                if reply.startswith(BELL):
                    c.refused += 1
                else:
                    c.accepted += 1
                    assert reply.endswith((ACK, b"\n", b"\r")) or not reply or isinstance(event, ControlChar), reply
            t_ns += period
            pm.advance(t_ns, inputs, out)  # the controller runs on after whatever came
        except Exception:  # the fuzz target
            c.failed(f"host link chunk {chunk!r}")
            asm.reset()
    return c


# --- the config: TOML and --set ----------------------------------------------------------------

CONFIG_TOML = b"""seed = 3
[pmac]
loop_hz = 752
compensation = "deflection"
feed_mm_per_min = 100.0
[daq]
sample_hz = 10000
butter_order = 5
[machine]
sample_hz = 10000
[run]
input_timeout_s = 20
"""
SET_KEYS = ("daq.butter_order", "pmac.loop_hz", "run.seed", "pmac.compensation", "daq.filter_enabled",
            "pmac.stop_after_s", "nope.key", "", "pmac.alpha", "machine.seed")
SET_VALUES = ("5", "1e308", "1e999", "-0", "nan", "inf", "true", "0x10", "9" * 500, "2.5", "", "deflection",
              "\x00", "1_000", " 7 ", "1e-12")


def fuzz_config(n: int, directory: Path, seed: int = 0) -> FuzzCounts:
    """``n`` damaged rig TOML files and --set lists through the rig builder."""
    rng = random.Random(f"config-{seed}")
    path = directory / "fuzz-rig.toml"
    c = FuzzCounts()
    for i in range(n):
        c.inputs += 1
        if i % 2:
            path.write_bytes(mutate(CONFIG_TOML, rng, text=True))
            what = f"config {path.read_bytes()[:200]!r}"
            config: Path | None = path
            sets: list[str] = []
        else:
            config = None
            sets = [f"{rng.choice(SET_KEYS)}={mutate(rng.choice(SET_VALUES).encode(), rng, text=True).decode('utf-8', 'replace')}"
                    for _ in range(rng.randint(1, 3))]
            what = f"--set {sets!r}"
        try:
            experiment_rig("linear-groove", config=config, values=parse_sets(sets))
            c.accepted += 1
        except HilbridgeError:
            c.refused += 1
        except Exception:  # the fuzz target
            c.failed(what)
    return c
