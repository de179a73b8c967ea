"""The scene-kind registry (hpccell/kinds.py) the CLI runs every kind through: one entry
per kind the scene accepts, each built-in scene's kind registered, and the closing line's
file list is what a run writes."""
import os
import subprocess
import sys
from pathlib import Path

from hpccell import scene as S
from hpccell.kinds import KINDS

ROOT = Path(__file__).resolve().parents[1]


def test_the_registry_has_exactly_the_kinds_a_scene_accepts():
    assert set(KINDS) == set(S.KINDS)
    for name in S.builtin_names():
        assert S.load_scene(name).scene.kind in KINDS, name
    assert [k.name for k in KINDS.values() if k.restartable] == ["cluster"]


def test_results_line_lists_what_the_two_cell_run_wrote(tmp_path):
    out = tmp_path / "two"
    r = subprocess.run([sys.executable, "-m", "hpccell.cli", "run", "two_cells", "--out", str(out), "--set",
                        "loading.steps=4", "--set", "loading.duration=8", "--set", "output.every=2"],
                       capture_output=True, text=True, timeout=300, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 0, r.stderr
    line = next(x for x in r.stderr.splitlines() if x.startswith("results in"))
    listed = line.split("(", 1)[1].rstrip(")").split(", ")
    assert listed == KINDS["two_cells"].results(S.load_scene("two_cells", ["output.every=2"])).split(", ")
    for name in listed:
        assert (out / name).exists(), name


def test_restart_of_a_kind_without_checkpoints_names_the_kinds_that_have_them(tmp_path):
    r = subprocess.run([sys.executable, "-m", "hpccell.cli", "run", "compression", "--out", str(tmp_path),
                        "--restart", "latest"], capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 2
    assert "'compression' writes no checkpoints (only: cluster)" in r.stderr
