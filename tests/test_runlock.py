"""One output folder, one run: a second ``hpccell run`` into a folder a run is writing is
refused with status 2 and the holder named; once the first is killed (kill -9: nothing
cleans up) its restart into the same folder runs."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from hpccell.runlock import NAME, RunLock

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT))


def test_a_lock_is_exclusive_between_processes_and_dies_with_its_holder(tmp_path):
    code = ("import sys, time; sys.path.insert(0, %r); from hpccell.runlock import lock_folder; "
            "assert lock_folder(%r) is None; print('held', flush=True); time.sleep(60)" % (str(ROOT), str(tmp_path)))
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        who = RunLock(tmp_path).acquire()
        assert who is not None and f"pid {holder.pid}" in who
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert (tmp_path / NAME).exists()  # the file stays; the lock went with the process
    mine = RunLock(tmp_path)
    assert mine.acquire() is None
    mine.release()


def test_a_second_run_into_a_busy_folder_is_refused_and_a_killed_run_restarts(tmp_path):
    out = tmp_path / "run"
    first = subprocess.Popen([sys.executable, "-m", "hpccell.cli", "run", "cluster", "--out", str(out), "--set",
                              "time.end=200", "--set", "checkpoint.every=2", "--set", "output.every=0"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not list((out / "checkpoints").glob("*.h5")):
            time.sleep(0.5)
        assert list((out / "checkpoints").glob("*.h5")), "the first run wrote no checkpoint"
        second = subprocess.run([sys.executable, "-m", "hpccell.cli", "run", "cluster", "--out", str(out)],
                                capture_output=True, text=True, timeout=120, env=ENV)
        assert second.returncode == 2, second.stderr
        assert "another run is writing there" in second.stderr and f"pid {first.pid}" in second.stderr
        assert "Traceback" not in second.stderr
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait()
    from mpi4py import MPI

    from hpccell import checkpoint as ckpt
    latest = ckpt.latest(out / "checkpoints", MPI.COMM_SELF)
    t = float(ckpt.read_meta(latest, MPI.COMM_SELF)["time"])
    again = subprocess.run([sys.executable, "-m", "hpccell.cli", "run", "--restart", "latest", "--out", str(out),
                            "--set", f"time.end={t + 1.0}", "--quiet"], capture_output=True, text=True, timeout=300,
                           env=ENV)
    assert again.returncode == 0, again.stderr  # the killed run's lock file does not block it
    last = (out / "series.csv").read_text().strip().splitlines()[-1]
    assert float(last.split(",")[0]) == t + 1.0  # it went on from the checkpoint to the new end
