"""deploy/constraints-runtime.txt: the image's runtime dependencies pinned to the versions of this venv.

The image installs `pyproject.toml`'s `dependencies` with `pip install -c deploy/constraints-runtime.txt`,
so two builds of the same commit get the same packages, and the ones this venv (the test suite) ran.
The pins are the transitive closure of those dependencies as installed here (markers evaluated for
this interpreter, requested extras followed); the training extras are not in it.

Regenerate after changing the dependencies or upgrading the venv:

    .venv/bin/python -m tests.deploy.constraints > deploy/constraints-runtime.txt
"""

from __future__ import annotations

import importlib.metadata as md
import sys
import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

REPO = Path(__file__).resolve().parents[2]
PYPROJECT = REPO / "pyproject.toml"
CONSTRAINTS = REPO / "deploy" / "constraints-runtime.txt"

HEADER = """\
# Runtime dependencies of the image (pyproject.toml [project] dependencies and everything they pull in),
# pinned to the versions installed in the development venv (.venv), which the test suite runs against.
# Used by the Dockerfile: pip install -c deploy/constraints-runtime.txt -r <the dependencies>.
# Generated; do not edit by hand. Regenerate after changing dependencies or upgrading .venv:
#   .venv/bin/python -m tests.deploy.constraints > deploy/constraints-runtime.txt
"""


def runtime_requirements(pyproject: Path = PYPROJECT) -> list[Requirement]:
    return [Requirement(r) for r in tomllib.loads(pyproject.read_text())["project"]["dependencies"]]


def runtime_closure(pyproject: Path = PYPROJECT) -> dict[str, str]:
    """{canonical name: installed version} of the runtime dependencies and theirs, from this environment.

    Raises LookupError naming a dependency that is not installed here (the venv cannot pin it).
    """
    pins: dict[str, str] = {}
    seen: set[tuple[str, frozenset[str]]] = set()
    todo = runtime_requirements(pyproject)
    while todo:
        req = todo.pop()
        name = canonicalize_name(req.name)
        key = (name, frozenset(req.extras))
        if key in seen:
            continue
        seen.add(key)
        try:
            dist = md.distribution(name)
        except md.PackageNotFoundError as exc:
            raise LookupError(f"{name} (required as {req}) is not installed in {sys.prefix}") from exc
        pins[name] = dist.version
        for spec in dist.requires or []:
            sub = Requirement(spec)
            envs = [{"extra": e} for e in req.extras] or [{"extra": ""}]
            if sub.marker is None or any(sub.marker.evaluate(env) for env in envs):
                todo.append(sub)
    return dict(sorted(pins.items()))


def render(pins: dict[str, str]) -> str:
    return HEADER + "".join(f"{name}=={version}\n" for name, version in pins.items())


def read(path: Path = CONSTRAINTS) -> dict[str, str]:
    """{canonical name: version} of the `name==version` lines of a constraints file."""
    pins: dict[str, str] = {}
    for raw in path.read_text().splitlines():
        line = raw.split("#", 1)[0].strip()
        if line:
            name, _, version = line.partition("==")
            pins[canonicalize_name(name)] = version.strip()
    return pins


if __name__ == "__main__":
    sys.stdout.write(render(runtime_closure()))
