"""TensorBoard event files written without TensorBoard: checksums, protobuf fields, round trip, corruption."""

import pathlib
import struct

import pytest

from secd_jax import tensorboard


def test_crc32c_known_values():
    # RFC 3720 (iSCSI) B.4 test vectors and the standard check value
    assert tensorboard.crc32c(b"123456789") == 0xE3069283
    assert tensorboard.crc32c(bytes(32)) == 0x8A9136AA
    assert tensorboard.crc32c(bytes([0xFF] * 32)) == 0x62A8AB43
    assert tensorboard.crc32c(bytes(range(32))) == 0x46DD794E


def test_event_bytes_match_the_protobuf_encoding():
    # Event{wall_time=1.5, step=300, summary{value{tag="a", simple_value=2.0}}}, encoded by hand
    expected = (
        b"\x09" + struct.pack("<d", 1.5) + b"\x10\xac\x02"
        + b"\x2a\x0a" + b"\x0a\x08" + b"\x0a\x01a" + b"\x15" + struct.pack("<f", 2.0)
    )
    assert tensorboard._event(1.5, 300, scalars={"a": 2.0}) == expected


def test_round_trip_across_files_skips_non_finite(tmp_path):
    with tensorboard.SummaryWriter(tmp_path) as w:
        w.scalars(0, {"train/loss": 9.0, "eval/success_rate": 0.25})
        w.scalars(500, {"train/loss": 6.5, "bad": float("nan")})
    with tensorboard.SummaryWriter(tmp_path) as w:  # a resumed run adds a second file
        w.scalars(1000, {"train/loss": 6.25})
    assert len(list(tmp_path.glob("events.out.tfevents.*"))) == 2
    got = tensorboard.read_scalars(tmp_path)
    assert got == {"train/loss": [(0, 9.0), (500, 6.5), (1000, 6.25)], "eval/success_rate": [(0, 0.25)]}


def test_corruption_and_truncation_are_detected(tmp_path):
    with tensorboard.SummaryWriter(tmp_path) as w:
        w.scalars(7, {"x": 1.0})
    path = next(pathlib.Path(tmp_path).glob("events.*"))
    data = bytearray(path.read_bytes())
    data[-6] ^= 0xFF  # flip a byte of the last record's payload
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="bad data checksum"):
        tensorboard.read_scalars(tmp_path)
    path.write_bytes(bytes(data[:-3]))
    with pytest.raises(ValueError, match="truncated"):
        tensorboard.read_scalars(tmp_path)
