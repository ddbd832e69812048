"""rundir.atomic: the one atomic write (complete or absent, ordinary file mode, no temp left)."""

from __future__ import annotations

import os
import stat

import pytest

from rundir import TEMP_GLOB, atomic_path, publish_atomic, write_bytes_atomic, write_text_atomic


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.mark.parametrize("durable", [True, False])
def test_write_has_the_mode_of_an_ordinary_open(tmp_path, durable):
    old = os.umask(0o022)
    try:
        plain = tmp_path / "plain.txt"
        plain.write_text("x")
        out = write_text_atomic(tmp_path / "sub" / "a.txt", "héllo\n", durable=durable)
    finally:
        os.umask(old)
    assert out.read_bytes() == "héllo\n".encode()
    assert _mode(out) == _mode(plain) == 0o644  # not mkstemp's 0o600
    assert not list(out.parent.glob(TEMP_GLOB))


def test_failed_write_keeps_the_old_file_and_leaves_no_temp(tmp_path, monkeypatch):
    path = write_bytes_atomic(tmp_path / "a.bin", b"old")

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        write_bytes_atomic(path, b"new")
    monkeypatch.undo()
    assert path.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin"]


def test_atomic_path_suffix_and_temp_name(tmp_path):
    with atomic_path(tmp_path / "map.ply", suffix=".ply") as tmp:
        assert tmp.parent == tmp_path and tmp.name.endswith(".ply")
        assert tmp.name.startswith(".map.ply.tmp-") and tmp in tmp_path.glob(TEMP_GLOB)
        tmp.write_bytes(b"ply")
    assert (tmp_path / "map.ply").read_bytes() == b"ply" and not tmp.exists()
    with pytest.raises(RuntimeError), atomic_path(tmp_path / "x.npz", suffix=".npz") as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.ply"]


def test_publish_links_or_copies(tmp_path, monkeypatch):
    src = write_bytes_atomic(tmp_path / "step_1.bin", b"weights")
    dst = publish_atomic(src, tmp_path / "last.bin")
    assert dst.read_bytes() == b"weights" and os.path.samefile(src, dst)

    def no_links(a, b):
        raise OSError("no hard links here")

    monkeypatch.setattr(os, "link", no_links)
    src2 = write_bytes_atomic(tmp_path / "step_2.bin", b"weights 2")
    publish_atomic(src2, dst)
    assert dst.read_bytes() == b"weights 2" and not os.path.samefile(src2, dst)
    assert not list(tmp_path.glob(TEMP_GLOB))
