"""Faults end a run cleanly: a full disk during a 2-rank checkpoint write (the documented
test hook HPCCELL_TEST_DISK_FULL_AFTER makes the free-space check see a full disk after N
checkpoints) ends every rank within seconds with status 5 and one line naming the file
and the last valid checkpoint, leaves no temporary file, and that checkpoint restarts."""
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
from _benchlib import mpirun_cmd, mpirun_env  # noqa: E402


def test_a_full_disk_at_a_two_rank_checkpoint_ends_the_job_with_one_line(tmp_path):
    out = tmp_path / "run"
    env = dict(mpirun_env(), PYTHONPATH=str(ROOT), HPCCELL_TEST_DISK_FULL_AFTER="2")
    t0 = time.time()
    r = subprocess.run(mpirun_cmd(2) + ["-x", "HPCCELL_TEST_DISK_FULL_AFTER", "-x", "PYTHONPATH", sys.executable,
                                        "-m", "hpccell.cli", "run", "cluster", "--out", str(out), "--set",
                                        "time.end=10", "--set", "checkpoint.every=2", "--set", "output.every=0",
                                        "--quiet"],
                       capture_output=True, text=True, timeout=240, env=env)
    took = time.time() - t0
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
