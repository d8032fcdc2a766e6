"""Build and run the service image with whatever container tooling this machine has.

* docker, when an engine answers `docker info`, a one-line build (FROM scratch) works
  with the builder it will use, and it has a base image to build on: the Dockerfile's
  default (python:3.11-slim) present or pullable, or else a Debian bookworm minbase
  made with debootstrap (bookworm ships Python 3.11) and loaded with `docker import`,
  as docs/deploy.md does offline. The Dockerfile needs no BuildKit: with buildx the
  build uses BuildKit, without it (Docker 20.10, or a 28.x client without the plugin)
  the classic builder (DOCKER_BUILDKIT=0). `docker build` and `docker run` use
  `--network host`, so a daemon without a bridge or NAT builds and serves too.
* otherwise, or when the docker build fails all the same, buildah with chroot
  isolation (no daemon, cgroups or user namespaces needed), overlay storage where the
  kernel mounts it for us, else vfs, on the same debootstrapped base, imported with
  `buildah from scratch` + `buildah add`. Containers run with `buildah from` +
  `buildah run --network host`.

The host's CA bundle (it trusts a TLS-inspecting proxy, if there is one) goes into
deploy/ca/ for the build, where the Dockerfile picks it up, and is removed afterwards.

Environment: APO_CONTAINER_BASE_IMAGE (use this base instead), APO_CONTAINER_CACHE
(debootstrap tarball and buildah's stores with their layer cache; default
~/.cache/apo-morl-container), APO_CONTAINER_STORE_MAX_GB (emptied beyond, 15),
APO_CONTAINER_STORAGE_DRIVER (overlay or vfs),
APO_DEBIAN_MIRROR. Used by test_container.py; `python -m tests.deploy.engine` builds by hand.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import shutil
import subprocess
import tempfile
import time
import uuid
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

REPO = Path(__file__).resolve().parents[2]
CACHE = Path(os.environ.get("APO_CONTAINER_CACHE") or Path.home() / ".cache" / "apo-morl-container")
IMAGE = os.environ.get("APO_CONTAINER_IMAGE", "localhost/apo-morl:test")
#: Bump when the debootstrap recipe below changes, so caches are rebuilt.
BASE_REV = 1
LOCAL_BASE = f"localhost/apo-morl-base:bookworm-r{BASE_REV}"
#: The Dockerfile's default BASE_IMAGE.
DEFAULT_BASE = "python:3.11-slim"
CA_DIR = REPO / "deploy" / "ca"
DEBIAN_MIRROR = os.environ.get("APO_DEBIAN_MIRROR", "http://deb.debian.org/debian")
BASE_PACKAGES = ("python3", "python3-venv", "ca-certificates")
# Debian's slim images keep no docs, man pages or translations; neither does ours (also in later layers).
DPKG_EXCLUDES = """\
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/man/*
path-exclude /usr/share/info/*
path-exclude /usr/share/locale/*
path-include /usr/share/locale/locale.alias
path-exclude /usr/share/lintian/*
"""


class EngineError(RuntimeError):
    """A build or container command failed; the message carries the end of its output."""


def _tail(text: str, n: int = 60) -> str:
    return "\n".join(text.splitlines()[-n:])


def host_ca_bundle() -> Path | None:
    """The host's CA bundle (it trusts the TLS-inspecting proxy, if there is one), for the build secret."""
    for candidate in (os.environ.get("SSL_CERT_FILE"), "/etc/ssl/certs/ca-certificates.crt"):
        if candidate and Path(candidate).is_file():
            return Path(candidate)
    return None


def _storage_opts(driver: str) -> list[str]:
    """buildah's global storage flags: a store per driver under CACHE, its run state on a tmpfs if we can."""
    run = Path("/run") if os.geteuid() == 0 and os.access("/run", os.W_OK) else Path(tempfile.gettempdir())
    key = hashlib.sha256(str(CACHE).encode()).hexdigest()[:8]
    runroot = run / f"apo-morl-container-{os.geteuid()}-{key}-{driver}"
    return ["--root", str(CACHE / f"storage-{driver}"), "--runroot", str(runroot), "--storage-driver", driver]


def _pick_storage_driver() -> str:
    """overlay when the kernel mounts it for us (2-3x faster builds: vfs copies the whole tree per step), else vfs."""
    if os.environ.get("APO_CONTAINER_STORAGE_DRIVER"):
        return os.environ["APO_CONTAINER_STORAGE_DRIVER"]
    if os.geteuid() != 0 or "overlay" not in Path("/proc/filesystems").read_text():
        return "vfs"
    probe = ["buildah", *_storage_opts("overlay")]
    try:
        ctr = subprocess.run([*probe, "from", "scratch"], capture_output=True, text=True, timeout=60, check=True)
        name = ctr.stdout.strip()
        ok = subprocess.run([*probe, "mount", name], capture_output=True, timeout=60, check=False).returncode == 0
        subprocess.run([*probe, "rm", name], capture_output=True, timeout=60, check=False)
    except (subprocess.SubprocessError, OSError):
        return "vfs"
    return "overlay" if ok else "vfs"


@dataclass(frozen=True)
class Engine:
    """`docker` (an engine answers) or `buildah` (daemonless)."""

    kind: str
    storage_driver: str = "vfs"
    #: docker only: whether `docker build` may use BuildKit (the buildx plugin is there).
    buildkit: bool = False

    def cmd(self, *args: str | os.PathLike[str]) -> list[str]:
        if self.kind == "docker":
            return ["docker", *map(str, args)]
        return ["buildah", *_storage_opts(self.storage_driver), *map(str, args)]

    def run(
        self, *args: str | os.PathLike[str], timeout: float = 120, check: bool = True
    ) -> subprocess.CompletedProcess[str]:
        proc = subprocess.run(
            self.cmd(*args), capture_output=True, text=True, timeout=timeout, check=False, env=_env(self)
        )
        if check and proc.returncode != 0:
            raise EngineError(f"{' '.join(self.cmd(*args))} -> {proc.returncode}\n{_tail(proc.stdout + proc.stderr)}")
        return proc

    def describe(self) -> str:
        if self.kind == "docker":
            builder = "BuildKit (buildx)" if self.buildkit else "classic builder (DOCKER_BUILDKIT=0)"
            return f"docker (engine, {builder}), docker run --network host"
        return f"buildah ({self.storage_driver} storage, chroot isolation), buildah run --network host"


def _env(engine: Engine) -> dict[str, str]:
    env = dict(os.environ)
    if engine.kind == "docker":
        # Current clients build with buildx and fail without the plugin unless told to use the
        # classic builder; Docker 20.10 uses the classic one by default. The Dockerfile suits both.
        env["DOCKER_BUILDKIT"] = "1" if engine.buildkit else "0"
    return env


def _ok(cmd: Sequence[str], timeout: float) -> bool:
    try:
        return subprocess.run(list(cmd), capture_output=True, timeout=timeout, check=False).returncode == 0
    except (subprocess.TimeoutExpired, OSError):
        return False


def _can_debootstrap() -> bool:
    return _base_tarball_path().is_file() or (shutil.which("debootstrap") is not None and os.geteuid() == 0)


def _docker_base_available(docker: Engine) -> bool:
    """A base to build on: the override or the default present or pullable, or a debootstrap to import."""
    wanted = os.environ.get("APO_CONTAINER_BASE_IMAGE") or DEFAULT_BASE
    if image_exists(docker, wanted) or _ok(["docker", "pull", "--quiet", wanted], timeout=90):
        return True
    return not os.environ.get("APO_CONTAINER_BASE_IMAGE") and _can_debootstrap()


def _docker_can_build(docker: Engine) -> bool:
    """A one-line build (FROM scratch, no base, no network) with the builder `docker` will use.

    Catches what `docker info` does not: a current client whose daemon defaults to BuildKit
    without the buildx plugin ("BuildKit is enabled but the buildx component is missing"),
    or a daemon that answers but whose builder is broken."""
    with tempfile.TemporaryDirectory(prefix="apo-morl-probe-") as ctx:
        (Path(ctx) / "Dockerfile").write_text("FROM scratch\nLABEL org.apo-morl.probe=1\n")
        tag = f"localhost/apo-morl-probe:{uuid.uuid4().hex[:8]}"
        try:
            proc = subprocess.run(
                ["docker", "build", "--quiet", "-t", tag, ctx],
                capture_output=True,
                timeout=120,
                check=False,
                env=_env(docker),
            )
        except (subprocess.TimeoutExpired, OSError):
            return False
        _ok(["docker", "image", "rm", "--force", tag], timeout=60)
        return proc.returncode == 0


def candidates() -> list[Engine]:
    """The engines that should build here, best first: docker where its engine answers, a trivial
    build works and a base image can be had; then buildah where it is installed."""
    found = []
    if shutil.which("docker") and _ok(["docker", "info"], timeout=20):
        docker = Engine("docker", buildkit=_ok(["docker", "buildx", "version"], timeout=20))
        if _docker_can_build(docker) and _docker_base_available(docker):
            found.append(docker)
    if shutil.which("buildah"):
        found.append(Engine("buildah", _pick_storage_driver()))
    return found


def find_engine() -> Engine | None:
    """The first of candidates(), or None."""
    found = candidates()
    return found[0] if found else None


def image_exists(engine: Engine, ref: str) -> bool:
    args = ("image", "inspect", ref) if engine.kind == "docker" else ("inspect", "--type", "image", ref)
    return engine.run(*args, check=False).returncode == 0


def trim_store(engine: Engine, max_gb: float | None = None) -> bool:
    """Empty buildah's store once it passes max_gb (APO_CONTAINER_STORE_MAX_GB, 15): every source edit
    leaves its old layers behind as build cache. True when it was emptied (the base tarball stays)."""
    if engine.kind != "buildah":
        return False
    limit = max_gb if max_gb is not None else float(os.environ.get("APO_CONTAINER_STORE_MAX_GB", "15"))
    store = CACHE / f"storage-{engine.storage_driver}"
    du = subprocess.run(["du", "-sb", str(store)], capture_output=True, text=True, timeout=300, check=False)
    if du.returncode != 0 or int(du.stdout.split()[0]) <= limit * 1e9:
        return False
    engine.run("rm", "--all", check=False, timeout=600)
    engine.run("rmi", "--all", "--force", check=False, timeout=1800)
    return True


# ----------------------------------------------------------------------------- base image


def base_image(engine: Engine, log: IO[str] | None = None) -> str:
    """The BASE_IMAGE build argument: an override, the Dockerfile default (docker, where it can
    be had), or a local debootstrapped bookworm."""
    override = os.environ.get("APO_CONTAINER_BASE_IMAGE")
    if override:
        return override
    if engine.kind == "docker" and (
        image_exists(engine, DEFAULT_BASE) or _ok(["docker", "pull", "--quiet", DEFAULT_BASE], timeout=300)
    ):
        return DEFAULT_BASE
    if not image_exists(engine, LOCAL_BASE):
        _import_base(engine, _base_tarball(log))
    return LOCAL_BASE


def _base_tarball_path() -> Path:
    return CACHE / f"bookworm-minbase-python3-r{BASE_REV}.tar.gz"


def _base_tarball(log: IO[str] | None) -> Path:
    """A bookworm minbase rootfs with python3 + venv, cached as a tarball (about 60 s to make)."""
    tarball = _base_tarball_path()
    if tarball.is_file():
        return tarball
    if not shutil.which("debootstrap"):
        raise EngineError("no base image: debootstrap is not installed (apt-get install debootstrap)")
    if os.geteuid() != 0:
        raise EngineError("no base image: debootstrap needs root (or set APO_CONTAINER_BASE_IMAGE)")
    CACHE.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=CACHE, prefix="rootfs-") as tmp:
        root = Path(tmp) / "rootfs"
        cmd = ["debootstrap", "--variant=minbase", f"--include={','.join(BASE_PACKAGES)}", "bookworm", str(root)]
        try:
            _logged([*cmd, DEBIAN_MIRROR], log, timeout=1800)
        except EngineError:
            _unmount_below(root)  # a debootstrap killed mid-way leaves the rootfs's /proc mounted
            raise
        (root / "etc/dpkg/dpkg.cfg.d/excludes").write_text(DPKG_EXCLUDES)
        security = DEBIAN_MIRROR.rstrip("/").removesuffix("/debian") + "/debian-security"
        (root / "etc/apt/sources.list").write_text(
            f"deb {DEBIAN_MIRROR} bookworm main\ndeb {DEBIAN_MIRROR} bookworm-updates main\n"
            f"deb {security} bookworm-security main\n"
        )
        for pattern in (
            "usr/share/man/*",
            "usr/share/info/*",
            "usr/share/lintian/*",
            "var/lib/apt/lists/*",
            "var/cache/apt/*.bin",
            "var/cache/apt/archives/*.deb",
            "var/log/*.log",
            "var/log/apt/*",
        ):
            for path in root.glob(pattern):
                shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()
        for path in root.glob("usr/share/locale/*"):
            if path.name != "locale.alias":
                shutil.rmtree(path) if path.is_dir() else path.unlink()
        for path in root.glob("usr/share/doc/*/*"):
            if path.name != "copyright":
                shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()
        partial = tarball.with_suffix(".partial")
        _logged(["tar", "--numeric-owner", "-C", str(root), "-czf", str(partial), "."], log, timeout=600)
        partial.rename(tarball)
    return tarball


