"""Safe archive extraction: real zip/tar files, hostile entries, bombs, lying headers.

Every refusal must name the offending entry and leave the target folder empty and its parent clean.
"""

from __future__ import annotations

import io
import os
import stat
import struct
import tarfile
import zipfile

import numpy as np
import pytest

from model.data import open_sequence
from model.data.archive import archive_kind, extract_archive
from model.data.folder import write_folder_sequence
from model.errors import InputError
from tests.data_samples import memory_sequence, tree

PNG_BYTES = b"\x89PNG\r\n\x1a\n" + bytes(range(200))


@pytest.fixture()
def target(tmp_path):
    """``(parent, dest)``: extraction goes into dest; parent must hold nothing else afterwards."""
    parent = tmp_path / "out"
    parent.mkdir()
    return parent, parent / "dest"


def assert_refused(archive, target, match, code=None, **limits):
    parent, dest = target
    with pytest.raises(InputError, match=match) as info:
        extract_archive(archive, dest, **limits)
    assert tree(parent) == {"dest"}, tree(parent)  # nothing beside the target folder
    assert list(dest.iterdir()) == []  # and what was extracted before the error is gone
    assert not (archive.parent.parent / "evil.png").exists()
    if code is not None:
        assert info.value.code == code
    return info.value


def make_zip(path, entries, compression=zipfile.ZIP_DEFLATED):
    """entries: list of (name or ZipInfo, bytes)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(path, "w", compression) as zf:
        for name, data in entries:
            zf.writestr(name, data)
    return path


def make_tar(path, entries, mode="w"):
    """entries: list of (TarInfo, bytes or None)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with tarfile.open(path, mode) as tf:
        for info, data in entries:
            if data is not None:
                info.size = len(data)
            tf.addfile(info, io.BytesIO(data) if data is not None else None)
    return path


def tar_file(name, data=PNG_BYTES):
    return tarfile.TarInfo(name), data


def tar_special(name, kind, linkname=""):
    info = tarfile.TarInfo(name)
    info.type = kind
    info.linkname = linkname
    return info, None


# ------------------------------------------------------------------------------------------- good archives


@pytest.mark.parametrize("suffix, mode", [(".zip", None), (".tar", "w"), (".tar.gz", "w:gz"), (".tgz", "w:gz")])
def test_extracts_and_descends_through_a_wrapper_folder(tmp_path, target, suffix, mode):
    sequence, frames = memory_sequence(n=3)
    src = write_folder_sequence(sequence, tmp_path / "src" / "myseq")
    archive = tmp_path / "in" / f"myseq{suffix}"
    archive.parent.mkdir()
    if mode is None:
        with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED) as zf:
            for p in sorted(src.rglob("*")):
                zf.write(p, p.relative_to(src.parent))
    else:
        with tarfile.open(archive, mode) as tf:
            tf.add(src, arcname="myseq")
    assert archive_kind(archive) == ("zip" if mode is None else "tar")
    root = extract_archive(archive, target[1])
    assert root == target[1].resolve() / "myseq"
    assert tree(root) == tree(src)
    assert (root / "left" / "000001.png").read_bytes() == (src / "left" / "000001.png").read_bytes()


def test_kitti_root_is_not_descended_into(tmp_path, target):
    archive = make_zip(tmp_path / "in" / "k.zip", [("data/sequences/00/image_2/000000.png", PNG_BYTES)])
    assert extract_archive(archive, target[1]) == target[1].resolve() / "data"


def test_macos_resource_forks_are_skipped(tmp_path, target):
    archive = make_zip(tmp_path / "in" / "m.zip", [("seq/left/0.png", PNG_BYTES), ("__MACOSX/seq/._0.png", b"x")])
    root = extract_archive(archive, target[1])
    assert root.name == "seq" and not (target[1] / "__MACOSX").exists()


# ------------------------------------------------------------------------------------------ hostile entries


def test_zip_slip(tmp_path, target):
    archive = make_zip(tmp_path / "in" / "a.zip", [("seq/left/0.png", PNG_BYTES), ("../evil.png", PNG_BYTES)])
    err = assert_refused(archive, target, r"entry '\.\./evil\.png' has a '\.\.' component", "archive_unsafe_entry")
    assert "a.zip" in str(err)


def test_zip_slip_with_backslashes(tmp_path, target):
    archive = make_zip(tmp_path / "in" / "b.zip", [("seq\\..\\..\\evil.png", PNG_BYTES)])
    assert_refused(archive, target, r"'seq\\\\\.\.\\\\\.\.\\\\evil\.png' has a '\.\.' component")


def test_tar_slip_after_good_entries_removes_them(tmp_path, target):
    archive = make_tar(tmp_path / "in" / "a.tar", [tar_file("seq/left/0.png"), tar_file("seq/left/1.png"),
                                                   tar_file("seq/../../evil.png")])
    assert_refused(archive, target, r"entry 'seq/\.\./\.\./evil\.png' has a '\.\.' component")


