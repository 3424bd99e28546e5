"""Vector BLF logs read strictly: every size checked, one clear error for a damaged file.

python-can writes BLF (``can.Logger("x.blf")``). Its reader, given a damaged file, raises
whatever its parsing hits (``zlib.error``, ``struct.error``, ``BLFParseError``) and loops
for ever on an object whose size field is 0. This reader walks the same structures (the
layouts of python-can's ``can.io.blf``, after Toby Lorenz's vector_blf) and yields the
same :class:`can.Message` objects for a valid file, but checks every size before it is
used, so that a damaged file ends in :class:`LogFormatError` naming the byte offset.

File layout::

    file header    "LOGG", header size, ..., start time (SYSTEMTIME)        padded to its size
    objects        "LOBJ", header size, header version, object size, type + body, object size % 4 pad
                   type 10 = log container: compression (0 none, 2 zlib), uncompressed size, data
    in containers  the same objects (CAN 1/86, CAN FD 100/101, error 73, others skipped),
                   found within 8 bytes of the previous one's end; an object may continue
                   in the next container
"""

from __future__ import annotations

import os
import zlib
from collections.abc import Generator, Iterator
from decimal import Decimal
from pathlib import Path
from typing import BinaryIO

import can
from can.io.blf import (
    CAN_ERROR_EXT,
    CAN_ERROR_EXT_STRUCT,
    CAN_FD_MESSAGE,
    CAN_FD_MESSAGE_64,
    CAN_FD_MSG_64_STRUCT,
    CAN_FD_MSG_STRUCT,
    CAN_MESSAGE,
    CAN_MESSAGE2,
    CAN_MSG_EXT,
    CAN_MSG_STRUCT,
    DIR,
    FILE_HEADER_STRUCT,
    LOG_CONTAINER,
    LOG_CONTAINER_STRUCT,
    NO_COMPRESSION,
    OBJ_HEADER_BASE_STRUCT,
    OBJ_HEADER_V1_STRUCT,
    OBJ_HEADER_V2_STRUCT,
    REMOTE_FLAG,
    TIME_ONE_NANS_FACTOR,
    TIME_TEN_MICS_FACTOR,
    ZLIB_DEFLATE,
    systemtime_to_timestamp,
)
from can.util import dlc2len

from bridge.recording.format import LogFormatError

#: Largest uncompressed container accepted (python-can and Vector write 128 KiB).
MAX_CONTAINER_BYTES = 64 * 1024 * 1024
#: Largest file header accepted (144 bytes in every file seen).
MAX_FILE_HEADER_BYTES = 4096
_BASE = OBJ_HEADER_BASE_STRUCT.size
_HEADER_SIZE = {1: _BASE + OBJ_HEADER_V1_STRUCT.size, 2: _BASE + OBJ_HEADER_V2_STRUCT.size}
_BODY = {CAN_MESSAGE: CAN_MSG_STRUCT, CAN_MESSAGE2: CAN_MSG_STRUCT, CAN_FD_MESSAGE: CAN_FD_MSG_STRUCT,
         CAN_FD_MESSAGE_64: CAN_FD_MSG_64_STRUCT, CAN_ERROR_EXT: CAN_ERROR_EXT_STRUCT}


