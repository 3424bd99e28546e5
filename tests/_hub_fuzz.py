"""A seeded mutation fuzzer for the hub's protocol: the suite runs it short, benchmarks/fuzz.py long.

A fuzz client on a hub channel sends mutated commands (from valid seeds of every verb: byte
flips, inserted ``<``/``>``, spliced seeds, fields of thousands of digits, whitespace padding
past the length limit, random bytes, …), each followed by a ``>`` (so that the next line
starts fresh) and one well-formed marker frame, all of a batch in one write. On the same channel a good sender sends its own marker frames,
and two neighbours listen: a raw-protocol client and a python-can ``hilbridge`` bus. Checked,
batch by batch:

* every ``>`` the fuzz client sent had exactly one effect: a reply to it (``< ok >``,
  ``< echo >``, ``< error 000 TS hub: … >``) or a frame delivered to the neighbours;
* each mutant became exactly the frames the codec (:mod:`protocols.socketcand`) accepts in
  it — none from a command over the length limit, however the reads fell — counted between
  the fuzz client's markers;
* every marker — the fuzz client's, in the same read as the junk, and the good sender's —
  reaches both neighbours, in order, and both neighbours see the same number of frames;
* the ``hilbridge`` neighbour can parse everything the hub forwarded;
* the hub logs nothing at ERROR and no traceback (the caller checks its log).

Deterministic for a given seed (the mutants; TCP read boundaries are not, and the checks hold
whatever they are).
"""

from __future__ import annotations

import random
import select
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import can

from protocols.socketcand import (
    FRAME_COMMANDS,
    REPLY_MARKER,
    BadCommand,
    command_tokens,
    parse_id,
    split_messages,
)
from tests._hub_clients import RawClient

CHANNEL = "fuzz"
GOOD_ID = 0x1FFFFFF0  # the good sender's markers
FUZZ_ID = 0x1FFFFFF1  # the fuzz client's markers, between its mutants
SYNC_ID = 0x1FFFFFF2  # the fuzz client's end-of-batch frame
_RESERVED = b"1ffffff"  # no mutant may carry the markers' IDs

SEEDS: tuple[bytes, ...] = (
    b"< send 123 2 11 22 >",
    b"< send 7FF 8 0011223344556677 >",
    b"< send 12 1 a >",
    b"< send 1ABCDEF0 0 >",
    b"<send 001 3 01 02 03 >",
    b"< fdsend 123 5 64 " + b"A5" * 64 + b" >",
    b"< fdsend 12345678 0 12 " + b"00 " * 12 + b">",
    b"< fdsend 321 1 8 0102030405060708 >",
    b"< sendrtr 7FF 8 >",
    b"< sendrtr 10000000 0 >",
    b"< senderror 4 0102 >",
    b"< senderror 1FFFFFFF >",
    b"< echo >",
    b"< rawmode >",
    b"< bcmmode >",
    b"< recvown 0 >",
    b"< recvown 1 >",
    b"< hilbridge 1 >",
    b"< ignore 123 456 10000000 >",
    b"< ignore >",
    b"< open other >",
    b"< hilbridge-auth abcdefghijklmnopqrstuvwxyz >",
    b"< subscribe 0 0 123 >",
    b"< frobnicate >",
    b"< >",
    b"hello world",
)
_ALPHABET = b"0123456789abcdefABCDEFxX <>\t\r\n-+.:_/\x00\xff"


def _token_spans(data: bytes) -> list[tuple[int, int]]:
    spans, i = [], 0
    for tok in data.split(b" "):
        if tok:
            spans.append((i, i + len(tok)))
        i += len(tok) + 1
    return spans


