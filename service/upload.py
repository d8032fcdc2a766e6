"""Unpacking uploaded archives off the event loop, in a bounded subprocess.

The service writes the upload to a staging directory under the data directory and runs
this file as a separate Python process (`python -I upload.py SRC DEST LIMITS`). The child
reads the tar(.gz) or zip member by member and writes only plain files and directories,
counting every byte: it refuses absolute paths, `..`, links, devices and FIFOs, and stops
at the first limit passed (total expanded size, file count, per-file size). The parent
kills it after the wall-time limit. Any refusal removes the staging directory; stale ones
are removed at start-up. The child imports only the standard library.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import json
import os
import shutil
import stat
import sys
import tarfile
import time
import zipfile
import zlib
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from enum import StrEnum
from pathlib import Path, PurePosixPath
from typing import IO, Any

STAGING = "staging"
CHUNK = 1 << 20
#: The unpacking child's address-space limit, bytes.
ADDRESS_SPACE = 1 << 30


class Refusal(StrEnum):
    """Why an upload was refused; `REST_STATUS` gives the answer for each."""

    too_large = "too_large"
    """the unpacked files exceed the total size limit"""
    file_too_large = "file_too_large"
    """one unpacked file exceeds the per-file limit"""
    too_many_files = "too_many_files"
    """more members than the file-count limit"""
    unsafe_path = "unsafe_path"
    """an absolute path, `..`, or an empty or duplicated name"""
    link = "link"
    """a symbolic or hard link"""
    special_file = "special_file"
    """a device, FIFO or other non-regular file"""
    encrypted = "encrypted"
    """an encrypted zip member"""
    corrupt = "corrupt"
    """a truncated or damaged tar, gzip or zip stream"""
    not_archive = "not_archive"
    """neither tar(.gz) nor zip"""
    no_manifest = "no_manifest"
    """no manifest.json anywhere in the upload"""
    timeout = "timeout"
    """unpacking took longer than the wall-time limit"""
    busy = "busy"
    """another upload is being unpacked"""


REST_STATUS: dict[Refusal, int] = {
    Refusal.too_large: 413,
    Refusal.file_too_large: 413,
    Refusal.too_many_files: 413,
    Refusal.timeout: 422,
    Refusal.busy: 409,
}
"""REST status of each refusal; every other one is 400 (the upload is not an acceptable archive)."""


class UploadError(Exception):
    def __init__(self, kind: Refusal, message: str) -> None:
        super().__init__(message)
        self.kind = kind

    @property
    def status(self) -> int:
        return REST_STATUS.get(self.kind, 400)


@dataclass(frozen=True)
class Limits:
    max_total_bytes: int
    max_file_bytes: int
    max_files: int
    timeout_s: float


# --- the child: runs in its own process ---------------------------------------------------


class _Writer:
    """Writes members under `dest`, counting files and bytes against the limits."""

    def __init__(self, dest: Path, limits: Limits) -> None:
        self.dest = dest
        self.limits = limits
        self.files = 0
        self.total = 0

    def path(self, name: str) -> Path:
        """The member's place under dest; refuses names that could land anywhere else."""
        if not name or "\x00" in name:
            raise UploadError(Refusal.unsafe_path, f"archive member {name!r} has an empty or invalid name")
        p = PurePosixPath(name.replace("\\", "/"))
        if p.is_absolute() or (p.parts and p.parts[0].endswith(":")) or ".." in p.parts:
            raise UploadError(Refusal.unsafe_path, f"archive member {name!r} escapes the archive directory")
        parts = [q for q in p.parts if q not in ("", ".")]
        if not parts:
            raise UploadError(Refusal.unsafe_path, f"archive member {name!r} has an empty name")
        return self.dest.joinpath(*parts)

    def count(self, name: str) -> None:
        self.files += 1
        if self.files > self.limits.max_files:
            raise UploadError(Refusal.too_many_files, f"more than {self.limits.max_files} members (at {name!r})")

    def announce(self, name: str, size: int) -> None:
        """Refuse on the size a header declares, before reading any of the data."""
        if size > self.limits.max_file_bytes:
            raise UploadError(
                Refusal.file_too_large,
                f"archive member {name!r} unpacks to {size} bytes, more than {self.limits.max_file_bytes}",
            )
        if self.total + size > self.limits.max_total_bytes:
            raise UploadError(Refusal.too_large, f"the upload unpacks to more than {self.limits.max_total_bytes} bytes")

    def mkdir(self, name: str) -> None:
        try:
            self.path(name).mkdir(parents=True, exist_ok=True)
        except (FileExistsError, NotADirectoryError):
            raise UploadError(Refusal.unsafe_path, f"archive member {name!r} clashes with a file") from None

    def write(self, name: str, src: IO[bytes]) -> None:
        path = self.path(name)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
        except (FileExistsError, NotADirectoryError, IsADirectoryError):
            raise UploadError(Refusal.unsafe_path, f"archive member {name!r} appears twice or clashes") from None
        written = 0
        with os.fdopen(fd, "wb") as out:
            # Count what actually comes out of the decompressor, not what the header said.
            while chunk := src.read(CHUNK):
                written += len(chunk)
                self.total += len(chunk)
                if written > self.limits.max_file_bytes:
                    raise UploadError(
                        Refusal.file_too_large,
                        f"archive member {name!r} unpacks to more than {self.limits.max_file_bytes} bytes",
                    )
                if self.total > self.limits.max_total_bytes:
                    raise UploadError(
                        Refusal.too_large, f"the upload unpacks to more than {self.limits.max_total_bytes} bytes"
                    )
                out.write(chunk)


