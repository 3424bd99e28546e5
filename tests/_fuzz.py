"""Seeded mutation of valid inputs, for the fuzz tests and benchmarks/fuzz*.py.

Every mutator takes a valid input and a ``random.Random`` and returns a damaged copy;
:func:`mutate` picks one (or several, stacked) by the generator, so a seed reproduces
the whole sequence. Binary mutators aim at what breaks parsers: length fields (aligned
words set to 0, 1, 0x7FFFFFFF, 0xFFFFFFFF), truncation, bit flips, repeated and deleted
spans; text mutators at lines, digits and separators.
"""

from __future__ import annotations

import random
import struct
from collections.abc import Callable

_EXTREMES = (0, 1, 2, 0x7F, 0x80, 0xFF, 0x7FFF, 0xFFFF, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFF)


def _flip_bits(data: bytes, rng: random.Random) -> bytes:
    if not data:
        return b"\x00"
    b = bytearray(data)
    for _ in range(rng.randint(1, 8)):
        i = rng.randrange(len(b))
        b[i] ^= 1 << rng.randrange(8)
    return bytes(b)


def _random_bytes(data: bytes, rng: random.Random) -> bytes:
    if not data:
        return bytes([rng.randrange(256)])
    b = bytearray(data)
    for _ in range(rng.randint(1, 16)):
        b[rng.randrange(len(b))] = rng.randrange(256)
    return bytes(b)


def _truncate(data: bytes, rng: random.Random) -> bytes:
    return data[: rng.randrange(len(data))] if data else data


def _cut_tail(data: bytes, rng: random.Random) -> bytes:
    """Lose the last few bytes: a file whose writer died."""
    return data[: max(0, len(data) - rng.randint(1, 64))]


def _insert(data: bytes, rng: random.Random) -> bytes:
    i = rng.randrange(len(data) + 1)
    return data[:i] + bytes(rng.randrange(256) for _ in range(rng.randint(1, 32))) + data[i:]


def _delete(data: bytes, rng: random.Random) -> bytes:
    if not data:
        return data
    i = rng.randrange(len(data))
    return data[:i] + data[i + rng.randint(1, 64):]


def _repeat(data: bytes, rng: random.Random) -> bytes:
    if not data:
        return data
    i = rng.randrange(len(data))
    span = data[i : i + rng.randint(1, 256)]
    return data[:i] + span * rng.randint(2, 4) + data[i:]


def _fill(data: bytes, rng: random.Random) -> bytes:
    if not data:
        return data
    i = rng.randrange(len(data))
    n = rng.randint(1, 64)
    return data[:i] + bytes([rng.choice((0x00, 0xFF))]) * n + data[i + n :]


def _word(data: bytes, rng: random.Random) -> bytes:
    """An aligned 16/32/64-bit word set to an extreme: what length and count fields hate."""
    if len(data) < 8:
        return _flip_bits(data, rng)
    size = rng.choice((2, 4, 8))
    i = rng.randrange(0, len(data) - size + 1, size)
    value = rng.choice(_EXTREMES)
    packed = struct.pack({2: "<H", 4: "<I", 8: "<Q"}[size], value & ((1 << (8 * size)) - 1))
    return data[:i] + packed + data[i + size :]


def _splice(data: bytes, rng: random.Random) -> bytes:
    """Swap two spans (records out of order)."""
    if len(data) < 4:
        return data[::-1]
    i, j = sorted(rng.sample(range(len(data)), 2))
    k = min(len(data), j + (j - i))
    return data[:i] + data[j:k] + data[i:j] + data[k:]


BINARY_MUTATORS: tuple[Callable[[bytes, random.Random], bytes], ...] = (
    _flip_bits, _random_bytes, _truncate, _cut_tail, _insert, _delete, _repeat, _fill, _word, _splice,
)


def _line_op(data: bytes, rng: random.Random) -> bytes:
    lines = data.split(b"\n")
    if not lines:
        return data
    i = rng.randrange(len(lines))
    op = rng.randrange(5)
    if op == 0:
        del lines[i]
    elif op == 1:
        lines.insert(i, lines[i])
    elif op == 2:
        j = rng.randrange(len(lines))
        lines[i], lines[j] = lines[j], lines[i]
    elif op == 3:
        lines[i] = lines[i][: rng.randrange(len(lines[i]) + 1)]
    else:
        lines.insert(i, bytes(rng.choice(b" \t#()[].-_0123456789ABCDEFabcdefxRTLvcan") for _ in range(rng.randint(1, 80))))
    return b"\n".join(lines)


def _digits(data: bytes, rng: random.Random) -> bytes:
    """Replace characters by digits, hex letters, separators and huge numbers."""
    if not data:
        return b"0"
    b = bytearray(data)
    for _ in range(rng.randint(1, 8)):
        i = rng.randrange(len(b))
        choice = rng.randrange(4)
        if choice == 0:
            b[i] = rng.choice(b"0123456789ABCDEFabcdef")
        elif choice == 1:
            b[i] = rng.choice(b" \t#[]()._-:;,=\r")
        elif choice == 2:
            b[i : i + 1] = b"9" * rng.randint(10, 5000)
        else:
            b[i : i + 1] = rng.choice((b"nan", b"inf", b"-1", b"1e999", b"\x00", b"\xff\xfe", b"##", b"#R"))
    return bytes(b)


TEXT_MUTATORS: tuple[Callable[[bytes, random.Random], bytes], ...] = (
    _line_op, _digits, _truncate, _cut_tail, _flip_bits, _delete, _repeat, _insert,
)


def mutate(data: bytes, rng: random.Random, *, text: bool = False) -> bytes:
    """A damaged copy of ``data``: one to three mutations, stacked (1 in 50: empty or one byte)."""
    roll = rng.random()
    if roll < 0.01:
        return b""
    if roll < 0.02:
        return data[:1]
    pool = TEXT_MUTATORS if text else BINARY_MUTATORS
    out = data
    for _ in range(rng.choice((1, 1, 1, 2, 3))):
        out = rng.choice(pool)(out, rng)
    return out
