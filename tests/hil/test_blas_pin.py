"""``import hil`` pins OpenBLAS's kernel on x86-64 before numpy loads (hil/__init__.py): the
kernels round differently, and a run's figures must not depend on the host's CPU."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(
    platform.machine().lower() not in ("x86_64", "amd64"), reason="the pin is for x86-64 only"
)

#: what numpy's and scipy's OpenBLAS say they run, after ``import hil``
PROBE = """
import ctypes, glob, os, sys
import hil
import numpy, scipy.linalg
print(os.environ.get("OPENBLAS_CORETYPE"))
for pkg in (numpy, scipy):
    libs = glob.glob(os.path.join(os.path.dirname(pkg.__file__), "..", pkg.__name__ + ".libs",
                                  "*openblas*"))
    if not libs:
        print("no-bundled-openblas")
        continue
    lib = ctypes.CDLL(libs[0])
    for name in ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename",
                 "openblas_get_corename64_", "openblas_get_corename"):
        f = getattr(lib, name, None)
        if f is not None:
            f.restype = ctypes.c_char_p
            print(f().decode())
            break
    else:
        print("no-corename")
"""


def _probe(env_value: str | None) -> list[str]:
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_CORETYPE"}
    if env_value is not None:
        env["OPENBLAS_CORETYPE"] = env_value
    out = subprocess.run(
        [sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True
    )
    return out.stdout.split()


def test_import_hil_pins_the_haswell_kernels_for_numpy_and_scipy() -> None:
    env, *cores = _probe(None)
    assert env == "Haswell"
    for core in cores:
        if core not in ("no-bundled-openblas", "no-corename"):
            assert core == "Haswell"


def test_a_kernel_the_environment_names_is_kept() -> None:
    env, *cores = _probe("Prescott")  # OpenBLAS names that one's kernels Katmai
    assert env == "Prescott"
    assert cores
    assert "Haswell" not in cores
