"""Restart of the growing cluster from its checkpoints: bit for bit on the same ranks
(also after kill -9 at a random step), within tolerance on other rank counts with the
same event history, seamless outputs, and refusal of bad checkpoints.

These are serial tests that start their own ``hpccell`` processes (also under mpirun).
"""
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

SCENE = ["--set", "time.end=14", "--set", "cluster.initial_cells=2", "--set", "lifecycle.min_age=5",
         "--set", "growth.duration=5", "--set", "checkpoint.every=3", "--set", "output.every=3", "--quiet"]
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from _benchlib import mpirun_cmd, mpirun_env  # noqa: E402 - the project's one mpirun harness

clean_env = mpirun_env


def hpccell(*args, ranks=None, timeout=300, **kw):
    cmd = [sys.executable, "-m", "hpccell.cli", *args]
    if ranks is not None:
        cmd = mpirun_cmd(ranks) + cmd
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=clean_env(), **kw)


def state(ckpt_file):
    """Every dataset of a checkpoint (NaN-filled x_last compares equal to itself)."""
    out = {}

    def walk(g, p=""):
        for k, v in g.items():
            if isinstance(v, h5py.Dataset):
                out[f"{p}/{k}"] = v[()]
            else:
                walk(v, f"{p}/{k}")
    with h5py.File(ckpt_file, "r") as f:
        walk(f)
    return out


def series_without_wall(folder):
    lines = (Path(folder) / "series.csv").read_text().splitlines()
    return [ln.rsplit(",", 1)[0] for ln in lines]


def series_columns(folder):
    """series.csv without its wall-time column, as numbers."""
    return np.loadtxt(Path(folder) / "series.csv", delimiter=",", skiprows=1)[:, :-1]


def final_checkpoint(folder):
    return sorted((Path(folder) / "checkpoints").glob("ckpt_*.h5"))[-1]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """One serial run to the end, checkpoints every 3 steps."""
    out = tmp_path_factory.mktemp("a") / "run"
    r = hpccell("run", "cluster", "--out", str(out), *SCENE)
    assert r.returncode == 0, r.stderr
    return out


def assert_same_run(a, b):
    sa, sb = state(final_checkpoint(a)), state(final_checkpoint(b))
    assert final_checkpoint(a).name == final_checkpoint(b).name
    assert sa.keys() == sb.keys()
    for k in sa:
        assert np.array_equal(sa[k], sb[k], equal_nan=sa[k].dtype.kind == "f"), k
    assert series_without_wall(a) == series_without_wall(b)  # no row duplicated or missing
    assert (Path(a) / "lineage.csv").read_text() == (Path(b) / "lineage.csv").read_text()


def kill_at_row(proc, out, row: int, kill) -> None:
    """kill() the run proc once its series.csv has ``row`` rows (at most 300 s), and wait."""
    t0 = time.time()
    try:
        while proc.poll() is None and time.time() - t0 < 300:
            s = out / "series.csv"
            if s.exists() and len(s.read_text().splitlines()) - 1 >= row:
                break
            time.sleep(0.02)
        assert proc.poll() is None, "the run ended before it could be killed"
        kill()
        proc.wait(30)
    finally:
        if proc.poll() is None:
            kill()


