# The APO-MORL edge service: runtime dependencies only (no torch, no [train]/[peers] extras).
#
#   docker build -t apo-morl:0.1.0 .                    # any docker: the legacy builder or BuildKit
#   buildah build --format docker --layers -t apo-morl:0.1.0 .
#
# Plain Dockerfile syntax, no `RUN --mount`: it builds with Docker 20.10's default builder, with
# BuildKit/buildx, with buildah/podman and with docker-compose 1.29 alike.
#
# Build args:
#   BASE_IMAGE     a Python 3.11 image on Debian (default python:3.11-slim). Anything with
#                  python3 + venv, apt and useradd works, e.g. a debootstrapped bookworm
#                  imported with `docker import` (docs/deploy.md, offline).
# Extra CA certificates (optional), for TLS-inspecting proxies: put PEM files (*.pem, *.crt)
# in deploy/ca/ before building. pip in the builder stage trusts them besides the base
# image's CAs; they never reach the runtime image (only /opt/venv is copied over).
# See docs/deploy.md.

ARG BASE_IMAGE=python:3.11-slim

# ---------------------------------------------------------------------------- builder
FROM ${BASE_IMAGE} AS builder

ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_DEFAULT_TIMEOUT=120 \
    PIP_NO_CACHE_DIR=1

# binutils: `strip` for the wheels' shared libraries below (the builder only; not in the image).
# /tmp/ca.pem: the base image's CAs plus any in deploy/ca/; pip trusts that bundle (PIP_CERT).
COPY deploy/ca/ /tmp/extra-ca/
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends binutils \
 && rm -rf /var/lib/apt/lists/* \
 && python3 -m venv /opt/venv \
 && sys=/etc/ssl/certs/ca-certificates.crt \
 && { [ -s "$sys" ] || sys=$(/opt/venv/bin/python -c "from pip._vendor import certifi; print(certifi.where())"); } \
 && cat "$sys" > /tmp/ca.pem \
 && for f in /tmp/extra-ca/*.pem /tmp/extra-ca/*.crt; do [ ! -s "$f" ] || { cat "$f"; echo; } >> /tmp/ca.pem; done
ENV PIP_CERT=/tmp/ca.pem

# Dependencies first, from pyproject.toml and the pins alone, so this layer survives source edits.
# deploy/constraints-runtime.txt pins every runtime dependency (and theirs) to the versions of the
# development venv the tests ran against, so two builds of one commit install the same packages
# (regenerate: .venv/bin/python -m tests.deploy.constraints > deploy/constraints-runtime.txt).
# Wheels only: nothing is compiled in the image. No .pyc yet (see the runtime stage).
COPY pyproject.toml /src/pyproject.toml
COPY deploy/constraints-runtime.txt /src/deploy/constraints-runtime.txt
RUN python3 -c 'import tomllib; print("\n".join(tomllib.load(open("/src/pyproject.toml", "rb"))["project"]["dependencies"]))' \
      > /tmp/requirements.txt \
 && /opt/venv/bin/pip install --no-compile --only-binary=:all: \
      -c /src/deploy/constraints-runtime.txt -r /tmp/requirements.txt

# The project itself (non-editable, no extras); its package data brings the embedded
# default archive (policy_store/default_archive) and the operator page (service/ui).
# Then drop what a running service never needs (docs/deploy.md has what each saves):
# - pip, setuptools; MuJoCo's interactive viewers: mujoco-studio (+ its web build) and glfw,
#   `mujoco.viewer` with its _simulate module (the service renders offscreen with EGL only);
# - ONNX Runtime's C-API library capi/libonnxruntime.so.*: the Python binding
#   (onnxruntime_pybind11_state) is self-contained and never loads it; it is there for C
#   consumers such as onnxruntime-genai. Also its transformers/quantization/tools scripts;
# - test suites and test data, MuJoCo's docs, headers and sample models, ruckig's C++ headers
#   and static library, type stubs and C sources, PyOpenGL's Windows DLLs;
# - debug symbols: strip --strip-unneeded on the shared libraries (keeps the dynamic symbols),
#   except the ones auditwheel vendored into *.libs/: patchelf rewrote those, and strip then
#   leaves numpy's OpenBLAS and libgfortran unloadable ("ELF load command address/offset not
#   page-aligned"). Every library must still load (dlopen) afterwards, or the build fails.
COPY . /src
RUN /opt/venv/bin/pip install --no-compile --no-deps --only-binary=:all: /src \
 && /opt/venv/bin/pip check \
 && ! /opt/venv/bin/python -c 'import torch' 2>/dev/null \
 && /opt/venv/bin/pip uninstall -y -q mujoco-studio mujoco-studio-wasm glfw pip setuptools \
 && cd /opt/venv/lib/python3*/site-packages \
 && rm -rf numpy/tests numpy/*/tests onnx/backend/test OpenGL/DLLS aiosqlite/tests certifi/tests \
      google/protobuf/testdata \
      mujoco/viewer.py mujoco/_simulate.* mujoco/*_test.py mujoco/doc mujoco/include mujoco/testdata \
      mujoco/sysid mujoco/introspect \
      onnxruntime/capi/libonnxruntime.so.* onnxruntime/transformers onnxruntime/quantization \
      onnxruntime/tools onnxruntime/datasets \
      include/ruckig lib64/cmake/ruckig lib64/libruckig.a \
 && { rmdir -p include lib64/cmake 2>/dev/null || true; } \
 && find . \( -name '*.pyi' -o -name '*.h' -o -name '*.hpp' -o -name '*.c' -o -name '*.cpp' -o -name '*.pxd' \
      -o -name '*.pyx' \) -type f -delete \
 && find /opt/venv -name '*.so*' -type f -not -path '*.libs/*' -exec strip --strip-unneeded {} + \
 && /opt/venv/bin/python -c 'import ctypes, pathlib, sys; [ctypes.CDLL(str(p)) for p in pathlib.Path(sys.argv[1]).rglob("*.so*") if p.is_file()]' /opt/venv

# ---------------------------------------------------------------------------- runtime
FROM ${BASE_IMAGE} AS runtime

# EGL + Mesa's software rasteriser (llvmpipe): MuJoCo renders the cell view offscreen.
# libopengl0 is GLVND's libOpenGL.so.0, which PyOpenGL's EGL platform loads for the GL entry
# points; libgl1 (libGL = GLX + GL) would add GLX and the X extensions it needs, unused with EGL.
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
      libegl1 libopengl0 libegl-mesa0 libgl1-mesa-dri \
 && apt-get clean \
 && rm -rf /var/lib/apt/lists/* /var/cache/apt/* /var/log/apt /var/log/dpkg.log \
      /var/cache/debconf/*-old /var/lib/dpkg/*-old \
 && groupadd --system --gid 10001 apo \
 && useradd --system --uid 10001 --gid 10001 --home-dir /var/lib/apo-morl --no-create-home \
      --shell /usr/sbin/nologin apo \
 && install -d -o apo -g apo -m 0750 /var/lib/apo-morl

COPY --from=builder /opt/venv /opt/venv

ENV PATH=/opt/venv/bin:${PATH} \
    PYTHONUNBUFFERED=1 \
    MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    APO_HTTP_HOST=0.0.0.0 \
    APO_HTTP_PORT=8000 \
    APO_STOP_PORT=8002 \
    APO_OPCUA_HOST=0.0.0.0 \
    APO_OPCUA_PORT=4840 \
    APO_DATA_DIR=/var/lib/apo-morl \
    APO_LOG_LEVEL=INFO

# Byte-compile what `apo-morl serve` imports, and nothing else: pip ran with --no-compile, so the
# rest of the venv (PyOpenGL's unused bindings, onnx's reference ops, ...) stays source only,
# which saves ~70 MB. The venv is read-only for the service user, so this is the only chance.
# A package that is not there (yet) is skipped; a missing module of one that is fails the build.
ARG WARM_IMPORTS="numpy onnxruntime onnx mujoco asyncua fastapi uvicorn pydantic pydantic_settings \
    prometheus_client gymnasium PIL.Image OpenGL.GL OpenGL.EGL typer rich ruckig multipart \
    apo_morl.cli sim_client.env sim_client.render policy_store.store service.app service.cli"
RUN python -c 'import importlib as i, importlib.util, sys; [i.import_module(m) for m in sys.argv[1:] if i.util.find_spec(m.split(".")[0])]' ${WARM_IMPORTS} \
 && apo-morl --help > /dev/null

ENV PYTHONDONTWRITEBYTECODE=1
USER 10001:10001
WORKDIR /var/lib/apo-morl
# Server certificate, audit DB, uploaded archives: keep them across container upgrades.
VOLUME ["/var/lib/apo-morl"]
# REST, OPC UA, the stop port (POST /estop and /stop only; docs/service.md#stop-port).
EXPOSE 8000 4840 8002

HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
  CMD ["python", "-c", "import os, urllib.request as u; e = os.environ.get; h = e('APO_HTTP_HOST', ''); h = '127.0.0.1' if h in ('', '0.0.0.0', '::') else h; u.urlopen('http://%s:%s/readyz' % (h, e('APO_HTTP_PORT', '8000')), timeout=4)"]

LABEL org.opencontainers.image.title="apo-morl" \
      org.opencontainers.image.description="Edge controller for a UR5 sorting cell (REST + OPC UA + 20 Hz control loop)" \
      org.opencontainers.image.licenses="Apache-2.0"

ENTRYPOINT ["apo-morl", "serve"]
