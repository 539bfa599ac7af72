"""A plain `flwr run .` (Flower's runtime dependency installation on): the SuperLink's `uv sync` accepts the
project's Python bound and installs none of its dependencies (they come from the environment running `flwr`);
the ClientApp module sets Ray's future accelerator default before Flower's `ray.init`, a user's choice kept."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.specifiers import SpecifierSet

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())


def _name(requirement: str) -> str:
    return re.split(r"[\s\[<>=!~;@]", requirement, maxsplit=1)[0].lower().replace("_", "-")


def test_every_dependency_is_left_to_the_launching_environment() -> None:
    deps = {_name(r) for r in PYPROJECT["project"]["dependencies"]}
    deps |= {_name(r) for extra in PYPROJECT["project"].get("optional-dependencies", {}).values() for r in extra}
    excluded = {_name(r) for r in PYPROJECT["tool"]["uv"]["exclude-dependencies"]}
    assert deps == excluded, f"add to [tool.uv] exclude-dependencies: {sorted(deps - excluded)}; " \
                             f"no longer dependencies: {sorted(excluded - deps)}"


def test_python_bound_is_the_one_flower_needs() -> None:
    from importlib.metadata import metadata

    flwr_bound = SpecifierSet(metadata("flwr")["Requires-Python"])
    ours = SpecifierSet(PYPROJECT["project"]["requires-python"])
    # every minor version we admit, Flower admits (else `uv sync` fails: Flower exit code 608)
    for minor in range(8, 16):
        version = f"3.{minor}.0"
        assert version not in ours or version in flwr_bound, (version, str(ours), str(flwr_bound))


@pytest.mark.parametrize(("given", "expected"), [(None, "0"), ("1", "1")])
def test_loading_the_clientapp_sets_ray_accelerator_default(given: str | None, expected: str) -> None:
    env = {k: v for k, v in os.environ.items() if k != "RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO"}
    if given is not None:
        env["RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO"] = given
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    code = "import os, fltp_flower.clientapp.app; print(os.environ['RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO'])"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True,
                         timeout=120)
    assert out.stdout.strip().splitlines()[-1] == expected