class BlfReader:
    """Iterate the CAN frames of a BLF file (``can.Message``, as python-can's BLFReader gives them).

    The file header is read (and checked) when the reader is made; each iteration reads
    the file again from its first object. ``stop()`` is a no-op.
    """

    def __init__(self, file: str | os.PathLike[str]) -> None:
        self.path = Path(file)
        with self.path.open("rb") as fh:
            self._first_object, self.start_timestamp = self._file_header(fh)

    def _error(self, offset: int, what: str) -> LogFormatError:
        return LogFormatError(f"{self.path}: damaged BLF file at byte {offset}: {what}")

    def _file_header(self, fh: BinaryIO) -> tuple[int, float]:
        data = fh.read(FILE_HEADER_STRUCT.size)
        if len(data) < FILE_HEADER_STRUCT.size or data[:4] != b"LOGG":
            shown = "it is empty" if not data else f"it starts with {data[:8]!r}"
            raise LogFormatError(f"{self.path}: not a BLF file ({shown}; a BLF file starts with b'LOGG' and a "
                                 f"{FILE_HEADER_STRUCT.size}-byte header)")
        header = FILE_HEADER_STRUCT.unpack(data)
        size = int(header[1])
        if not FILE_HEADER_STRUCT.size <= size <= MAX_FILE_HEADER_BYTES:
            raise self._error(4, f"the file header claims {size} bytes (a BLF header has "
                                 f"{FILE_HEADER_STRUCT.size}..{MAX_FILE_HEADER_BYTES})")
        return size, float(systemtime_to_timestamp(header[14:22]))

    def stop(self) -> None:
        """Nothing to close between iterations."""

    def __iter__(self) -> Iterator[can.Message]:
        with self.path.open("rb") as fh:
            fh.seek(self._first_object)
            tail = b""
            container_at = self._first_object
            while True:
                offset = fh.tell()
                head = fh.read(_BASE)
                if not head:
                    break
                if len(head) < _BASE:
                    raise self._error(offset, f"the file ends inside an object header ({len(head)} of {_BASE} "
                                              "bytes): it was cut short")
                signature, _, _, size, kind = OBJ_HEADER_BASE_STRUCT.unpack(head)
                if signature != b"LOBJ":
                    raise self._error(offset, f"{signature!r} where an object starts (b'LOBJ')")
                if size < _BASE:
                    raise self._error(offset, f"an object of {size} bytes (its header alone is {_BASE})")
                body = fh.read(size - _BASE)
                if len(body) < size - _BASE:
                    raise self._error(offset, f"the file ends inside a {size}-byte object: it was cut short")
                fh.read(size % 4)  # padding, as python-can writes and reads it
                if kind != LOG_CONTAINER:
                    continue  # top-level objects other than containers carry no frames
                container_at = offset
                buffer = tail + self._container(body, offset)
                consumed = yield from self._objects(buffer, offset)
                tail = buffer[consumed:]
            if len(tail) >= _BASE and b"LOBJ" in tail[:8]:
                raise self._error(container_at, f"the last object is incomplete ({len(tail)} bytes left over): the "
                                           "file was cut short")

    def _container(self, body: bytes, offset: int) -> bytes:
        """The uncompressed data of a log container object (``body``: after the base header)."""
        if len(body) < LOG_CONTAINER_STRUCT.size:
            raise self._error(offset, f"a log container of {len(body)} bytes (its header alone is "
                                      f"{LOG_CONTAINER_STRUCT.size})")
        method, declared = LOG_CONTAINER_STRUCT.unpack_from(body)
        payload = body[LOG_CONTAINER_STRUCT.size:]
        if declared > MAX_CONTAINER_BYTES:
            raise self._error(offset, f"a log container claims {declared} uncompressed bytes (at most "
                                      f"{MAX_CONTAINER_BYTES})")
        if method == NO_COMPRESSION:
            data = payload[:declared]
        elif method == ZLIB_DEFLATE:
            try:
                data = zlib.decompressobj().decompress(payload, declared)
            except zlib.error as exc:
                raise self._error(offset, f"a log container does not inflate (zlib: {exc})") from None
        else:
            raise self._error(offset, f"unknown compression method {method} (0 none, 2 zlib)")
        if len(data) != declared:
            raise self._error(offset, f"a log container holds {len(data)} bytes, its header says {declared}")
        return data

    def _objects(self, data: bytes, container_at: int) -> Generator[can.Message, None, int]:
        """The frames of the objects in ``data``; returns (as the generator's value) the bytes consumed.

        An object that does not end in ``data`` is left for the next container.
        """
        pos = 0
        n = len(data)
        while True:
            found = data.find(b"LOBJ", pos, pos + 8)
            if found < 0:
                if pos + 8 > n:
                    return pos  # the rest is padding, or the start of an object continued later
                raise self._error(container_at, f"no object within 8 bytes of byte {pos} of a container")
            if found + _BASE > n:
                return found
            _, header_size, version, size, kind = OBJ_HEADER_BASE_STRUCT.unpack_from(data, found)
            if version not in _HEADER_SIZE:
                raise self._error(container_at, f"an object with header version {version} (1 or 2)")
            if not _HEADER_SIZE[version] <= header_size <= size:
                raise self._error(container_at, f"an object of {size} bytes with a {header_size}-byte header "
                                                f"(version {version} needs {_HEADER_SIZE[version]})")
            end = found + size
            if end > n:
                if size > MAX_CONTAINER_BYTES:
                    raise self._error(container_at, f"an object claims {size} bytes")
                return found
            body = found + header_size
            layout = _BODY.get(kind)
            if layout is not None:
                if body + layout.size > end:
                    raise self._error(container_at, f"a frame object (type {kind}) of {size} bytes is too short "
                                                    f"for its {layout.size}-byte record")
                yield self._frame(data, found, version, kind, body, end)
            pos = end

    def _frame(self, data: bytes, at: int, version: int, kind: int, body: int, end: int) -> can.Message:
        """One frame object (python-can's BLFReader field for field)."""
        if version == 1:
            flags, _, _, stamp = OBJ_HEADER_V1_STRUCT.unpack_from(data, at + _BASE)
        else:
            flags, _, _, stamp = OBJ_HEADER_V2_STRUCT.unpack_from(data, at + _BASE)
        factor = TIME_TEN_MICS_FACTOR if flags == 1 else TIME_ONE_NANS_FACTOR
        t = float(Decimal(stamp) * factor) + self.start_timestamp
        if kind in (CAN_MESSAGE, CAN_MESSAGE2):
            channel, msg_flags, dlc, can_id, can_data = CAN_MSG_STRUCT.unpack_from(data, body)
            return can.Message(timestamp=t, arbitration_id=can_id & 0x1FFFFFFF, is_extended_id=bool(can_id & CAN_MSG_EXT),
                               is_remote_frame=bool(msg_flags & REMOTE_FLAG), is_rx=not bool(msg_flags & DIR),
                               dlc=dlc, data=can_data[:dlc], channel=channel - 1)
        if kind == CAN_ERROR_EXT:
            members = CAN_ERROR_EXT_STRUCT.unpack_from(data, body)
            dlc, can_id = members[5], members[7]
            return can.Message(timestamp=t, is_error_frame=True, is_extended_id=bool(can_id & CAN_MSG_EXT),
                               arbitration_id=can_id & 0x1FFFFFFF, dlc=dlc, data=members[9][:dlc],
                               channel=members[0] - 1)
        if kind == CAN_FD_MESSAGE:
            channel, msg_flags, dlc, can_id, _, _, fd_flags, valid, can_data = CAN_FD_MSG_STRUCT.unpack_from(data, body)
            return can.Message(timestamp=t, arbitration_id=can_id & 0x1FFFFFFF, is_extended_id=bool(can_id & CAN_MSG_EXT),
                               is_remote_frame=bool(msg_flags & REMOTE_FLAG), is_fd=bool(fd_flags & 0x1),
                               is_rx=not bool(msg_flags & DIR), bitrate_switch=bool(fd_flags & 0x2),
                               error_state_indicator=bool(fd_flags & 0x4), dlc=_dlc_length(dlc),
                               data=can_data[:valid], channel=channel - 1)
        # CAN_FD_MESSAGE_64
        (channel, dlc, valid, _, can_id, _, fd_flags, _, _, _, _, _, direction, ext_offset,
         _) = CAN_FD_MSG_64_STRUCT.unpack_from(data, body)
        start = body + CAN_FD_MSG_64_STRUCT.size
        # as python-can (its issue 1905): valid bytes beyond the object are zero padding
        field_end = min(start + valid, at + (ext_offset or (end - at)))
        payload = data[start:max(start, field_end)].ljust(valid, b"\x00")
        return can.Message(timestamp=t, arbitration_id=can_id & 0x1FFFFFFF, is_extended_id=bool(can_id & CAN_MSG_EXT),
                           is_remote_frame=bool(fd_flags & 0x0010), is_fd=bool(fd_flags & 0x1000), is_rx=not direction,
                           bitrate_switch=bool(fd_flags & 0x2000), error_state_indicator=bool(fd_flags & 0x4000),
                           dlc=_dlc_length(dlc), data=payload, channel=channel - 1)


def _dlc_length(dlc: int) -> int:
    """Data length of a CAN FD DLC (python-can's dlc2len; DLCs above 15 are 64 bytes)."""
    return dlc2len(min(dlc, 15))

