"""Faults end a run cleanly: a full disk during a 2-rank checkpoint write (the documented
test hook HPCCELL_TEST_DISK_FULL=checkpoint:N makes the free-space check see a full disk
after N checkpoints) ends every rank within seconds with status 5 and one line naming the file
and the last valid checkpoint, leaves no temporary file, and that checkpoint restarts."""
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
from _benchlib import mpirun_cmd, mpirun_env  # noqa: E402


def _two_ranks_to_10h(out, **hook):
    """The cluster scene on 2 ranks to 10 h, checkpoints every 2 steps, with the test hook
    ``hook`` (NAME=VALUE) passed to the ranks; (the completed process, its seconds)."""
    (name, value), = hook.items()
    env = dict(mpirun_env(), PYTHONPATH=str(ROOT), **{name: value})
    t0 = time.time()
    r = subprocess.run(mpirun_cmd(2) + ["-x", name, "-x", "PYTHONPATH", sys.executable, "-m", "hpccell.cli", "run",
                                        "cluster", "--out", str(out), "--set", "time.end=10", "--set",
                                        "checkpoint.every=2", "--set", "output.every=0", "--quiet"],
                       capture_output=True, text=True, timeout=240, env=env)
    return r, time.time() - t0


def test_a_full_disk_at_a_two_rank_checkpoint_ends_the_job_with_one_line(tmp_path):
    out = tmp_path / "run"
    r, took = _two_ranks_to_10h(out, HPCCELL_TEST_DISK_FULL="checkpoint:2")
    assert r.returncode == 5, r.stderr[-3000:]
    assert "Traceback" not in r.stderr and "PETSC ERROR" not in r.stderr
    lines = [x for x in r.stderr.splitlines() if x.startswith("hpccell: error:")]
    ck = out / "checkpoints"
    assert lines == [f"hpccell: error: checkpoint {ck / 'ckpt_00000006.h5'} not written: no space left on device "
                     + lines[0].split("no space left on device ", 1)[1]], r.stderr
    assert f"the last valid checkpoint is {ck / 'ckpt_00000004.h5'}" in lines[0]
    assert sorted(p.name for p in ck.iterdir()) == ["ckpt_00000002.h5", "ckpt_00000004.h5"]  # no .tmp
    assert took < 120
    again = subprocess.run([sys.executable, "-m", "hpccell.cli", "run", "--restart", "latest", "--out", str(out),
                            "--set", "time.end=3", "--set", "checkpoint.every=0", "--quiet"],
                           capture_output=True, text=True, timeout=240, env=dict(mpirun_env(), PYTHONPATH=str(ROOT)))
    assert again.returncode == 0, again.stderr
    assert float((out / "series.csv").read_text().strip().splitlines()[-1].split(",")[0]) == 3.0


def test_a_series_row_that_cannot_be_written_names_the_file(tmp_path):
    """A CSV row the disk refuses raises OSError naming the file (on every rank alike:
    rank 0 alone raising would leave the others in the next collective)."""
    import errno

    import pytest
    from mpi4py import MPI

    from hpccell.io.series import CSVSeries

    class Full:
        def write(self, text):
            raise OSError(errno.ENOSPC, "No space left on device")

        def flush(self):
            pass

        def close(self):
            pass

    s = CSVSeries(MPI.COMM_SELF, tmp_path / "series.csv", ("a", "b"))
    s.append((1, 2.5))
    s.fh.close()
    s.fh = Full()
    with pytest.raises(OSError) as info:
        s.append((2, 3.5))
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(tmp_path / "series.csv")
    assert (tmp_path / "series.csv").read_text() == "a,b\n1,2.5\n"  # the rows before stay


def test_an_exception_on_one_rank_aborts_the_job_with_one_line(tmp_path):
    """The safety net: rank 1 alone raises (the documented test hook HPCCELL_TEST_RAISE)
    while rank 0 goes on into the next step's collectives. The job ends within seconds
    with status 6 (MPI_Abort's code, which mpirun returns), one line naming the rank, the
    error, the traceback file and the last valid checkpoint, and that checkpoint restarts."""
    out = tmp_path / "run"
    r, took = _two_ranks_to_10h(out, HPCCELL_TEST_RAISE="1:5")
    assert r.returncode == 6, r.stderr[-3000:]
    assert "Traceback" not in r.stderr
    lines = [x for x in r.stderr.splitlines() if x.startswith("hpccell: error:")]
    ck = out / "checkpoints"
    assert lines == [f"hpccell: error: rank 1 of 2: unexpected InjectedFault: HPCCELL_TEST_RAISE: injected on rank 1 "
                     f"after step 5; traceback in {out / 'crash-rank1.txt'}; the last valid checkpoint is "
                     f"{ck / 'ckpt_00000004.h5'}"], r.stderr
    assert "Traceback" in (out / "crash-rank1.txt").read_text()
    assert took < 120
    again = subprocess.run([sys.executable, "-m", "hpccell.cli", "run", "--restart", "latest", "--out", str(out),
                            "--set", "time.end=3", "--quiet"],
                           capture_output=True, text=True, timeout=240, env=dict(mpirun_env(), PYTHONPATH=str(ROOT)))
    assert again.returncode == 0, again.stderr


