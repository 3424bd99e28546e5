"""Properties of the socketcand codec (protocols/socketcand.py), checked with hypothesis.

What a client formats, the hub parses and re-encodes, and a client decodes back to the same
frame; any bytes at all give a value or the codec's own error, never another exception.
"""

from __future__ import annotations

import contextlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocols.socketcand import (
    FRAME_COMMANDS,
    MAX_LINE_BYTES,
    BadCommand,
    BadLine,
    HubRejected,
    Received,
    command_tokens,
    decode_line,
    error_reply,
    format_fdsend,
    format_send,
    format_senderror,
    format_sendrtr,
    parse_id,
    split_messages,
)
from protocols.wires import FD_LENGTHS

# derandomized: the same examples on every run (deterministic CI); the long runs are
# benchmarks/fuzz.py
EXAMPLES = settings(max_examples=200, deadline=None, derandomize=True, database=None)
MANY = settings(max_examples=1000, deadline=None, derandomize=True, database=None)
TS = b"1700000000.123456"


def _through_the_hub(command: bytes) -> Received:
    """``command`` as the hub parses and forwards it, then as a client decodes the line."""
    pieces, rest = split_messages(command)
    assert rest == b"" and len(pieces) == 1
    toks = command_tokens(pieces[0])
    line = FRAME_COMMANDS[toks[0]](toks, TS, parse_id)
    pieces, rest = split_messages(line)
    assert rest == b"" and len(pieces) == 1
    got = decode_line(pieces[0])
    assert got is not None
    return got


ident = st.one_of(
    st.tuples(st.integers(0, 0x7FF), st.just(False)),
    st.tuples(st.integers(0, 0x1FFFFFFF), st.just(True)),
)


@EXAMPLES
@given(ident, st.binary(max_size=8))
def test_classic_frames_round_trip(idx: tuple[int, bool], data: bytes) -> None:
    got = _through_the_hub(format_send(idx[0], idx[1], data))
    assert (got.arbitration_id, got.is_extended_id, got.data, got.is_fd) == (*idx, data, False)
    assert got.timestamp == float(TS)


@EXAMPLES
@given(ident, st.sampled_from(FD_LENGTHS).flatmap(lambda n: st.binary(min_size=n, max_size=n)),
       st.booleans(), st.booleans())
def test_fd_frames_round_trip(idx: tuple[int, bool], data: bytes, brs: bool, esi: bool) -> None:
    got = _through_the_hub(format_fdsend(idx[0], idx[1], data, brs=brs, esi=esi))
    assert (got.arbitration_id, got.is_extended_id, got.data) == (*idx, data)
    assert (got.is_fd, got.bitrate_switch, got.error_state_indicator) == (True, brs, esi)


@EXAMPLES
@given(ident, st.integers(0, 8))
def test_remote_frames_round_trip(idx: tuple[int, bool], dlc: int) -> None:
    got = _through_the_hub(format_sendrtr(idx[0], idx[1], dlc))
    assert (got.arbitration_id, got.is_extended_id, got.is_remote_frame, got.dlc) == (*idx, True, dlc)


@EXAMPLES
@given(st.integers(0, 0x1FFFFFFF), st.binary(max_size=8))
def test_error_frames_round_trip(cls: int, data: bytes) -> None:
    got = _through_the_hub(format_senderror(cls, data))
    assert (got.arbitration_id, got.data, got.is_error_frame) == (cls, data, True)


@MANY
@given(st.binary(max_size=700))
def test_any_bytes_give_tokens_or_bad_command_and_what_is_forwarded_decodes(piece: bytes) -> None:
    try:
        toks = command_tokens(piece)
    except BadCommand as exc:
        assert isinstance(exc.args[0], bytes)
        return
    assert len(piece.lstrip()) + 1 <= MAX_LINE_BYTES
    encode = FRAME_COMMANDS.get(toks[0])
    if encode is None:
        return
    try:
        line = encode(toks, TS, parse_id)
    except BadCommand:
        return
    assert line.count(b">") == 1 and line.endswith(b" >")
    assert decode_line(line[:-1]) is not None  # the hub forwards only what a client can parse


@EXAMPLES
@given(st.lists(st.sampled_from([b"<", b">", b" ", b"frame", b"fdframe", b"rtr", b"error", b"own",
                                 b"hub:", b"123", b"1FFFFFFF", b"9" * 40, b"1.5", b"nan", b"0A",
                                 b"G", b"\xff", b"ok", b"echo"]), max_size=12).map(b"".join))
def test_any_line_from_the_hub_decodes_or_raises_the_codecs_errors(piece: bytes) -> None:
    with contextlib.suppress(BadLine, HubRejected):  # anything else fails the test
        decode_line(piece)


@EXAMPLES
@given(st.binary(max_size=300))
def test_an_error_reply_is_one_message_whatever_it_quotes(message: bytes) -> None:
    reply = error_reply(TS, message)
    pieces, rest = split_messages(reply)
    assert rest == b"" and len(pieces) == 1
    with pytest.raises(HubRejected):
        decode_line(pieces[0])


@pytest.mark.parametrize("digits", [4301, 100_000])
def test_huge_numbers_from_the_hub_are_bad_lines_not_value_errors(digits: int) -> None:
    for line in (b"< frame %b 1.0 00" % (b"1" * digits), b"< rtr 123 1.0 %b" % (b"1" * digits),
                 b"< frame 123 %b 00" % (b"1" * digits)):
        with pytest.raises(BadLine):
            decode_line(line)