def _extract_tar(src: Path, w: _Writer) -> None:
    try:
        # Stream mode: members in order, no seeking; tarfile's member list stops growing at the file limit.
        with tarfile.open(src, mode="r|*") as tf:
            for m in tf:
                w.count(m.name)
                if m.issym() or m.islnk():
                    raise UploadError(Refusal.link, f"archive member {m.name!r} is a link")
                if not (m.isfile() or m.isdir()):
                    raise UploadError(Refusal.special_file, f"archive member {m.name!r} is not a plain file")
                w.path(m.name)
                if m.isdir():
                    w.mkdir(m.name)
                    continue
                w.announce(m.name, m.size)
                data = tf.extractfile(m)
                assert data is not None  # a regular file always has data
                w.write(m.name, data)
    except (tarfile.TarError, EOFError, zlib.error) as exc:
        raise UploadError(Refusal.corrupt, f"a damaged or truncated .tar(.gz): {exc or type(exc).__name__}") from None


def _extract_zip(src: Path, w: _Writer) -> None:
    try:
        with zipfile.ZipFile(src) as zf:
            infos = zf.infolist()
            if len(infos) > w.limits.max_files:
                raise UploadError(Refusal.too_many_files, f"{len(infos)} members, more than {w.limits.max_files}")
            declared = 0
            for info in infos:
                mode = info.external_attr >> 16
                if stat.S_ISLNK(mode):
                    raise UploadError(Refusal.link, f"archive member {info.filename!r} is a link")
                # Unix type bits, when the zip carries them (writers often set permissions only).
                if stat.S_IFMT(mode) and not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
                    raise UploadError(Refusal.special_file, f"archive member {info.filename!r} is not a plain file")
                if info.flag_bits & 0x1:
                    raise UploadError(Refusal.encrypted, f"archive member {info.filename!r} is encrypted")
                w.path(info.filename)
                w.announce(info.filename, info.file_size)
                declared += info.file_size
                if declared > w.limits.max_total_bytes:  # refuse an obvious bomb before unpacking any of it
                    raise UploadError(
                        Refusal.too_large, f"the upload unpacks to more than {w.limits.max_total_bytes} bytes"
                    )
            for info in infos:
                w.count(info.filename)
                if info.is_dir():
                    w.mkdir(info.filename)
                    continue
                with zf.open(info) as data:
                    w.write(info.filename, data)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, zlib.error, NotImplementedError) as exc:
        raise UploadError(Refusal.corrupt, f"a damaged or unsupported .zip: {exc}") from None


def extract(src: Path, dest: Path, limits: Limits) -> Path:
    """Unpack `src` into the empty directory `dest`; returns the directory holding manifest.json."""
    w = _Writer(dest, limits)
    with src.open("rb") as f:
        head = f.read(262)
    if zipfile.is_zipfile(src):
        _extract_zip(src, w)
    elif head[:2] == b"\x1f\x8b" or head[:3] == b"BZh" or head[:6] == b"\xfd7zXZ\x00" or head[257:262] == b"ustar":
        _extract_tar(src, w)
    else:
        raise UploadError(Refusal.not_archive, "not a .tar, .tar.gz or .zip archive")
    manifests = sorted(dest.rglob("manifest.json"), key=lambda p: len(p.parts))
    if not manifests:
        raise UploadError(Refusal.no_manifest, "the upload contains no manifest.json")
    return manifests[0].parent


