"""Bad PETSc options end the command before it writes anything (status 2, one line naming
the option); options that nothing read are listed as a warning after the run."""
import subprocess
import sys
from pathlib import Path

import pytest
from petsc4py import PETSc

from hpccell.petsc import check_options, unused_options

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def option():
    """Set options in the global database for one test, removed afterwards."""
    opts, names = PETSc.Options(), []

    def put(name, value):
        opts.setValue(name, value)
        names.append(name)
    yield put
    for n in names:
        opts.delValue(n)


@pytest.mark.parametrize("name, value, expected", [
    ("pc_type", "nonexistent_pc", "PETSc option -pc_type nonexistent_pc: Unable to find requested PC type "
                                  "nonexistent_pc (Unknown type)"),
    ("ksp_rtol", "abc", "PETSc option -ksp_rtol abc: Input string abc has no numeric value (Argument out of range)"),
    ("shift_ksp_type", "nope", "PETSc option -shift_ksp_type nope: Unable to find requested KSP type nope "
                               "(Unknown type)"),
    ("newton_ksp_ew_finish", "far", "PETSc option -newton_ksp_ew_finish far: expected a number"),
    ("newton_tangent", "wide", "PETSc option -newton_tangent wide: expected exact or projected"),
])
def test_a_bad_option_is_named_in_one_line(option, name, value, expected):
    option(name, value)
    assert check_options() == expected


def test_good_options_pass_and_a_misspelt_one_is_left_unused(option):
    option("ksp_rtol", "1e-6")
    option("newton_ksp_ew_finish", "0.3")
    option("ksp_rtoll", "1e-3")
    assert check_options() is None
    left = unused_options()
    assert left is not None and ("ksp_rtoll", "1e-3") in left and not any(k == "ksp_rtol" for k, _ in left)


def _hpccell(*args, cwd):
    return subprocess.run([sys.executable, "-m", "hpccell.cli", *args], capture_output=True, text=True, timeout=240,
                          cwd=cwd, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})


def test_a_run_with_an_unknown_type_writes_nothing(tmp_path):
    r = _hpccell("run", "compression", "--out", str(tmp_path / "o"), "-pc_type", "nonexistent_pc", cwd=tmp_path)
    assert r.returncode == 2
    assert r.stderr.splitlines() == ["hpccell: error: PETSc option -pc_type nonexistent_pc: Unable to find requested "
                                     "PC type nonexistent_pc (Unknown type)"]
    assert not (tmp_path / "o").exists()


def test_an_option_no_part_of_the_run_read_is_a_warning(tmp_path):
    r = _hpccell("run", "compression", "--out", str(tmp_path / "o"), "--set", "loading.steps=2", "--quiet",
                 "-ksp_rtoll", "1e-3", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stderr.splitlines() == ["hpccell: warning: PETSc option never used: -ksp_rtoll 1e-3 (misspelt, or for "
                                     "a solver part this run does not have)"]