def _unmount_below(root: Path) -> None:
    """Unmount whatever is still mounted under `root`, deepest first, so the rootfs can be deleted."""
    mounts = [line.split()[1] for line in Path("/proc/mounts").read_text().splitlines()]
    for mount in sorted((m for m in mounts if m.startswith(f"{root}/")), key=len, reverse=True):
        subprocess.run(["umount", "--lazy", mount], capture_output=True, timeout=60, check=False)


def _import_base(engine: Engine, tarball: Path) -> None:
    if engine.kind == "docker":
        # What docs/deploy.md tells offline docker users to do.
        engine.run(
            "import",
            "--change", "ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
            "--change", "ENV LANG=C.UTF-8",
            "--change", 'CMD ["python3"]',
            tarball, LOCAL_BASE,
            timeout=600,
        )  # fmt: skip
        return
    ctr = engine.run("from", "scratch").stdout.strip()
    try:
        engine.run("add", ctr, tarball, "/", timeout=600)
        engine.run(
            "config",
            "--env", "PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
            "--env", "LANG=C.UTF-8",
            "--cmd", "python3",
            "--label", f"org.opencontainers.image.description=debootstrap bookworm minbase + python3 (r{BASE_REV})",
            ctr,
        )  # fmt: skip
        engine.run("commit", "--rm", ctr, LOCAL_BASE, timeout=600)
    except BaseException:
        engine.run("rm", ctr, check=False)
        raise


