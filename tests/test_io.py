"""secd_jax._io: a failed write leaves the old file whole and no temporary behind."""

import pytest

from secd_jax import _io


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "results.json"
    _io.atomic_write_text(target, "old\n")

    def torn(fh):
        fh.write(b"half of the new")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        _io.atomic_write_bytes(target, torn)
    assert target.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]
    _io.atomic_write_text(target, "new\n")
    assert target.read_text() == "new\n"