def test_the_safety_net_on_one_rank_returns_status_6_with_one_line(tmp_path, monkeypatch, capsys):
    """Serial: an unexpected exception inside the command is one line and status 6 (no
    traceback on stderr: it is in OUT/crash-rank0.txt)."""
    from hpccell import cli

    def boom(*a, **k):
        raise MemoryError("cannot allocate 12 GB")

    monkeypatch.setattr(cli, "_run_in", lambda scene, args, comm, log, out: (cli.RUN_OUT.append(out), boom()))
    status = cli.main(["run", "two_cells", "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err
    assert status == cli.EXIT_INTERNAL == 6
    assert err.strip().splitlines() == [f"hpccell: error: unexpected MemoryError: cannot allocate 12 GB; traceback in "
                                        f"{tmp_path / 'o' / 'crash-rank0.txt'}; no valid checkpoint"]
    assert "MemoryError" in (tmp_path / "o" / "crash-rank0.txt").read_text()


def test_a_restart_refuses_changed_cell_values_and_applies_run_values(tmp_path):
    """The restart policy (docs/checkpoints.md#restart-policy): a value that defines the
    existing cells is refused with status 2 naming the key, before anything is written;
    the run's own values (here time.end) are applied with a note."""
    from hpccell.scene import load_scene, restart_changes

    applied, refused = restart_changes(load_scene("cluster"), load_scene("cluster", [
        "time.end=100", "checkpoint.every=3", "mesh.surface_level=2", "contact.penalty_factor=5"]))
    assert applied == ["time.end: 96.0 -> 100.0", "checkpoint.every: 50 -> 3"]
    assert [r.split(":")[0] for r in refused] == ["mesh.surface_level", "contact.penalty_factor"]

    out = tmp_path / "run"
    env = dict(mpirun_env(), PYTHONPATH=str(ROOT))

    def hpccell(*args):
        return subprocess.run([sys.executable, "-m", "hpccell.cli", "run", *args], capture_output=True, text=True,
                              timeout=240, env=env)

    assert hpccell("cluster", "--out", str(out), "--set", "time.end=2", "--set", "checkpoint.every=2", "--set",
                   "output.every=0", "--quiet").returncode == 0
    before = sorted(p.name for p in out.rglob("*"))
    r = hpccell("--restart", "latest", "--out", str(out), "--set", "mesh.surface_level=2")
    ck = out / "checkpoints" / "ckpt_00000004.h5"
    assert r.returncode == 2
    assert r.stderr.splitlines() == [f"hpccell: error: --restart {ck}: mesh.surface_level cannot change for the cells "
                                     f"that already exist (mesh.surface_level: 1 -> 2); a restart may change only "
                                     f"time.*, output.*, checkpoint.*, balance.*, contact.watch_stops, "
                                     f"contact.watch_below, contact.local_solves, scene.name, scene.description "
                                     f"(docs/checkpoints.md#restart-policy)"]
    assert sorted(p.name for p in out.rglob("*")) == before
    r = hpccell("--restart", "latest", "--out", str(out), "--set", "time.end=3", "--set", "contact.local_solves=2")
    assert r.returncode == 0, r.stderr
    assert r.stderr.splitlines()[:2] == ["restart: contact.local_solves: 8 -> 2 (applied)",
                                         "restart: time.end: 2.0 -> 3.0 (applied)"]


def test_the_fault_matrix_fast_cases_pass_on_two_ranks():
    """scripts/faults.py's quick faults on 2 ranks: a full disk at a ParaView step, SIGTERM
    and SIGUSR1 to mpirun, kill -9 of a rank, a corrupted checkpoint and a changed mesh on
    restart each end within 30 s with the expected status (the ranks' own, from
    OUT/exit_status, where mpirun's differs), a line, no traceback, and a newest valid
    checkpoint that restarts."""
    import faults
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in ("disk_full_surfaces", "sigterm_mpirun", "sigusr1_mpirun", "kill9_one_rank", "corrupt_checkpoint",
                     "changed_values"):
            rows.append(faults.run_case(name, 2, Path(tmp)))
    assert all(r["passed"] for r in rows), faults.table(rows)
    by = {r["fault"]: r for r in rows}
    assert by["sigterm_mpirun"]["mpirun_status"] == 1 and by["sigterm_mpirun"]["ranks_status"] == 4
    assert by["sigusr1_mpirun"]["mpirun_status"] == 4