def test_a_restart_on_the_same_ranks_continues_bit_for_bit(uninterrupted, tmp_path):
    ckpts = sorted((uninterrupted / "checkpoints").glob("ckpt_*.h5"))
    middle = ckpts[len(ckpts) // 2]
    (tmp_path / "b" / "checkpoints").mkdir(parents=True)
    shutil.copy(middle, tmp_path / "b" / "checkpoints")
    r = hpccell("run", "--restart", "latest", "--out", str(tmp_path / "b"), "--quiet")
    assert r.returncode == 0, r.stderr
    # the copied checkpoint's rows only were there: series.csv is rebuilt from it, then continued
    assert_same_run(uninterrupted, tmp_path / "b")


def test_kill_9_at_a_random_step_then_restart_equals_the_uninterrupted_run(uninterrupted, tmp_path):
    out = tmp_path / "k"
    n_rows = len(series_without_wall(uninterrupted)) - 1
    kill_at = random.Random(os.getpid()).randint(4, n_rows - 3)
    proc = subprocess.Popen([sys.executable, "-m", "hpccell.cli", "run", "cluster", "--out", str(out), *SCENE],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    kill_at_row(proc, out, kill_at, proc.kill)
    assert proc.returncode == -signal.SIGKILL
    r = hpccell("run", "--restart", "latest", "--out", str(out), "--quiet")
    assert r.returncode == 0, f"killed at row {kill_at}: {r.stderr}"
    assert_same_run(uninterrupted, out)


@pytest.mark.parametrize("ranks", [2, 3])
def test_two_runs_on_the_same_ranks_are_bit_identical(tmp_path, ranks):
    """Same scene, same rank count: the same bits (the linear solver's parts are
    rank-local or redundant, ghost rows are added in a fixed order)."""
    for k in "ab":
        r = hpccell("run", "cluster", "--out", str(tmp_path / k), *SCENE, ranks=ranks, timeout=600)
        assert r.returncode == 0, r.stderr
    assert_same_run(tmp_path / "a", tmp_path / "b")


def test_kill_9_on_2_ranks_then_restart_equals_the_uninterrupted_2_rank_run(tmp_path):
    ref = tmp_path / "ref"
    r = hpccell("run", "cluster", "--out", str(ref), *SCENE, ranks=2, timeout=600)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "k"
    n_rows = len(series_without_wall(ref)) - 1
    kill_at = random.Random(os.getpid()).randint(4, n_rows - 3)
    cmd = mpirun_cmd(2) + [sys.executable, "-m", "hpccell.cli", "run", "cluster", "--out",
                                                    str(out), *SCENE]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=clean_env(),
                            start_new_session=True)
    kill_at_row(proc, out, kill_at, lambda: os.killpg(proc.pid, signal.SIGKILL))  # mpirun and both ranks at once
    r = hpccell("run", "--restart", "latest", "--out", str(out), "--quiet", ranks=2, timeout=600)
    assert r.returncode == 0, f"killed at row {kill_at}: {r.stderr}"
    assert_same_run(ref, out)


def test_sigterm_checkpoints_exits_4_and_the_restart_has_the_same_history(uninterrupted, tmp_path):
    out = tmp_path / "t"
    proc = subprocess.Popen([sys.executable, "-m", "hpccell.cli", "run", "cluster", "--out", str(out), *SCENE],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while proc.poll() is None and time.time() - t0 < 300:
        s = out / "series.csv"
        if s.exists() and len(s.read_text().splitlines()) - 1 >= 10:
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 4, err
    import json
    assert json.loads((out / "summary.json").read_text())["stopped_by"] == "SIGTERM"
    r = hpccell("run", "--restart", "latest", "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    # the checkpoint came at an unplanned step, so positions may differ in round-off; the
    # decisions depend on ages and counter-based random numbers only: the same history
    assert (out / "lineage.csv").read_text() == (uninterrupted / "lineage.csv").read_text()
    times = [ln.split(",")[0] for ln in series_without_wall(out)]
    assert times == [ln.split(",")[0] for ln in series_without_wall(uninterrupted)]


def test_restart_on_other_rank_counts_agrees_within_tolerance(tmp_path):
    two = tmp_path / "np2"
    r = hpccell("run", "cluster", "--out", str(two), *SCENE, ranks=2, timeout=600)
    assert r.returncode == 0, r.stderr
    ckpts = sorted((two / "checkpoints").glob("ckpt_*.h5"))
    middle = ckpts[len(ckpts) // 2]
    ref = state(final_checkpoint(two))
    for ranks, src in ((3, middle), (1, None)):
        if src is None:  # 3 -> 1: from the 3-rank run's own middle checkpoint
            c3 = sorted((tmp_path / "np3" / "checkpoints").glob("ckpt_*.h5"))
            src = c3[0]
        out = tmp_path / f"np{ranks}"
        (out / "checkpoints").mkdir(parents=True, exist_ok=True)
        shutil.copy(src, out / "checkpoints")
        r = hpccell("run", "--restart", str(out / "checkpoints" / src.name), "--out", str(out), "--quiet",
                    ranks=ranks, timeout=600)
        assert r.returncode == 0, r.stderr
        got = state(final_checkpoint(out))
        assert np.array_equal(got["/cells/id"], ref["/cells/id"])
        # the mechanics within round-off (issue 13's bar: 1e-6 µm, 1e-6 relative)
        assert np.abs(got["/nodes/x"] - ref["/nodes/x"]).max() < 1e-6  # µm, on cells of 5.6 µm
        rows, ref_rows = series_columns(out), series_columns(two)
        assert rows.shape == ref_rows.shape and np.array_equal(rows[:, :5], ref_rows[:, :5])
        assert np.allclose(rows[:, 5:8], ref_rows[:, 5:8], rtol=1e-6, atol=1e-9)
        assert (out / "lineage.csv").read_text() == (two / "lineage.csv").read_text()
        from hpccell.checkpoint import read_meta
        assert read_meta(final_checkpoint(out))["n_ranks_written"] == ranks


def _flip_bytes(path):
    data = bytearray(path.read_bytes())
    with h5py.File(path) as f:
        off = f["nodes/x"].id.get_offset()
    for i in range(off + 64, off + 96):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("damage", ["corrupted", "truncated", "newer schema"])
def test_a_bad_checkpoint_is_refused_clearly_and_latest_takes_the_previous(uninterrupted, tmp_path, damage):
    out = tmp_path / "d"
    shutil.copytree(uninterrupted, out)
    newest = final_checkpoint(out)
    if damage == "corrupted":
        _flip_bytes(newest)
        expect = "crc"
    elif damage == "truncated":
        newest.write_bytes(newest.read_bytes()[: newest.stat().st_size // 2])
        expect = "truncated"
    else:
        with h5py.File(newest, "r+") as f:
            f.attrs["schema_version"] = 99
        expect = "newer"
    r = hpccell("info", str(newest))
    assert r.returncode == 2 and expect in (r.stdout + r.stderr).lower(), r.stdout + r.stderr
    r = hpccell("run", "--restart", str(newest), "--out", str(out), "--quiet")
    assert r.returncode == 2 and str(newest.name) in r.stderr and expect in r.stderr.lower(), r.stderr
    # the one before still restarts (the scene's end is extended by 1 h)
    r = hpccell("run", "--restart", "latest", "--out", str(out), "--set", "time.end=15")
    assert r.returncode == 0, r.stderr
    previous = sorted((uninterrupted / "checkpoints").glob("ckpt_*.h5"))[-2].name
    assert f"restarted from {out / 'checkpoints' / previous}" in r.stderr


def test_info_and_export(uninterrupted, tmp_path):
    ck = final_checkpoint(uninterrupted)
    r = hpccell("info", str(ck))
    assert r.returncode == 0 and "valid:         yes" in r.stdout and "scene:         cluster" in r.stdout
    r = hpccell("export", str(ck), "--npz", str(tmp_path / "c.npz"))
    assert r.returncode == 0, r.stderr
    z = np.load(tmp_path / "c.npz")
    s = state(ck)
    assert np.array_equal(z["cell_id"], np.sort(s["/cells/id"]))
    assert z["node_offset"][-1] == len(z["x"]) == len(s["/nodes/x"])
    assert len(z["age"]) == len(z["g"]) == len(z["phase"]) == len(z["cell_id"])


def _restore_old_scene(ckpt, **changed):
    """Rewrite a checkpoint's stored scene as the code before the frozen contact's removal
    wrote it (the removed keys in [contact] at the values it stored, ``changed`` replacing
    some), with the metadata's CRC made anew: a checkpoint of that code."""
    from hpccell.checkpoint.schema import _meta_crc
    old = {"quadrature": '"edges"', "onset": "0.0", "freeze_margin": "0.4", "set_tolerance": "0.1",
           "set_rtol": "0.02", "cycle_rtol": "0.3"}
    old.update(changed)
    with h5py.File(ckpt, "r+") as f:
        run = f["run"]
        text = str(run.attrs["scene"])
        run.attrs["scene"] = text.replace("[contact]\n", "[contact]\n" + "".join(f"{k} = {v}\n" for k, v in
                                                                              old.items()), 1)
        types = json.loads(run.attrs["_types"])
        enc = {}  # as the reader takes them for the CRC (hpccell.checkpoint.reader._read_run)
        for k, tag in types.items():
            if tag == "none":
                v = None
            elif k in run.attrs:
                v = {"int": int, "float": float, "bool": bool, "str": str, "json": str}[tag](run.attrs[k])
            else:
                v = np.asarray(run[k][()])
                v = v.astype(np.uint8).tobytes().decode() if tag in ("str", "json") else v
            enc[k] = (tag, v)
        f.attrs["meta_crc32"] = np.uint32(_meta_crc(enc, int(f.attrs["step"]), int(f.attrs["n_cells"])))


def test_a_checkpoint_of_the_code_before_the_removal_restarts_with_one_note(uninterrupted, tmp_path):
    """A checkpoint whose stored scene names the keys removed with the frozen contact (at
    the values the growing-cluster scenes stored) restarts: one note naming them, and the
    run goes on bit for bit as the uninterrupted one. With a removed key at a value whose
    behaviour is gone (contact.onset = 0.02) it is refused, status 2, naming the key; a
    --set naming a removed key is refused like a user's."""
    ckpts = sorted((uninterrupted / "checkpoints").glob("ckpt_*.h5"))
    (tmp_path / "b" / "checkpoints").mkdir(parents=True)
    ck = Path(shutil.copy(ckpts[len(ckpts) // 2], tmp_path / "b" / "checkpoints"))
    _restore_old_scene(ck)
    r = hpccell("run", "--restart", str(ck), "--out", str(tmp_path / "b"), "--set", "contact.onset=0.0", "--quiet")
    assert r.returncode == 2 and "contact.onset: removed from hpccell" in r.stderr, r.stderr
    r = hpccell("run", "--restart", str(ck), "--out", str(tmp_path / "b"))
    assert r.returncode == 0, r.stderr
    notes = [ln for ln in (r.stdout + r.stderr).splitlines() if "removed from hpccell" in ln]
    assert len(notes) == 1 and "contact.quadrature = \"edges\"" in notes[0] and "contact.cycle_rtol" in notes[0]
    assert_same_run(uninterrupted, tmp_path / "b")
    (tmp_path / "c" / "checkpoints").mkdir(parents=True)
    ck = Path(shutil.copy(ckpts[len(ckpts) // 2], tmp_path / "c" / "checkpoints"))
    _restore_old_scene(ck, onset="0.02")
    r = hpccell("run", "--restart", str(ck), "--out", str(tmp_path / "c"), "--quiet")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "contact.onset: removed from hpccell" in r.stderr and "run with 0.02" in r.stderr
