"""TensorBoard scalar logs written directly, with no TensorBoard, TensorFlow or protobuf install.

An event file is a TFRecord stream of serialised `tensorflow.Event` protos:

    record = uint64 length | uint32 masked_crc32c(length) | data | uint32 masked_crc32c(data)
    Event   { double wall_time = 1; int64 step = 2; string file_version = 3; Summary summary = 5; }
    Summary { repeated Value value = 1; }   Value { string tag = 1; float simple_value = 2; }

Only those fields are written, so `tensorboard --logdir run_dir/tensorboard` shows every scalar. The
writer appends and flushes after each `scalars` call, so a crash loses at most the call in flight, and
a resumed run keeps writing new files beside the old ones (TensorBoard merges the files of a folder).
`read_scalars` parses the files back (used by the tests and handy in notebooks).
"""

from __future__ import annotations

import itertools
import math
import os
import pathlib
import socket
import struct
import time
from typing import Iterator, Mapping

_CRC_TABLE = []
for _n in range(256):
    _c = _n
    for _ in range(8):
        _c = (_c >> 1) ^ 0x82F63B78 if _c & 1 else _c >> 1  # Castagnoli polynomial, reflected
    _CRC_TABLE.append(_c)


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli), the checksum TFRecord uses."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc = _CRC_TABLE[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def _masked_crc(data: bytes) -> int:
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


# ------------------------------------------------------------------------------- protobuf encoding
def _varint(value: int) -> bytes:
    if value < 0:
        value += 1 << 64  # int64 two's complement, as protobuf encodes negative int64
    out = bytearray()
    while True:
        bits = value & 0x7F
        value >>= 7
        if value:
            out.append(bits | 0x80)
        else:
            out.append(bits)
            return bytes(out)


def _field_bytes(number: int, payload: bytes) -> bytes:
    return _varint((number << 3) | 2) + _varint(len(payload)) + payload


def _event(wall_time: float, step: int, *, file_version: str | None = None, scalars: Mapping[str, float] | None = None) -> bytes:
    out = _varint((1 << 3) | 1) + struct.pack("<d", wall_time) + _varint(2 << 3) + _varint(int(step))
    if file_version is not None:
        out += _field_bytes(3, file_version.encode())
    if scalars:
        summary = b"".join(
            _field_bytes(1, _field_bytes(1, tag.encode()) + _varint((2 << 3) | 5) + struct.pack("<f", value))
            for tag, value in scalars.items()
        )
        out += _field_bytes(5, summary)
    return out


def _record(data: bytes) -> bytes:
    header = struct.pack("<Q", len(data))
    return header + struct.pack("<I", _masked_crc(header)) + data + struct.pack("<I", _masked_crc(data))


_FILES_OPENED = itertools.count()


class SummaryWriter:
    """Append scalar summaries to a new `logdir/events.out.tfevents.<time>.<host>.<pid>.<n>`."""

    def __init__(self, logdir: str | os.PathLike):
        self.logdir = pathlib.Path(logdir)
        self.logdir.mkdir(parents=True, exist_ok=True)
        now = time.time()
        # the counter keeps two writers opened within one second by one process apart (as TensorFlow does)
        name = f"events.out.tfevents.{int(now)}.{socket.gethostname()}.{os.getpid()}.{next(_FILES_OPENED)}"
        self.path = self.logdir / name
        self._file = open(self.path, "ab")
        self._file.write(_record(_event(now, 0, file_version="brain.Event:2")))
        self._file.flush()

    def scalars(self, step: int, values: Mapping[str, float]) -> None:
        """Write the finite entries of `{tag: value}` at `step` (non-finite values are skipped)."""
        clean = {str(k): float(v) for k, v in values.items() if math.isfinite(float(v))}
        if clean:
            self._file.write(_record(_event(time.time(), step, scalars=clean)))
            self._file.flush()

    def close(self) -> None:
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ------------------------------------------------------------------------------------------ reading
def _read_varint(buf: bytes, pos: int) -> tuple[int, int]:
    shift = value = 0
    while True:
        byte = buf[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return value, pos
        shift += 7


def _fields(buf: bytes) -> Iterator[tuple[int, int, object]]:
    pos = 0
    while pos < len(buf):
        key, pos = _read_varint(buf, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _read_varint(buf, pos)
        elif wire == 1:
            value, pos = buf[pos : pos + 8], pos + 8
        elif wire == 5:
            value, pos = buf[pos : pos + 4], pos + 4
        elif wire == 2:
            size, pos = _read_varint(buf, pos)
            value, pos = buf[pos : pos + size], pos + size
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        yield number, wire, value


def read_records(path: str | os.PathLike) -> Iterator[bytes]:
    """The records of one TFRecord file; raises ValueError on a corrupt length or data checksum."""
    data = pathlib.Path(path).read_bytes()
    pos = 0
    while pos < len(data):
        if pos + 12 > len(data):
            raise ValueError(f"{path}: truncated record header at byte {pos}")
        header = data[pos : pos + 8]
        (length,) = struct.unpack("<Q", header)
        (crc,) = struct.unpack("<I", data[pos + 8 : pos + 12])
        if crc != _masked_crc(header):
            raise ValueError(f"{path}: bad length checksum at byte {pos}")
        body = data[pos + 12 : pos + 12 + length]
        end = pos + 12 + length + 4
        if end > len(data):
            raise ValueError(f"{path}: truncated record at byte {pos}")
        (crc,) = struct.unpack("<I", data[end - 4 : end])
        if crc != _masked_crc(body):
            raise ValueError(f"{path}: bad data checksum at byte {pos}")
        yield body
        pos = end


def read_scalars(logdir: str | os.PathLike) -> dict[str, list[tuple[int, float]]]:
    """{tag: [(step, value), ...]} from every event file under `logdir` (files in name order)."""
    out: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(pathlib.Path(logdir).glob("events.out.tfevents.*")):
        for record in read_records(path):
            step, values = 0, []
            for number, _, value in _fields(record):
                if number == 2:
                    step = value
                elif number == 5:
                    for n_val, _, val in _fields(value):
                        if n_val != 1:
                            continue
                        tag, simple = None, None
                        for n, _, v in _fields(val):
                            if n == 1:
                                tag = v.decode()
                            elif n == 2:
                                (simple,) = struct.unpack("<f", v)
                        if tag is not None and simple is not None:
                            values.append((tag, simple))
            for tag, simple in values:
                out.setdefault(tag, []).append((int(step), float(simple)))
    return out
