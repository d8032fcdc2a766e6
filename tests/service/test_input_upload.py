"""Hostile archive uploads against the real service: each refused with a 4xx within 5 s, leaving nothing.

Bombs, a 200 000-file tar, a truncated gzip, path traversal, links and a FIFO, as tar(.gz)
and zip. After each: the active archive is unchanged, the staging and archive directories
hold what they held before, the refusal is audited, and the control loop was never held up
for more than STALL_S (tests/service/conftest.py says why that bound and not zero misses).
The limits are lowered for the module's service (24 MiB expanded, 16 MiB a file), so the bombs
stay small to build; the file count keeps its default of 1000.
"""

from __future__ import annotations

import asyncio
import io
import stat
import tarfile
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from service.upload import Limits, Refusal, UploadError, extract, unpack
from tests.service.conftest import STALL_S, Service, start_service

MiB = 1 << 20
LIMITS_ENV = {
    "APO_UPLOAD_MAX_EXPANDED_MB": "24",
    "APO_UPLOAD_MAX_FILE_MB": "16",
    "APO_MAX_UPLOAD_MB": "16",
}


class Zeros(io.RawIOBase):
    """n zero bytes, read in pieces: a bomb's payload without holding it in memory."""

    def __init__(self, n: int) -> None:
        self.left = n

    def readable(self) -> bool:
        return True

    def readinto(self, b: bytearray) -> int:  # type: ignore[override]
        k = min(len(b), self.left)
        b[:k] = bytes(k)
        self.left -= k
        return k


def tar_gz(
    *members: tuple[tarfile.TarInfo, io.RawIOBase | io.BufferedIOBase | None], fmt: int = tarfile.PAX_FORMAT
) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz", format=fmt, compresslevel=1) as tf:
        for info, data in members:
            tf.addfile(info, data)
    return buf.getvalue()


def info(name: str, size: int = 0, kind: bytes = tarfile.REGTYPE, link: str = "") -> tarfile.TarInfo:
    ti = tarfile.TarInfo(name)
    ti.size, ti.type, ti.linkname = size, kind, link
    return ti


def manifest() -> tuple[tarfile.TarInfo, io.BytesIO]:
    return info("archive/manifest.json", 2), io.BytesIO(b"{}")