def test_absolute_paths(tmp_path, target):
    victim = tmp_path / "abs_evil.png"
    archive = make_zip(tmp_path / "in" / "abs.zip", [(zipfile.ZipInfo(str(victim)), PNG_BYTES)])
    assert_refused(archive, target, r"abs_evil\.png' is an absolute path")
    archive = make_tar(tmp_path / "in" / "abs.tar", [tar_file(str(victim))])
    assert_refused(archive, target, r"abs_evil\.png' is an absolute path")
    archive = make_zip(tmp_path / "in" / "drive.zip", [("C:/evil.png", PNG_BYTES)])
    assert_refused(archive, target, r"'C:/evil\.png' is an absolute path")
    assert not victim.exists()


def test_tar_symlink_hardlink_device_fifo(tmp_path, target):
    cases = [
        (tar_special("seq/left", tarfile.SYMTYPE, "/etc"), r"entry 'seq/left' is a symbolic link \(to '/etc'\)"),
        (tar_special("seq/x.png", tarfile.LNKTYPE, "/etc/passwd"), r"entry 'seq/x\.png' is a hard link"),
        (tar_special("seq/dev", tarfile.CHRTYPE), r"entry 'seq/dev' is a device file"),
        (tar_special("seq/pipe", tarfile.FIFOTYPE), r"entry 'seq/pipe' is a FIFO"),
    ]
    for i, (special, match) in enumerate(cases):
        archive = make_tar(tmp_path / "in" / f"s{i}.tar.gz", [tar_file("seq/a.png"), special], mode="w:gz")
        assert_refused(archive, target, match, "archive_unsafe_entry")


def test_zip_symlink_and_fifo(tmp_path, target):
    link = zipfile.ZipInfo("seq/left")
    link.create_system = 3
    link.external_attr = (stat.S_IFLNK | 0o777) << 16
    archive = make_zip(tmp_path / "in" / "l.zip", [("seq/a.png", PNG_BYTES), (link, "/etc")])
    assert_refused(archive, target, r"entry 'seq/left' is a symbolic link")
    fifo = zipfile.ZipInfo("seq/pipe")
    fifo.create_system = 3
    fifo.external_attr = (stat.S_IFIFO | 0o644) << 16
    archive = make_zip(tmp_path / "in" / "f.zip", [(fifo, b"")])
    assert_refused(archive, target, r"entry 'seq/pipe' is a device, FIFO or socket")


def test_duplicates_and_file_folder_clash(tmp_path, target):
    archive = make_tar(tmp_path / "in" / "d.tar", [tar_file("seq/a.png"), tar_file("seq/a.png")])
    assert_refused(archive, target, r"entry 'seq/a\.png' appears twice")
    archive = make_tar(tmp_path / "in" / "c.tar", [tar_file("seq/a"), tar_file("seq/a/b.png")])
    assert_refused(archive, target, r"entry 'seq/a/b\.png' lies below 'seq/a', which is a file")


# ------------------------------------------------------------------------------------------------- bombs


def test_zip_bomb_by_ratio(tmp_path, target):
    archive = make_zip(tmp_path / "in" / "bomb.zip", [("seq/left/0.png", PNG_BYTES),
                                                      ("seq/zeros.bin", bytes(50 * 2**20))])
    assert archive.stat().st_size < 200_000
    assert_refused(archive, target, r"entry 'seq/zeros\.bin' expands \d+:1, over the limit of 100:1",
                   "archive_bomb")


def test_tar_gz_bomb_by_ratio_is_stopped_while_streaming(tmp_path, target):
    archive = make_tar(tmp_path / "in" / "bomb.tar.gz", [tar_file("seq/zeros.bin", bytes(50 * 2**20))], mode="w:gz")
    assert archive.stat().st_size < 200_000
    assert_refused(archive, target, r"entry 'seq/zeros\.bin' expands \d+:1", "archive_bomb")


def test_total_size_cap(tmp_path, target):
    rng = np.random.default_rng(0)
    entries = [(f"seq/{i}.bin", rng.bytes(3000)) for i in range(4)]
    archive = make_zip(tmp_path / "in" / "big.zip", entries)
    assert_refused(archive, target, r"entry 'seq/3\.bin' brings the extracted size to 12000 bytes, over the limit "
                   r"of 10000", "archive_too_large", max_total_bytes=10_000)
    archive = make_tar(tmp_path / "in" / "big.tar.gz", [tar_file(n, d) for n, d in entries], mode="w:gz")
    assert_refused(archive, target, r"entry 'seq/3\.bin'", "archive_too_large", max_total_bytes=10_000)


def test_zip_header_lying_about_size_cannot_exceed_the_cap(tmp_path, target):
    archive = make_zip(tmp_path / "in" / "liar.zip", [("seq/zeros.bin", bytes(5 * 2**20))])
    data = bytearray(archive.read_bytes())
    # Claim 1000 bytes uncompressed in both the local header and the central directory.
    struct.pack_into("<I", data, data.find(b"PK\x03\x04") + 22, 1000)
    struct.pack_into("<I", data, data.find(b"PK\x01\x02") + 24, 1000)
    archive.write_bytes(bytes(data))
    with zipfile.ZipFile(archive) as zf:
        assert zf.infolist()[0].file_size == 1000  # the declared sizes pass every check up front
    assert_refused(archive, target, r"entry 'seq/zeros\.bin' is corrupt", "archive_corrupt",
                   max_total_bytes=2000, max_ratio=1e9)