def _logged(cmd: Sequence[str], log: IO[str] | None, timeout: float, env: dict[str, str] | None = None) -> None:
    """Run cmd, its output to `log` (or a buffer), raising with the output's end on failure."""
    with tempfile.TemporaryFile("w+") as buf:
        out = log if log is not None else buf
        out.write(f"$ {' '.join(cmd)}\n")
        out.flush()
        try:
            rc = subprocess.run(cmd, stdout=out, stderr=subprocess.STDOUT, timeout=timeout, check=False, env=env)
        except subprocess.TimeoutExpired as exc:
            raise EngineError(f"{cmd[0]} timed out after {timeout:.0f} s") from exc
        if rc.returncode != 0:
            text = ""
            if out is buf:
                buf.seek(0)
                text = buf.read()
            raise EngineError(f"{' '.join(cmd[:3])} ... -> {rc.returncode}\n{_tail(text)}")


# ----------------------------------------------------------------------------- build


def build_command(engine: Engine, base: str, tag: str = IMAGE) -> list[str]:
    """The exact build command, with the BASE_IMAGE build argument."""
    args: list[str] = ["build", "-f", str(REPO / "Dockerfile"), "-t", tag, "--build-arg", f"BASE_IMAGE={base}"]
    # The host's network for the RUN steps (apt, pip), as for the containers: a daemon started
    # without a bridge or without NAT (dockerd --bridge=none / --iptables=false) builds too.
    args += ["--network", "host"]
    if engine.kind == "buildah":
        # docker format keeps HEALTHCHECK (OCI has no field for it); --layers caches every step.
        args += ["--isolation", "chroot", "--format", "docker", "--layers"]
    return engine.cmd(*args, str(REPO))


