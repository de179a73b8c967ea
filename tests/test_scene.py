"""Scene parsing and validation: every malformed scene gives one clear line naming the
file and key, exit status 2, no traceback and no output written."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hpccell.scene import Scene, SceneError, builtin_names, load_scene, load_scene_text, parse_override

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


def test_the_frozen_contact_is_refused_as_an_unknown_value(tmp_path):
    """contact.formulation has one value left, "smooth" (its default): "frozen" is refused
    by the scene validation, status 2, naming the key and what it expects."""
    r = _cli(["run", "two_cells", "--set", "contact.formulation=frozen", "--out", str(tmp_path / "o")], tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "contact.formulation: expected one of smooth, got 'frozen'" in r.stderr
    assert not (tmp_path / "o").exists()
    assert load_scene("two_cells").contact.formulation == "smooth"


REMOVED = {"contact.onset": "0.01", "contact.quadrature": "nodes", "contact.freeze_margin": "0.4",
           "contact.set_tolerance": "0.1", "contact.set_rtol": "0.02", "contact.cycle_rtol": "0.3"}


@pytest.mark.parametrize("key", sorted(REMOVED))
def test_a_removed_key_is_refused_naming_it(key):
    """A --set or a scene file that names a key hpccell removed: refused with the key and
    the word "removed", at any value (its old default too)."""
    from hpccell.scene import REMOVED_KEYS
    assert set(REMOVED_KEYS) == set(REMOVED)
    with pytest.raises(SceneError, match=rf"{key}: removed from hpccell .*delete it"):
        load_scene("lattice", [f"{key}={REMOVED[key]}"])
    sec, name = key.split(".")
    value = f'"{REMOVED[key]}"' if key == "contact.quadrature" else REMOVED[key]
    with pytest.raises(SceneError, match=rf"old.toml: {key}: removed from hpccell"):
        load_scene_text(f"[{sec}]\n{name} = {value}\n", "old.toml")


def test_a_removed_key_in_a_scene_file_is_refused_by_the_cli(tmp_path):
    p = tmp_path / "old.toml"
    p.write_text('[scene]\nkind = "two_cells"\n\n[contact]\nquadrature = "edges"\n')
    r = _cli(["run", str(p), "--out", str(tmp_path / "o")], tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert f"{p}: contact.quadrature: removed from hpccell" in r.stderr
    assert not (tmp_path / "o").exists()


def _old_stored(**changed):
    """A cluster scene as the code before the removal stored it in a checkpoint: every key,
    the removed ones at the values it wrote (``changed`` replaces some)."""
    text = load_scene("cluster").to_toml()
    old = {"quadrature": '"edges"', "onset": "0.0", "freeze_margin": "0.4", "set_tolerance": "0.1",
           "set_rtol": "0.02", "cycle_rtol": "0.3"}
    old.update(changed)
    return text.replace("[contact]\n", "[contact]\n" + "".join(f"{k} = {v}\n" for k, v in old.items()), 1)


def test_a_stored_scene_with_removed_keys_loads_with_one_note():
    """A checkpoint's stored scene names the removed keys (every key of its version): at the
    values that are the only behaviour now it loads, the same scene as today's, with one
    note naming them; a removed key at another value refuses it (it was run with a
    behaviour this version does not have); an override naming a removed key is refused as
    a user's is."""
    from hpccell.scene import load_stored_scene
    scene, note = load_stored_scene(_old_stored(), "the scene stored in ck.h5")
    assert scene == load_scene("cluster") or scene.to_toml() == load_scene("cluster").to_toml()
    assert note.startswith("the scene stored in ck.h5 names keys removed from hpccell since, ignored")
    for key in REMOVED:
        assert key in note
    assert load_stored_scene(load_scene("cluster").to_toml(), "new")[1] is None
    with pytest.raises(SceneError, match=r"contact\.onset: removed from hpccell .* run with 0\.02"):
        load_stored_scene(_old_stored(onset="0.02"), "ck")
    with pytest.raises(SceneError, match=r"contact\.quadrature: removed from hpccell .* run with \"nodes\""):
        load_stored_scene(_old_stored(quadrature='"nodes"'), "ck")
    with pytest.raises(SceneError, match=r"contact\.formulation: expected one of smooth, got 'frozen'"):
        load_stored_scene(_old_stored().replace('formulation = "smooth"', 'formulation = "frozen"'), "ck")
    with pytest.raises(SceneError, match=r"--set|contact\.onset: removed"):
        load_stored_scene(_old_stored(), "ck", ["contact.onset=0.0"])
    scene, _ = load_stored_scene(_old_stored(freeze_margin="-1.0", cycle_rtol="1.0"), "ck")  # inert there
    assert scene.contact.formulation == "smooth"
