"""Tests of service.atomic: temporary beside the target, atomic rename, cleanup on failure."""

import os
import stat

import pytest

from blochmap.service import atomic


def test_the_temporary_is_beside_the_target_and_renamed_onto_it(tmp_path):
    target = tmp_path / "record.json"
    with atomic.replacing(target) as temporary:
        assert temporary.parent == tmp_path and temporary.name.startswith(".record.json.tmp-")
        assert not temporary.name.endswith(".json") and temporary.exists() and not target.exists()
        temporary.write_text("{}")
    assert target.read_text() == "{}" and os.listdir(tmp_path) == ["record.json"]


def test_figures_keep_the_suffix(tmp_path):
    with atomic.replacing(tmp_path / "maps.png", keep_suffix=True) as temporary:
        assert temporary.name.startswith(".maps.png.tmp-") and temporary.suffix == ".png"
        temporary.write_bytes(b"png")
    assert (tmp_path / "maps.png").read_bytes() == b"png"


@pytest.mark.parametrize("failure", [RuntimeError, KeyboardInterrupt])
def test_a_failed_write_removes_the_temporary_and_keeps_the_old_file(tmp_path, failure):
    target = tmp_path / "out.csv"
    target.write_text("old")
    with pytest.raises(failure):
        with atomic.replacing(target) as temporary:
            temporary.write_text("partial")
            raise failure()
    assert os.listdir(tmp_path) == ["out.csv"] and target.read_text() == "old"


def test_write_text_has_the_usual_permissions_and_escapes_surrogates(tmp_path):
    target = tmp_path / "reason.txt"
    atomic.write_text(target, "scan\udcff.h5 failed\n")
    assert target.read_text() == "scan\\udcff.h5 failed\n"
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~umask


def test_a_missing_directory_is_an_os_error(tmp_path):
    with pytest.raises(FileNotFoundError):
        atomic.write_text(tmp_path / "nowhere" / "a.txt", "text")


def test_a_target_with_the_longest_name_gets_a_temporary_that_fits(tmp_path):
    """A 232-byte target name made '.<name>.tmp-<pid>-<hex>' longer than 255 bytes (ENAMETOOLONG)."""
    target = tmp_path / ("M" * 250 + ".h5")
    with atomic.replacing(target) as temporary:
        assert len(os.fsencode(temporary.name)) <= 255
        assert temporary.name.startswith(atomic.temporary_prefix(target.name))
        temporary.write_bytes(b"x")
    assert target.read_bytes() == b"x"
    assert atomic.fitted("short.h5", 32) == "short.h5"
    long = atomic.fitted("é" * 200, 32)
    assert len(os.fsencode(long)) <= 255 - 32 and long == atomic.fitted("é" * 200, 32)
