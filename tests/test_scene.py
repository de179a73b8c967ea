"""Scene parsing and validation: every malformed scene gives one clear line naming the
file and key, exit status 2, no traceback and no output written."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hpccell.scene import Scene, SceneError, builtin_names, load_scene, parse_override

ROOT = Path(__file__).resolve().parents[1]
HPCCELL = [sys.executable, "-m", "hpccell.cli"]


def test_builtin_compression_scene():
    sc = load_scene("compression")
    assert "compression" in builtin_names()
    assert sc.material.lam == 40.3 and sc.material.mu == 4.48
    assert sc.loading.max_strain == 0.5 and sc.mesh.surface_level == 1 and sc.mesh.layers == 1
    assert sc.radius == pytest.approx(8.44, abs=0.005)
    assert sc.material.young == pytest.approx(12.99, abs=0.01) and sc.material.poisson == pytest.approx(0.45, abs=1e-3)


def test_effective_scene_round_trips(tmp_path):
    sc = load_scene("compression", ["mesh.surface_level=2", "growth.law=smooth", "constraints.fixed=['centre']"])
    p = tmp_path / "eff.toml"
    p.write_text(sc.to_toml())
    again = load_scene(str(p))
    assert again == sc
    assert sc.mesh.surface_level == 2 and sc.growth.law == "smooth" and sc.constraints.fixed == ("centre",)


def test_overrides_are_validated_like_files():
    with pytest.raises(SceneError, match=r"--set: mesh\.surface_level|surface_level"):
        load_scene("compression", ["mesh.surface_level=-1"])
    with pytest.raises(SceneError, match="expected section.key=value"):
        parse_override("mesh.surface_level")
    with pytest.raises(SceneError, match="one dot"):
        parse_override("surface_level=2")


MALFORMED = {
    "syntax": ("[material]\nlambda = = 3\n", "invalid TOML"),
    "unknown_section": ("[materials]\nlambda = 3.0\n", "materials: unknown section"),
    "unknown_key": ("[mesh]\nlevel = 2\n", "mesh.level: unknown key (expected one of: surface_level, layers"),
    "wrong_type": ("[material]\nlambda = \"soft\"\n", "material.lambda: expected a number, got str"),
    "int_for_level": ("[mesh]\nsurface_level = 1.5\n", "mesh.surface_level: expected an integer"),
    "nan": ("[material]\nmu = nan\n", "material.mu: expected a finite number"),
    "inf": ("[cell]\nvolume = inf\n", "cell.volume: expected a finite number"),
    "lambda_zero": ("[material]\nlambda = 0.0\n", "material.lambda: expected a value > 0.0 kPa"),
    "mu_negative": ("[material]\nmu = -4.48\n", "material.mu: expected a value > 0.0 kPa"),
    "negative_steps": ("[loading]\nsteps = -5\n", "loading.steps: expected a value >= 1"),
    "strain_too_big": ("[loading]\nmax_strain = 1.2\n", "loading.max_strain: expected a value < 0.95"),
    "huge_mesh": ("[mesh]\nsurface_level = 11\nlayers = 8\n", "more than this machine"),
    "bad_choice": ("[growth]\nlaw = \"exponential\"\n", "growth.law: expected one of none, linear, smooth"),
    "bad_node_set": ("[constraints]\nfixed = [\"middle\"]\n", "constraints.fixed[0]: expected one of centre"),
    "aspect_length": ("[cell]\naspect = [1.0, 2.0]\n", "cell.aspect: expected a list of 3 numbers, got 2 items"),
    "not_a_table": ("mesh = 3\n", "mesh: expected a [section] table"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_scene_in_process(tmp_path, case):
    text, msg = MALFORMED[case]
    p = tmp_path / f"{case}.toml"
    p.write_text(text)
    with pytest.raises(SceneError) as info:
        load_scene(str(p))
    assert str(p) in str(info.value)
    assert msg in str(info.value)


def _cli(args, cwd):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run(HPCCELL + args, cwd=cwd, env=env, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("case", ["syntax", "unknown_key", "wrong_type", "nan", "lambda_zero", "negative_steps",
                                  "huge_mesh", "bad_choice", "unknown_section", "mu_negative", "inf"])
def test_malformed_scene_cli_exit_2_no_traceback_no_output(tmp_path, case):
    text, msg = MALFORMED[case]
    p = tmp_path / f"{case}.toml"
    p.write_text(text)
    out = tmp_path / "out"
    r = _cli(["run", str(p), "--out", str(out)], tmp_path)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and msg in lines[0] and str(p) in lines[0], r.stderr
    assert not out.exists()


@pytest.mark.parametrize("args,msg", [
    (["run", "no_such_scene"], "no such scene file and no built-in scene of that name"),
    (["run", "missing.toml"], "missing.toml: file not found"),
    (["run", "compression", "--set", "material.mu=0"], "material.mu: expected a value > 0.0 kPa"),
    (["run", "compression", "--set", "loading.step=3"], "loading.step: unknown key"),
    (["run", "compression", "--set", "mesh"], "--set: mesh: expected section.key=value"),
])
def test_cli_input_errors(tmp_path, args, msg):
    r = _cli(args + ["--out", str(tmp_path / "o")], tmp_path)
    assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "o").exists()


def test_unreadable_scene_file(tmp_path):
    p = tmp_path / "locked.toml"
    p.write_text("[mesh]\nlayers = 2\n")
    p.chmod(0)
    try:
        if os.access(p, os.R_OK):  # root reads anything: use a directory instead
            p.chmod(0o644)
            p = tmp_path / "dir.toml"
            p.mkdir()
            expect = "is a directory"
        else:
            expect = "not readable"
        with pytest.raises(SceneError, match=expect):
            load_scene(str(p))
    finally:
        if p.is_file():
            p.chmod(0o644)


def test_defaults_scene_is_valid():
    assert Scene().material.lam == 40.3


def test_docs_scene_reference_is_current():
    from hpccell.scene import reference_markdown
    doc = (ROOT / "docs" / "scenes.md").read_text(encoding="utf-8")
    assert doc == reference_markdown(), "regenerate: .venv/bin/python -m hpccell.scene > docs/scenes.md"


@pytest.mark.parametrize("key, value", [("onset", "0.01"), ("watch_stops", "2")])
def test_smooth_contact_options_refuse_the_frozen_formulation(key, value):
    """contact.onset and contact.watch_stops act on the smooth formulation only: with the
    frozen one they are refused with the key, not ignored; with the smooth one (the
    cluster scene's) they load."""
    with pytest.raises(SceneError, match=rf"contact\.{key}.*smooth formulation only"):
        load_scene("cluster", [f"contact.{key}={value}", "contact.formulation=frozen"])
    assert getattr(load_scene("cluster", [f"contact.{key}={value}"]).contact, key) == float(value)
