"""Decoders: every broken file is one clear line; candump's three layouts; BLF read strictly.

The fuzz loop (a few hundred damaged files per format here; benchmarks/fuzz_decoders.py
for thousands) checks that no damaged file ends in anything but a HilbridgeError.
"""

from __future__ import annotations

import zlib
from pathlib import Path

import can
import pytest
from _fuzz_decoders import FORMATS, decode_file, fuzz_format, valid_file
from _traffic import thesis_frames

from bridge.cli.main import main
from bridge.recording.blf import BlfReader
from bridge.recording.candump import CandumpReader
from bridge.recording.format import LogFormatError

pytestmark = pytest.mark.timeout(300)


def _one_line(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    code = main(argv)
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, err
    assert "Traceback" not in err and len(lines) == 1 and lines[0].startswith("hilbridge: error: "), err
    return lines[0]


# --- broken files of every format: one line -------------------------------------------------

@pytest.mark.parametrize("fmt", sorted(FORMATS))
@pytest.mark.parametrize("content", [b"", b"\x00", b"L", b"\xff" * 3])
def test_empty_and_tiny_files(tmp_path: Path, capsys: pytest.CaptureFixture[str], fmt: str, content: bytes) -> None:
    path = tmp_path / f"tiny{FORMATS[fmt][0]}"
    path.write_bytes(content)
    code = main(["decode", str(path)])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    if code != 0:  # an empty text log is a log with no frames; everything else is refused in one line
        assert [ln for ln in err.splitlines() if ln.strip()][-1].startswith("hilbridge: error: "), err
        assert len([ln for ln in err.splitlines() if ln.startswith("hilbridge: error")]) == 1


def _blf(tmp_path: Path, **kw: object) -> Path:
    path = tmp_path / "t.blf"
    with can.Logger(path, **kw) as log:  # type: ignore[arg-type]
        for m in thesis_frames(0.01):
            log(m)
    return path


def test_blf_zlib_error_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _blf(tmp_path)
    data = bytearray(path.read_bytes())
    data[144 + 32 + 4] ^= 0xFF  # inside the first container's deflate stream
    path.write_bytes(bytes(data))
    line = _one_line(capsys, ["decode", str(path)])
    assert "damaged BLF file at byte 144" in line


def test_blf_object_of_size_zero_ends_instead_of_looping(tmp_path: Path) -> None:
    """python-can's reader loops for ever on an inner object of size 0; ours names it."""
    path = _blf(tmp_path, compression_level=0)
    data = bytearray(path.read_bytes())
    first = data.index(b"LOBJ", 144 + 16)  # the first object inside the first container
    data[first + 8 : first + 12] = (0).to_bytes(4, "little")
    path.write_bytes(bytes(data))
    with pytest.raises(LogFormatError, match="an object of 0 bytes"):
        list(BlfReader(path))


def test_blf_cut_short_decodes_the_frames_before(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _blf(tmp_path, compression_level=0)
    path.write_bytes(path.read_bytes()[:-100])
    line = _one_line(capsys, ["decode", str(path)])
    assert "cut short" in line


@pytest.mark.parametrize("level", [-1, 0])
def test_blf_reader_matches_python_can_on_valid_files(tmp_path: Path, level: int) -> None:
    msgs = thesis_frames(0.6)  # > 128 KiB: several containers, objects across their boundaries
    msgs += [can.Message(timestamp=101.0, arbitration_id=0x1ABCDEF, is_extended_id=True, data=b"\x01\x02",
                         channel="control", is_rx=False),
             can.Message(timestamp=101.1, arbitration_id=0x12, is_remote_frame=True, dlc=4, channel="control"),
             can.Message(timestamp=101.2, is_error_frame=True, channel="control")]
    path = tmp_path / "big.blf"
    with can.Logger(path, compression_level=level) as log:  # type: ignore[arg-type]
        for m in msgs:
            log(m)
    ours, theirs = list(BlfReader(path)), list(can.LogReader(path))
    assert len(ours) == len(theirs) == len(msgs)
    for a, b in zip(ours, theirs, strict=True):
        assert a.equals(b, timestamp_delta=None) and a.timestamp == b.timestamp and a.is_rx == b.is_rx


def test_mcap_cut_short_is_one_warning(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """An MCAP cut short gives the frames before the cut, with one warning (as a crashed run leaves it)."""
    path = valid_file("mcap", tmp_path)
    path.write_bytes(path.read_bytes()[:20])
    assert main(["decode", str(path)]) == 0
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("warning: ") == 1 and "incomplete MCAP recording" in err


def test_mcap_not_mcap_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "x.mcap"
    path.write_bytes(b"PK\x03\x04 not an mcap file")
    _one_line(capsys, ["decode", str(path)])


def test_asc_damaged_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = valid_file("asc", tmp_path)
    path.write_bytes(path.read_bytes().replace(b" 200 ", b" 2zz ", 1))
    code = main(["decode", str(path)])
    err = capsys.readouterr().err
    assert "Traceback" not in err and (code == 0 or err.count("hilbridge: error:") == 1), err


def test_a_directory_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "x.blf").mkdir()
    assert "is not a file" in _one_line(capsys, ["decode", str(tmp_path / "x.blf")])


# --- candump: all three output layouts ----------------------------------------------------

def _as_tuple(m: can.Message) -> tuple[object, ...]:
    return (m.arbitration_id, m.is_extended_id, m.is_fd, m.is_remote_frame, m.is_error_frame, bytes(m.data),
            str(m.channel))


@pytest.mark.parametrize("fmt", ["candump", "candump-ta", "candump-L"])
def test_candump_layouts_read_the_same_frames(tmp_path: Path, fmt: str) -> None:
    msgs = thesis_frames(0.004)
    got = list(CandumpReader(valid_file(fmt, tmp_path)))
    assert [_as_tuple(m) for m in got] == [_as_tuple(m) for m in msgs]
    if fmt != "candump":  # the default layout has no time
        assert [m.timestamp for m in got] == pytest.approx([m.timestamp for m in msgs], abs=1e-6)


def test_default_candump_as_log_decodes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``candump vcan0 > x.log``: was "too many values to unpack"."""
    path = valid_file("candump", tmp_path)
    assert main(["decode", str(path), "--signals", "force.fz"]) == 0
    out = capsys.readouterr().out.splitlines()
    n_force = sum(m.arbitration_id == 0x200 for m in thesis_frames(0.004))
    assert len(out) == 1 + n_force * 10  # header + 10 samples per force frame


CANDUMP_SAMPLES = """\
  vcan0  123   [4]  DE AD BE EF
  vcan0  12345678   [2]  01 02
  vcan0  123   [0]  remote request
  vcan0  200  [12]  00 01 02 03 04 05 06 07 08 09 0A 0B
  vcan0  TX B E  201  [16]  00 01 02 03 04 05 06 07 08 09 0A 0B 0C 0D 0E 0F
  vcan0  124   [3]  31 32 33   '123'
  vcan0  20000004   [8]  00 04 00 00 00 00 00 00   ERRORFRAME
\tcontroller-problem{rx-error-warning}
(2024-05-01 10:00:00.250000)  vcan0  125   [1]  FF
(0.000123)  vcan0  126   [1]  FE
(1700000000.000001) vcan0 127#11223344
(1700000000.000002) vcan0 128##1AABB
(1700000000.000003) vcan0 129#R5
(1700000000.000004) vcan0 12A#11 T
"""


def test_candump_variants(tmp_path: Path) -> None:
    path = tmp_path / "mixed.log"
    path.write_text(CANDUMP_SAMPLES)
    got = list(CandumpReader(path))
    assert [m.arbitration_id for m in got] == [0x123, 0x12345678, 0x123, 0x200, 0x201, 0x124, 0x4, 0x125, 0x126,
                                                0x127, 0x128, 0x129, 0x12A]
    assert got[1].is_extended_id and got[2].is_remote_frame and got[3].is_fd and len(got[3].data) == 12
    assert got[4].bitrate_switch and got[4].error_state_indicator and not got[4].is_rx
    assert got[5].data == b"123" and got[6].is_error_frame
    assert got[8].timestamp == pytest.approx(0.000123) and got[7].timestamp > 1.7e9
    assert got[10].is_fd and got[10].bitrate_switch and not got[10].error_state_indicator and got[10].data == b"\xaa\xbb"
    assert got[11].is_remote_frame and got[11].dlc == 5 and not got[12].is_rx


@pytest.mark.parametrize("line, why", [
    ("  vcan0  123   [4]  DE AD", "announces 4 data bytes"),
    ("  vcan0  123  [13]  " + " ".join(["00"] * 13), "not a CAN FD length"),
    ("(1.0) vcan0 123#ABC", "whole hex bytes"),
    ("(1.0) vcan0 123#" + "00" * 9, "at most 8"),
    ("(1.0) vcan0 5FFFFFFF#00", "beyond 29 bits"),
    ("(nan) vcan0 123#00", "not a finite time"),
    ("(x) vcan0 123#00", "not a candump time"),
    ("hello world", "is not a candump line"),
])
def test_candump_bad_lines_are_named(tmp_path: Path, line: str, why: str) -> None:
    path = tmp_path / "bad.log"
    path.write_text("(1.0) vcan0 123#00\n" + line + "\n")
    with pytest.raises(LogFormatError, match=why) as info:
        list(CandumpReader(path))
    assert f"{path}:2:" in str(info.value)


def test_binary_file_as_candump_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "bin.log"
    path.write_bytes(zlib.compress(bytes(range(256)) * 200, 0))
    with pytest.raises(LogFormatError):
        decode_file(path)


# --- the fuzz loop ------------------------------------------------------------------------

@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_fuzzed_files_never_end_in_a_traceback(tmp_path: Path, fmt: str) -> None:
    counts = fuzz_format(fmt, 250, tmp_path, seed=11)
    assert counts.tracebacks == 0, "\n".join(counts.failures)
    assert counts.files == 250 and counts.refused > 0  # the mutations do break files