def mutate(rng: random.Random) -> bytes:
    """One mutant: a seed with 1-3 random edits."""
    data = bytearray(rng.choice(SEEDS))
    for _ in range(rng.randint(1, 3)):
        op = rng.randrange(11)
        n = len(data)
        pos = rng.randint(0, n)
        if op == 0 and n:  # replace a byte
            data[rng.randrange(n)] = rng.choice(_ALPHABET) if rng.random() < 0.8 else rng.randrange(256)
        elif op == 1:  # insert a few bytes
            data[pos:pos] = bytes(rng.choice(_ALPHABET) for _ in range(rng.randint(1, 8)))
        elif op == 2 and n:  # delete a span
            data[pos : pos + rng.randint(1, 8)] = b""
        elif op == 3 and n:  # duplicate a span
            a = rng.randrange(n)
            data[a:a] = data[a : a + rng.randint(1, 64)] * rng.randint(1, 8)
        elif op == 4:  # a field far too long: digits, hex, spaces (up to 6,000 bytes)
            spans = _token_spans(bytes(data)) or [(pos, pos)]
            # half of the time a numeric field (ID, LEN, FLAGS, DLC: tokens 2-4)
            a, b = rng.choice(spans[2:5] if len(spans) > 4 and rng.random() < 0.5 else spans)
            filler = rng.choice((b"9", b"F", b"0", b" ", b"1 "))
            data[a:b] = filler * rng.choice((5, 300, 600, 4301, 6000))
        elif op == 5:  # splice with another seed
            other = rng.choice(SEEDS)
            data[pos:] = other[rng.randint(0, len(other)) :]
        elif op == 6:  # swap two tokens
            spans = _token_spans(bytes(data))
            if len(spans) >= 2:
                (a1, b1), (a2, b2) = sorted(rng.sample(spans, 2))
                data[:] = data[:a1] + data[a2:b2] + data[b1:a2] + data[a1:b1] + data[b2:]
        elif op == 7:  # random bytes
            data[:] = bytes(rng.randrange(256) for _ in range(rng.randint(0, 64)))
        elif op == 8:  # flip the case of a span
            a = rng.randint(0, n)
            data[a : a + 16] = data[a : a + 16].swapcase()
        elif op == 9:  # a lone angle bracket
            data[pos:pos] = rng.choice((b"<", b">", b"< ", b" >"))
        else:  # whitespace padding between tokens: still valid, but maybe over the length limit
            gaps = [i for i, c in enumerate(data) if c == 0x20] or [pos]
            at = rng.choice(gaps)
            data[at:at] = rng.choice((b" ", b"\t", b"\r\n")) * rng.choice((1, 50, 500, 600, 5000))
    return bytes(data)


def mutants(seed: int) -> Iterator[bytes]:
    """An endless deterministic stream of mutants that do not carry the markers' IDs."""
    rng = random.Random(seed)
    while True:
        m = mutate(rng)
        if _RESERVED not in m.lower():
            yield m


def predicted_frames(mutant: bytes) -> int:
    """Frames the hub must forward for ``mutant`` followed by ``>``: those the codec accepts."""
    pieces, _ = split_messages(mutant + b">")
    n = 0
    for piece in pieces:
        try:
            toks = command_tokens(piece)
            encode = FRAME_COMMANDS.get(toks[0])
            if encode is not None:
                encode(toks, b"0.000000", parse_id)
                n += 1
        except BadCommand:
            pass
    return n


def _marker(ident: int, k: int) -> bytes:
    return b"< send %08X 4 %08X >" % (ident, k & 0xFFFFFFFF)


@dataclass
class FuzzCounts:
    """What a fuzz run did and found (the findings must all be 0)."""

    inputs: int = 0
    bytes_sent: int = 0
    commands: int = 0  # '>' the fuzz client sent (one effect each)
    error_replies: int = 0
    ok_replies: int = 0
    frames_forwarded: int = 0  # frames of the fuzz client that reached the neighbours
    markers_checked: int = 0
    findings: list[str] = field(default_factory=list)


class _LineReader:
    """Complete ``< … >`` lines from a raw client, non-blocking."""

    def __init__(self, client: RawClient) -> None:
        self.client = client
        client.sock.setblocking(False)

    def lines(self, wait_s: float) -> list[bytes]:
        sock = self.client.sock
        readable, _, _ = select.select([sock], [], [], wait_s)
        if readable:
            try:
                chunk = sock.recv(1 << 16)
            except BlockingIOError:
                chunk = b"-"
            if not chunk:
                raise AssertionError("the hub closed the connection")
            if chunk != b"-":
                self.client.buf += chunk
        *done, self.client.buf = self.client.buf.split(b">")
        return [d.strip() for d in done]


def _is_reply(line: bytes) -> bool:
    t = line.split()
    if len(t) < 2:
        return False
    if t[1] in (b"ok", b"echo"):
        return True
    return t[1] == b"error" and len(t) > 4 and t[4] == REPLY_MARKER


def _marker_of(line: bytes) -> tuple[int, int] | None:
    t = line.split()
    if len(t) == 5 and t[1] == b"frame" and t[2].startswith(b"1FFFFFF"):
        return int(t[2], 16), int(t[4], 16)
    return None