def zip_bytes(*members: tuple[zipfile.ZipInfo | str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members:
            zf.writestr(name, data)
    return buf.getvalue()


def zip_link() -> bytes:
    zi = zipfile.ZipInfo("archive/model.onnx")
    zi.create_system = 3  # unix: the mode bits below are meaningful
    zi.external_attr = (stat.S_IFLNK | 0o777) << 16
    return zip_bytes(("archive/manifest.json", b"{}"), (zi, b"/etc/passwd"))


def many_files(n: int) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz", compresslevel=1) as tf:
        ti = tarfile.TarInfo("x")
        for i in range(n):
            ti.name = f"archive/f{i}"
            tf.addfile(ti)
    return buf.getvalue()


def sparse_4gib() -> bytes:
    # A PAX sparse member: 4 GiB of holes in a few hundred bytes (how `tar --sparse` packs zeros).
    ti = info("archive/policy.onnx")
    ti.pax_headers = {"GNU.sparse.size": str(4 << 30), "GNU.sparse.map": "0,0"}
    return tar_gz(manifest(), (ti, io.BytesIO(b"")))


def valid_tar_gz(directory: Path) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        tf.add(directory, arcname="archive")
    return buf.getvalue()


@pytest.fixture(scope="module")
def hostile(tmp_path_factory: pytest.TempPathFactory, archives: dict[str, Path]) -> dict[str, tuple[bytes, str, int]]:
    """name -> (upload, the refusal kind expected, the status expected)."""
    valid = valid_tar_gz(archives["b"])
    fifo = info("archive/pipe", kind=tarfile.FIFOTYPE)
    return {
        # Three 12 MiB members of zeros: 36 MiB unpacked from ~40 KB, past the 24 MiB total.
        "tar_bomb": (
            tar_gz(manifest(), *[(info(f"archive/z{i}", 12 * MiB), Zeros(12 * MiB)) for i in range(3)]),
            "too_large",
            413,
        ),
        "tar_sparse_4gib": (sparse_4gib(), "file_too_large", 413),
        "zip_bomb": (
            zip_bytes(("archive/manifest.json", b"{}"), *[(f"archive/z{i}", bytes(12 * MiB)) for i in range(3)]),
            "too_large",
            413,
        ),
        "tar_200000_files": (many_files(200_000), "too_many_files", 413),
        "truncated_gzip": (valid[: len(valid) // 2], "corrupt", 400),
        "tar_traversal": (
            tar_gz(manifest(), (info("archive/../../evil.txt", 4), io.BytesIO(b"evil"))),
            "unsafe_path",
            400,
        ),
        "tar_absolute": (tar_gz(manifest(), (info("/tmp/apo-evil.txt", 4), io.BytesIO(b"evil"))), "unsafe_path", 400),
        "zip_traversal": (zip_bytes(("archive/manifest.json", b"{}"), ("../evil.txt", b"evil")), "unsafe_path", 400),
        "tar_symlink": (
            tar_gz(manifest(), (info("archive/model.onnx", kind=tarfile.SYMTYPE, link="/etc/passwd"), None)),
            "link",
            400,
        ),
        "tar_hardlink": (
            tar_gz(manifest(), (info("archive/model.onnx", kind=tarfile.LNKTYPE, link="archive/manifest.json"), None)),
            "link",
            400,
        ),
        "zip_symlink": (zip_link(), "link", 400),
        "tar_fifo": (tar_gz(manifest(), (fifo, None)), "special_file", 400),
        "tar_device": (tar_gz(manifest(), (info("archive/sda", kind=tarfile.BLKTYPE), None)), "special_file", 400),
        "not_an_archive": (b"MZ this is not an archive at all" * 10, "not_archive", 400),
    }


@pytest.fixture(scope="module")
def svc(tmp_path_factory: pytest.TempPathFactory, archives: dict[str, Path]) -> Iterator[Service]:
    s = start_service(tmp_path_factory.mktemp("upl"), archives["a"], extra_env=LIMITS_ENV)
    yield s
    s.stop()


def listing(d: Path) -> set[str]:
    return {str(p.relative_to(d)) for p in d.rglob("*")} if d.exists() else set()


@pytest.mark.parametrize(
    "name",
    [
        "tar_bomb",
        "tar_sparse_4gib",
        "zip_bomb",
        "tar_200000_files",
        "truncated_gzip",
        "tar_traversal",
        "tar_absolute",
        "zip_traversal",
        "tar_symlink",
        "tar_hardlink",
        "zip_symlink",
        "tar_fifo",
        "tar_device",
        "not_an_archive",
    ],
)
def test_hostile_upload_is_refused_quickly_and_leaves_nothing(
    svc: Service, hostile: dict[str, tuple[bytes, str, int]], name: str
) -> None:
    data, kind, status = hostile[name]
    archives_dir, staging = svc.data_dir / "archives", svc.data_dir / "staging"
    before_files = listing(archives_dir)
    with svc.client("admin") as c:
        before = c.get("/api/v1/archive").json()
        missed = c.get("/api/v1/status").json()["loop"]["missed"]
        stalls = svc.stalled_ticks()
        t0 = time.monotonic()
        r = c.post("/api/v1/archive", files={"archive": (f"{name}.bin", data, "application/octet-stream")})
        elapsed = time.monotonic() - t0
        assert r.status_code == status, r.text
        assert elapsed < 5.0, f"{name} took {elapsed:.1f} s"
        detail = r.json()["detail"][0]
        assert detail["loc"] == ["body", "archive"] and detail["type"] == kind, detail
        assert c.get("/api/v1/archive").json() == before
        svc.wait_ticks(5)  # a hold-up by the upload has ended in a tick's start by now
        missed = c.get("/api/v1/status").json()["loop"]["missed"] - missed
        assert svc.stalled_ticks() == stalls, f"{name}: the loop was held up over {STALL_S} s ({missed} missed)"
        rec = c.get("/api/v1/audit", params={"action": "upload_refused", "limit": 1}).json()["records"][0]
    assert rec["new"] == f"{name}.bin" and rec["detail"].startswith(f"{kind}:"), rec
    assert rec["actor"] == "admin-key" and rec["role"] == "admin"
    assert listing(staging) == set()
    assert listing(archives_dir) == before_files
    assert not Path("/tmp/apo-evil.txt").exists()
    assert not (svc.data_dir / "evil.txt").exists() and not (svc.data_dir.parent / "evil.txt").exists()


def test_upload_larger_than_the_limit_is_refused_unread_and_audited(svc: Service) -> None:
    with svc.client("admin") as c:
        r = c.post("/api/v1/archive", files={"archive": ("big.tar.gz", bytes(17 * MiB), "application/gzip")})
        assert r.status_code == 413, r.text
        assert "APO_MAX_UPLOAD_MB = 16 MiB" in r.json()["detail"]
        rec = c.get("/api/v1/audit", params={"action": "upload_refused", "limit": 1}).json()["records"][0]
    assert rec["detail"].startswith("too_large:")
    assert listing(svc.data_dir / "staging") == set()


def test_upload_streamed_past_the_limit_without_length_is_cut_off(svc: Service) -> None:
    def body() -> Iterator[bytes]:
        yield b'--b\r\nContent-Disposition: form-data; name="archive"; filename="s.tar.gz"\r\n\r\n'
        for _ in range(17):  # 17 MiB in chunked encoding, no Content-Length to refuse up front
            yield bytes(MiB)
        yield b"\r\n--b--\r\n"

    with svc.client("admin") as c:
        r = c.post("/api/v1/archive", content=body(), headers={"content-type": "multipart/form-data; boundary=b"})
        assert r.status_code == 413, r.text
        assert "APO_MAX_UPLOAD_MB = 16 MiB" in r.json()["detail"]
        rec = c.get("/api/v1/audit", params={"action": "upload_refused", "limit": 1}).json()["records"][0]
    assert rec["detail"].startswith("too_large:")
    assert listing(svc.data_dir / "staging") == set()


def test_a_good_archive_still_uploads_and_lands_outside_staging(svc: Service, archives: dict[str, Path]) -> None:
    with svc.client("admin") as c:
        r = c.post("/api/v1/archive", files={"archive": ("b.tar.gz", valid_tar_gz(archives["b"]), "application/gzip")})
        assert r.status_code == 200, r.text
        info = c.get("/api/v1/archive").json()
        assert info["entries"] == 8
        path = Path(info["path"])
        assert path.is_relative_to(svc.data_dir / "archives") and (path / "manifest.json").exists()
        assert c.post("/api/v1/archive/rollback").status_code == 200
    assert listing(svc.data_dir / "staging") == set()


def test_stale_staging_is_removed_at_start(tmp_path: Path, archives: dict[str, Path]) -> None:
    stale = tmp_path / "data" / "staging" / "upload-interrupted"
    (stale / "tree").mkdir(parents=True)
    (stale / "upload.bin").write_bytes(b"half an upload")
    s = start_service(tmp_path, archives["a"])
    try:
        assert listing(tmp_path / "data" / "staging") == set()
    finally:
        s.stop()


# --- the unpacker on its own (a real subprocess, no service) ---------------------------------------

SMALL = Limits(max_total_bytes=4 * MiB, max_file_bytes=2 * MiB, max_files=10, timeout_s=10.0)


def test_unpack_kills_the_child_at_the_wall_time_limit(tmp_path: Path) -> None:
    src = tmp_path / "u.tar.gz"
    src.write_bytes(tar_gz(manifest()))
    t0 = time.monotonic()
    with pytest.raises(UploadError) as err:
        asyncio.run(unpack(src, tmp_path / "tree", Limits(4 * MiB, 2 * MiB, 10, timeout_s=0.001)))
    assert err.value.kind is Refusal.timeout and err.value.status == 422
    assert time.monotonic() - t0 < 5.0


def test_unpack_counts_the_bytes_that_come_out_not_the_header(tmp_path: Path) -> None:
    # A zip whose headers claim 1 KiB but whose member inflates to 3 MiB: refused on the stream.
    raw = bytearray(zip_bytes(("archive/manifest.json", b"{}"), ("archive/z", bytes(3 * MiB))))
    claimed = (3 * MiB).to_bytes(4, "little")
    assert raw.count(claimed) == 2  # the local header and the central directory
    raw = raw.replace(claimed, (1024).to_bytes(4, "little"))
    src = tmp_path / "liar.zip"
    src.write_bytes(bytes(raw))
    dest = tmp_path / "tree"
    dest.mkdir()
    with pytest.raises(UploadError) as err:
        extract(src, dest, SMALL)
    assert err.value.kind in (Refusal.file_too_large, Refusal.corrupt)  # never more than the limit on disk
    assert sum(p.stat().st_size for p in dest.rglob("*") if p.is_file()) <= SMALL.max_file_bytes


def test_unpack_accepts_an_archive_and_finds_its_root(tmp_path: Path, archives: dict[str, Path]) -> None:
    src = tmp_path / "b.tar.gz"
    src.write_bytes(valid_tar_gz(archives["b"]))
    big = Limits(64 * MiB, 32 * MiB, 100, 20.0)
    root = asyncio.run(unpack(src, tmp_path / "tree", big))
    assert root == tmp_path / "tree" / "archive" and (root / "manifest.json").exists()