@contextlib.contextmanager
def _host_ca_in_context() -> Iterator[None]:
    """The host's CA bundle in deploy/ca/ (git-ignored) for one build, as a user behind a proxy would put it."""
    ca = host_ca_bundle()
    target = CA_DIR / f"host-ca-{uuid.uuid4().hex[:8]}.pem"
    if ca is not None:
        shutil.copyfile(ca, target)
    try:
        yield
    finally:
        target.unlink(missing_ok=True)


def build(engine: Engine, base: str, tag: str = IMAGE, log: IO[str] | None = None, timeout: float = 3000) -> float:
    """Build the image; returns the seconds it took."""
    t0 = time.monotonic()
    with _host_ca_in_context():
        _logged(build_command(engine, base, tag), log, timeout=timeout, env=_env(engine))
    return time.monotonic() - t0


@dataclass(frozen=True)
class Built:
    """The image as built by the first engine that could: which one, on what base, how long."""

    engine: Engine
    base: str
    base_s: float
    build_s: float
    #: Engines tried before it, each with the end of its error (the log has the rest).
    failed: tuple[str, ...] = ()
    #: The oversized build store was emptied first (trim_store).
    trimmed: bool = False


def build_with_fallback(engines: Sequence[Engine], log: IO[str] | None = None, tag: str = IMAGE) -> Built:
    """Make the base and build with each engine in turn until one succeeds (docker, then buildah):
    a daemon that answers but cannot build here (no registry, no network for the build, a broken
    builder) is not the Dockerfile's fault. Raises EngineError, with every engine's error, if none can."""
    failed: list[str] = []
    for engine in engines:
        try:
            trimmed = trim_store(engine)
            t0 = time.monotonic()
            base = base_image(engine, log)
            base_s = time.monotonic() - t0
            build_s = build(engine, base, tag, log=log)
        except EngineError as exc:
            failed.append(f"{engine.describe()}: {_tail(str(exc), 8)}")
            if log is not None:
                log.write(f"\n*** {engine.kind} could not build: {exc}\n")
                log.flush()
            continue
        return Built(engine, base, base_s, build_s, tuple(failed), trimmed)
    raise EngineError("no engine could build the image:\n" + "\n".join(failed or ["no engine"]))