def run_hub_fuzz(port: int, n_inputs: int, seed: int, batch: int = 50,
                 timeout_s: float = 30.0) -> FuzzCounts:
    """Fuzz the hub listening on ``port`` (it must tolerate any number of bad commands)."""
    counts = FuzzCounts()
    fuzz = RawClient(port)
    fuzz.send(b"< open %b >" % CHANNEL.encode())
    assert fuzz.reply() == b"< ok >"
    raw = RawClient(port)
    raw.send(b"< open %b >< hilbridge 1 >< rawmode >" % CHANNEL.encode())
    assert [raw.reply() for _ in range(3)] == [b"< ok >"] * 3
    bus = can.Bus(interface="hilbridge", channel=CHANNEL, port=port, fd=True)
    good = can.Bus(interface="hilbridge", channel=CHANNEL, port=port, fd=True)
    fuzz_in, raw_in = _LineReader(fuzz), _LineReader(raw)
    stream = mutants(seed)
    next_mark = {GOOD_ID: 0, FUZZ_ID: 0, SYNC_ID: 0}
    pending: dict[int, tuple[bytes, int]] = {}  # mutant k -> (it, its frames by the codec)
    since_marker = 0  # frames of the fuzz client since its last marker
    seen_bus = {GOOD_ID: 0, FUZZ_ID: 0, SYNC_ID: 0}
    try:
        b = 0
        while counts.inputs < n_inputs:
            n = min(batch, n_inputs - counts.inputs)
            parts = []
            for i in range(n):
                mutant = next(stream)
                pending[counts.inputs + i] = (mutant, predicted_frames(mutant))
                parts += [mutant, b">", _marker(FUZZ_ID, counts.inputs + i)]
            parts.append(_marker(SYNC_ID, b))
            payload = b"".join(parts)
            good.send(can.Message(arbitration_id=GOOD_ID, data=b.to_bytes(4, "big")))
            fuzz.sock.setblocking(True)
            fuzz.sock.sendall(payload)
            fuzz.sock.setblocking(False)
            counts.inputs += n
            counts.bytes_sent += len(payload)
            commands = payload.count(b">")
            counts.commands += commands
            # the neighbours: everything up to this batch's sync frame and the good marker
            frames = 0
            deadline = time.monotonic() + timeout_s
            while next_mark[SYNC_ID] <= b or next_mark[GOOD_ID] <= b:
                if time.monotonic() > deadline:
                    raise AssertionError(f"batch {b}: the neighbours did not get the markers")
                for line in raw_in.lines(0.5):
                    mark = _marker_of(line)
                    if mark is None or mark[0] != GOOD_ID:
                        frames += 1
                    if mark is None:
                        since_marker += 1
                    elif mark[0] == FUZZ_ID:
                        mutant, frames_of_it = pending.pop(mark[1], (b"?", -1))
                        if since_marker != frames_of_it:
                            counts.findings.append(
                                f"mutant {mark[1]} gave {since_marker} frames, the codec accepts "
                                f"{frames_of_it}: {mutant[:80]!r}"
                            )
                        since_marker = 0
                    if mark is not None:
                        ident, k = mark
                        if k != next_mark[ident]:
                            counts.findings.append(
                                f"batch {b}: marker {ident:X}/{k} arrived, expected {next_mark[ident]}"
                            )
                        next_mark[ident] = k + 1
                        counts.markers_checked += 1
            counts.frames_forwarded += frames
            # the python-can neighbour saw the same frames (and could parse all of them)
            got = 0
            while got < frames + 1:  # + the good marker
                msg = bus.recv(timeout=timeout_s)
                if msg is None:
                    raise AssertionError(f"batch {b}: the hilbridge neighbour got {got} of {frames + 1}")
                got += 1
                if msg.is_extended_id and msg.arbitration_id in seen_bus and len(msg.data) == 4:
                    k = int.from_bytes(msg.data, "big")
                    if k != seen_bus[msg.arbitration_id]:
                        counts.findings.append(f"batch {b}: hilbridge neighbour got marker "
                                               f"{msg.arbitration_id:X}/{k} out of order")
                    seen_bus[msg.arbitration_id] = k + 1
            # the fuzz client: one reply for every command that did not become a frame
            while good.recv(0) is not None:  # the good sender receives the channel too
                pass
            want = commands - frames
            replies = 0
            deadline = time.monotonic() + timeout_s
            while replies < want:
                if time.monotonic() > deadline:
                    raise AssertionError(f"batch {b}: {replies} of {want} replies")
                for line in fuzz_in.lines(0.5):
                    if _is_reply(line):  # else its own frame (recvown) or the channel's (rawmode)
                        replies += 1
                        if line.split()[1] == b"error":
                            counts.error_replies += 1
                        else:
                            counts.ok_replies += 1
            b += 1
        # nothing owed: an echo is answered next
        fuzz.sock.setblocking(True)
        fuzz.send(b"< echo >")
        fuzz.sock.setblocking(False)
        deadline = time.monotonic() + timeout_s
        while True:
            lines = [line for line in fuzz_in.lines(0.5) if _is_reply(line)]
            if lines:
                if lines[0] != b"< echo":
                    counts.findings.append(f"an extra reply after the last batch: {lines[0]!r}")
                break
            if time.monotonic() > deadline:
                raise AssertionError("no answer to the final echo")
        if seen_bus[FUZZ_ID] != counts.inputs or next_mark[FUZZ_ID] != counts.inputs:
            counts.findings.append(
                f"fuzz markers: {next_mark[FUZZ_ID]} (raw) and {seen_bus[FUZZ_ID]} (hilbridge) "
                f"of {counts.inputs}"
            )
    finally:
        for c in (fuzz, raw):
            c.close()
        bus.shutdown()
        good.shutdown()
    return counts