def _child(argv: list[str]) -> int:
    import resource
    import signal

    src, dest, raw = Path(argv[0]), Path(argv[1]), json.loads(argv[2])
    limits = Limits(**raw)
    os.nice(10)  # the control loop's thread comes first on a small box
    # Backstops should this code miss a case: the kernel refuses a larger file and more CPU.
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limits.max_file_bytes + CHUNK, limits.max_file_bytes + CHUNK))
    cpu = int(limits.timeout_s) + 2
    resource.setrlimit(resource.RLIMIT_CPU, (cpu, cpu))
    # A zip's central directory is parsed whole: bound the memory a million tiny entries could take.
    resource.setrlimit(resource.RLIMIT_AS, (ADDRESS_SPACE, ADDRESS_SPACE))
    try:
        root = extract(src, dest, limits)
        result: dict[str, Any] = {"ok": True, "root": str(root.relative_to(dest))}
    except UploadError as exc:
        result = {"ok": False, "kind": exc.kind.value, "message": str(exc)}
    except OSError as exc:
        # EFBIG from the rlimit or a full disk: too large; anything else is a name the disk refuses.
        full = exc.errno in (errno.EFBIG, errno.ENOSPC, errno.EDQUOT)
        kind = Refusal.too_large if full else Refusal.unsafe_path
        result = {"ok": False, "kind": kind.value, "message": f"could not write the upload: {exc}"}
    except MemoryError:
        result = {"ok": False, "kind": Refusal.too_large.value, "message": "the archive's index is too large"}
    sys.stdout.write(json.dumps(result))
    return 0


# --- the parent: the service's side --------------------------------------------------------

_SCRIPT = Path(__file__).resolve()


def staging_root(data_dir: Path) -> Path:
    return data_dir / STAGING


def clean_staging(data_dir: Path) -> int:
    """Remove what failed or interrupted uploads left in the staging directory; returns how many."""
    root = staging_root(data_dir)
    if not root.exists():
        return 0
    stale = list(root.iterdir())
    for p in stale:
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
    return len(stale)


def new_staging(data_dir: Path) -> Path:
    d = staging_root(data_dir) / f"upload-{time.strftime('%Y%m%dT%H%M%S')}-{time.time_ns() % 10**9}"
    d.mkdir(parents=True, exist_ok=False)
    return d


def iter_chunks(f: IO[bytes], limit: int) -> Iterator[bytes]:
    read = 0
    while chunk := f.read(CHUNK):
        read += len(chunk)
        if read > limit:
            raise UploadError(Refusal.too_large, f"the upload is larger than {limit} bytes")
        yield chunk


async def unpack(src: Path, dest: Path, limits: Limits) -> Path:
    """Unpack `src` into the new directory `dest` in a subprocess; returns the archive's root.

    On refusal `dest` may hold partial output: the caller removes its staging directory.
    """
    dest.mkdir(parents=False, exist_ok=False)
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-I",  # isolated: no PYTHON* variables, no user site, nothing from the working directory
        str(_SCRIPT),
        str(src),
        str(dest),
        json.dumps(asdict(limits)),
        stdin=asyncio.subprocess.DEVNULL,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    try:
        out, err = await asyncio.wait_for(proc.communicate(), limits.timeout_s)
    except TimeoutError:
        raise UploadError(Refusal.timeout, f"unpacking took longer than {limits.timeout_s:g} s") from None
    finally:
        if proc.returncode is None:  # timed out, or the request was cancelled: no orphan left writing
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            await proc.wait()
    try:
        result = json.loads(out)
    except ValueError:
        # Killed by a limit (CPU) or crashed: the archive is what made it so.
        tail = err.decode(errors="replace")[-300:]
        raise UploadError(
            Refusal.corrupt, f"the archive could not be unpacked (exit {proc.returncode}): {tail}"
        ) from None
    if not result["ok"]:
        raise UploadError(Refusal(result["kind"]), result["message"])
    return dest / result["root"]


if __name__ == "__main__":
    sys.exit(_child(sys.argv[1:]))