def test_tar_header_lying_about_size(tmp_path, target):
    archive = make_tar(tmp_path / "in" / "liar.tar", [tar_file("seq/a.bin", bytes(4096)), tar_file("seq/b.png")])
    data = bytearray(archive.read_bytes())

    def set_size(size_field: bytes) -> None:
        header = data[:512]
        header[124:136] = size_field
        header[148:156] = b" " * 8
        header[148:156] = b"%06o\x00 " % sum(header)
        data[:512] = header

    set_size(b"%011o\x00" % 100)  # claims 100 bytes: the rest of the data is misread as headers
    archive.write_bytes(bytes(data))
    assert_refused(archive, target, r"data after the end-of-archive marker, after entry 'seq/a\.bin'",
                   "archive_corrupt")
    set_size(b"%011o\x00" % 0o77777777777)  # claims 8 GiB: refused before a byte is written
    archive.write_bytes(bytes(data))
    assert_refused(archive, target, r"entry 'seq/a\.bin' brings the extracted size to 8589934591 bytes",
                   "archive_too_large", max_total_bytes=2**30)


def test_too_many_entries(tmp_path, target):
    archive = make_zip(tmp_path / "in" / "many.zip", [(f"seq/{i}.png", PNG_BYTES) for i in range(6)])
    assert_refused(archive, target, r"more than 5 entries \(entry 'seq/5\.png' is number 6\)",
                   "archive_too_many_entries", max_entries=5)


# ------------------------------------------------------------------------------------------- broken input


def test_empty_archives(tmp_path, target):
    assert_refused(make_zip(tmp_path / "in" / "e.zip", []), target, r"e\.zip: the archive contains no files",
                   "archive_empty")
    folders_only = [(tarfile.TarInfo("seq"), None)]
    folders_only[0][0].type = tarfile.DIRTYPE
    assert_refused(make_tar(tmp_path / "in" / "e.tar", folders_only), target, "contains no files")


def test_not_an_archive_and_truncated(tmp_path, target):
    junk = tmp_path / "in" / "junk.zip"
    junk.parent.mkdir()
    junk.write_bytes(b"hello, not an archive" * 20)
    assert_refused(junk, target, r"junk\.zip: not a zip or tar archive", "archive_unknown_format")
    rng = np.random.default_rng(1)
    good = make_tar(tmp_path / "in" / "t.tar.gz", [tar_file("seq/a.bin", rng.bytes(200_000)),
                                                   tar_file("seq/b.bin", rng.bytes(200_000))], mode="w:gz")
    good.write_bytes(good.read_bytes()[:250_000])
    assert_refused(good, target, r"t\.tar\.gz: entry 'seq/b\.bin' is corrupt or truncated", "archive_corrupt")


def test_left_right_count_mismatch_inside_an_archive(tmp_path):
    sequence, _ = memory_sequence(n=3)
    src = write_folder_sequence(sequence, tmp_path / "src" / "seq")
    (src / "right" / "000002.png").unlink()
    archive = tmp_path / "seq.tar.gz"
    with tarfile.open(archive, "w:gz") as tf:
        tf.add(src, arcname="seq")
    work = tmp_path / "work"
    with pytest.raises(InputError) as info:
        open_sequence(archive, work_dir=work)
    message = str(info.value)
    assert info.value.code == "image_count_mismatch"
    # Named as inside the archive, not by the extraction folder.
    assert message.startswith("seq.tar.gz: left/right image counts differ: 3 in seq/left, 2 in seq/right"), message
    assert str(work) not in message


def test_dest_must_be_empty(tmp_path, target):
    archive = make_zip(tmp_path / "in" / "ok.zip", [("a.png", PNG_BYTES)])
    target[1].mkdir()
    (target[1] / "old").write_text("x")
    with pytest.raises(ValueError, match="not empty"):
        extract_archive(archive, target[1])
    assert os.listdir(target[1]) == ["old"]


def test_bomb_spread_over_many_small_entries(tmp_path, target):
    archive = make_zip(tmp_path / "in" / "spread.zip", [(f"seq/{i}.bin", bytes(512 * 1024)) for i in range(20)])
    assert_refused(archive, target, r"the archive \(up to entry 'seq/19\.bin'\) expands \d+:1", "archive_bomb")
    archive = make_tar(tmp_path / "in" / "spread.tar.gz", [tar_file(f"seq/{i}.bin", bytes(512 * 1024))
                                                           for i in range(20)], mode="w:gz")
    assert_refused(archive, target, r"the archive \(up to entry 'seq/\d+\.bin'\) expands \d+:1", "archive_bomb")