_UNITS = {"b": 1, "kb": 1e3, "mb": 1e6, "gb": 1e9, "kib": 1024, "mib": 1024**2, "gib": 1024**3}


def image_size(engine: Engine, ref: str = IMAGE) -> int:
    """Uncompressed image size in bytes (what `docker images` shows)."""
    if engine.kind == "docker":
        return int(engine.run("image", "inspect", "-f", "{{.Size}}", ref).stdout.strip())
    text = engine.run("images", "--format", "{{.Size}}", ref).stdout.split("\n")[0].strip()  # e.g. "612 MB"
    m = re.fullmatch(r"([\d.]+)\s*([kKmMgG]?i?[bB])", text)
    if not m:
        raise EngineError(f"cannot parse image size {text!r}")
    return int(float(m.group(1)) * _UNITS[m.group(2).lower()])


def image_config(engine: Engine, ref: str = IMAGE) -> dict[str, Any]:
    """The image's Docker config (User, ExposedPorts, Volumes, Healthcheck, Entrypoint, Env, ...)."""
    import json

    if engine.kind == "docker":
        return dict(json.loads(engine.run("image", "inspect", ref).stdout)[0]["Config"])
    return dict(json.loads(engine.run("inspect", "--type", "image", ref).stdout)["Docker"]["config"])


# ----------------------------------------------------------------------------- run


def _env_flags(env: dict[str, str]) -> list[str]:
    return [flag for k, v in env.items() for flag in ("--env", f"{k}={v}")]


class Container:
    """One container on the host network, in the background; `with` stops and removes it."""

    def __init__(
        self,
        engine: Engine,
        image: str = IMAGE,
        cmd: Sequence[str] | None = None,
        env: dict[str, str] | None = None,
        volumes: Sequence[str] = (),
    ) -> None:
        """cmd None: the image's entrypoint (`apo-morl serve`); else the command to run instead.

        volumes: bind mounts as `HOST:CONTAINER[:ro]`.
        """
        self.engine, self.image, self.cmd, self.env = engine, image, list(cmd or []), dict(env or {})
        self.volumes = [flag for v in volumes for flag in ("--volume", v)]
        self.name = f"apo-morl-test-{uuid.uuid4().hex[:8]}"
        self._log = tempfile.TemporaryFile("w+")  # noqa: SIM115 - closed by __exit__
        self._proc: subprocess.Popen[str] | None = None
        self._ctr: str | None = None

    def start(self) -> Container:
        e = self.engine
        if e.kind == "docker":
            entry = ["--entrypoint", self.cmd[0]] if self.cmd else []
            run = ["run", "--detach", "--name", self.name, "--network", "host", *_env_flags(self.env), *self.volumes]
            run += entry
            e.run(*run, self.image, *self.cmd[1:], timeout=120)
        else:
            # buildah run ignores ENTRYPOINT; it does apply the image's USER, WORKDIR and ENV.
            self._ctr = e.run("from", "--name", self.name, self.image, timeout=600).stdout.strip()
            cmd = self.cmd or image_config(e, self.image)["Entrypoint"]
            run = e.cmd(
                "run", "--isolation", "chroot", "--network", "host", *_env_flags(self.env), *self.volumes,
                self._ctr, "--", *cmd,
            )  # fmt: skip
            self._proc = subprocess.Popen(run, stdout=self._log, stderr=subprocess.STDOUT, text=True)
        return self

    def exit_code(self) -> int | None:
        """None while it runs."""
        if self._proc is not None:
            return self._proc.poll()
        fmt = "{{.State.Running}} {{.State.ExitCode}}"
        state = self.engine.run("inspect", "-f", fmt, self.name, check=False).stdout.split()
        if not state:
            return -1  # removed
        return None if state[0] == "true" else int(state[1])

    def wait(self, timeout: float) -> int | None:
        deadline = time.monotonic() + timeout
        while (rc := self.exit_code()) is None and time.monotonic() < deadline:
            time.sleep(0.5)
        return rc

    def logs(self) -> str:
        if self.engine.kind == "docker":
            proc = self.engine.run("logs", self.name, check=False)
            return proc.stdout + proc.stderr
        self._log.flush()
        self._log.seek(0)
        return self._log.read()

    def stop(self) -> None:
        if self.engine.kind == "docker":
            self.engine.run("stop", "--time", "10", self.name, check=False, timeout=60)
            self.engine.run("rm", "--force", "--volumes", self.name, check=False, timeout=60)
        else:
            if self._proc is not None and self._proc.poll() is None:
                self._proc.terminate()  # buildah kills the command it runs
                try:
                    self._proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    self._proc.kill()
                    self._proc.wait(timeout=20)
            if self._ctr is not None:
                self.engine.run("rm", self._ctr, check=False, timeout=120)

    def __enter__(self) -> Container:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
        self._log.close()


#: What the OCI runtime prints when it failed before the container's process began: runc
#: copies its own binary into a sealed memfd at each start, and the seal can fail with EBUSY
#: (seen once in CI on 2026-12-25, in a run where every other container started).
RUNTIME_START_FAILURES = ("sealing memfd copy",)


def run_once(
    engine: Engine, cmd: Sequence[str], env: dict[str, str] | None = None, image: str = IMAGE, timeout: float = 300
) -> tuple[int, str]:
    """Run cmd in a fresh container to its end; (exit code, output). Raises EngineError on timeout.

    A start that the runtime itself failed (RUNTIME_START_FAILURES: our command never ran) is
    tried once more; any other exit is the command's and is returned as it is.
    """
    for attempt in range(2):
        with Container(engine, image, cmd, env) as c:
            rc = c.wait(timeout)
            if rc is None:
                raise EngineError(f"{' '.join(cmd)} still running after {timeout:.0f} s:\n{_tail(c.logs())}")
            out = c.logs()
        if rc == 0 or attempt or not any(m in out for m in RUNTIME_START_FAILURES):
            return rc, out
    raise AssertionError("unreachable")


def main() -> None:
    """`python -m tests.deploy.engine`: build the image as the test does; print command, time, size."""
    import sys

    engines = candidates()
    if not engines:
        sys.exit("no container builder: neither a docker engine that can build (docker info) nor buildah")
    print("engines:", "; ".join(e.describe() for e in engines), flush=True)
    built = build_with_fallback(engines, sys.stderr)
    for failure in built.failed:
        print(f"could not build with {failure}", flush=True)
    engine = built.engine
    print(f"engine: {engine.describe()}\nbase image: {built.base} ({built.base_s:.0f} s)", flush=True)
    print("build:", " ".join(build_command(engine, built.base)), flush=True)
    print(f"built {IMAGE} in {built.build_s:.0f} s, {image_size(engine) / 1e6:.0f} MB uncompressed")


if __name__ == "__main__":
    main()
