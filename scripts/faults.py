"""The fault matrix: each fault a long run meets on a shared cluster, tried on 1, 2 and 3
ranks, and what hpccell does about it.

    .venv/bin/python scripts/faults.py --ranks 1 2 3 --json docs/data/faults.json --table docs/data/faults.md
    .venv/bin/python scripts/faults.py --ranks 2 --faults exception_one_rank sigterm_mpirun

Each case runs the `cluster` scene under ``mpirun -n P`` into its own folder (checkpoints
every 2 steps), brings on the fault, and reports: the exit status mpirun returned, the
ranks' own status (``OUT/exit_status``), the seconds from the fault to the end of the job,
the lines hpccell printed about it, whether any Python traceback reached stderr, the
newest valid checkpoint left and whether a restart from it (``--restart latest``, on 1
rank) runs to its end. The faults:

* ``disk_full_checkpoint``, ``disk_full_series``, ``disk_full_surfaces``,
  ``disk_full_summary``, ``disk_full_plot``: a full disk at that kind of write (the test
  hook HPCCELL_TEST_DISK_FULL=KIND:N, hpccell/testhooks.py);
* ``busy_folder``: a second run into the folder of a running one;
* ``exception_one_rank``: an unexpected exception on the last rank alone
  (HPCCELL_TEST_RAISE=RANK:STEP);
* ``kill9_one_rank``: kill -9 of one rank's process;
* ``sigterm_mpirun``, ``sigusr1_mpirun``, ``sigint_mpirun``: the signal to mpirun (the
  time limit, a chain's warning, Ctrl-C);
* ``corrupt_checkpoint``: the newest checkpoint damaged; ``--restart`` of it, then of
  ``latest``;
* ``changed_values``: a restart that changes the mesh.

A case passes when the job ended within 30 s of the fault with the expected status (the
ranks' own, where mpirun's differs), one clear line, no traceback, and a valid newest
checkpoint that restarts. ``--json`` writes every case; ``--table`` a Markdown table.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))
from _benchlib import machine, mpirun_cmd, mpirun_env  # noqa: E402

LIMIT_S = 30.0
#: every case's run: the cluster scene, small and fast, checkpoints every 2 steps
BASE = ["--set", "checkpoint.every=2", "--set", "checkpoint.keep=3", "--set", "output.every=1",
        "--set", "output.plot=true"]


def hpccell(ranks: int, args: list[str], env_extra: dict | None = None) -> list[str]:
    """The command line of ``hpccell`` under ``mpirun -n ranks`` (the test hooks passed on)."""
    xs = []
    for k in (env_extra or {}):
        xs += ["-x", k]
    return mpirun_cmd(ranks) + ["-x", "PYTHONPATH", *xs, sys.executable, "-m", "hpccell.cli", *args]


def env_with(extra: dict | None = None) -> dict:
    return dict(mpirun_env(), PYTHONPATH=str(ROOT), **(extra or {}))


def run_to_end(ranks, args, extra=None, timeout=240):
    t0 = time.perf_counter()
    r = subprocess.run(hpccell(ranks, args, extra), capture_output=True, text=True, timeout=timeout,
                       env=env_with(extra))
    return r.returncode, r.stderr, time.perf_counter() - t0


def start(ranks, args, extra=None):
    return subprocess.Popen(hpccell(ranks, args, extra), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env_with(extra), start_new_session=True)


def wait_for(pred, timeout=120.0, every=0.1) -> bool:
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout:
        if pred():
            return True
        time.sleep(every)
    return False


def checkpoints(out: Path) -> list[Path]:
    return sorted((out / "checkpoints").glob("ckpt_*.h5")) if (out / "checkpoints").exists() else []


def finish(proc, t_fault: float, timeout: float = 120.0):
    """Wait for a started job; (mpirun status, stderr, seconds from the fault)."""
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        _, err = proc.communicate()
        return None, err, float("inf")
    return proc.returncode, err, time.perf_counter() - t_fault


def rank_pids(proc) -> list[int]:
    """The ranks' processes: mpirun's children running hpccell."""
    out = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    return sorted(int(p) for p in out)


def what_is_left(out: Path) -> dict:
    """The newest valid checkpoint of the folder and whether a 1-rank restart from it
    (``--restart latest``, half an hour beyond it) runs to its end."""
    from hpccell import checkpoint as ckpt
    path = ckpt.latest(out / "checkpoints")
    if path is None:
        return {"checkpoint": None, "restarts": False}
    t = ckpt.read_meta(path)["time"]
    r = subprocess.run([sys.executable, "-m", "hpccell.cli", "run", "--restart", "latest", "--out", str(out),
                        "--set", f"time.end={float(t) + 0.5}", "--quiet"], capture_output=True, text=True,
                       timeout=240, env=env_with())
    return {"checkpoint": Path(path).name, "restarts": r.returncode == 0,
            "restart_stderr": r.stderr.strip().splitlines()[-3:] if r.returncode else []}


def said(stderr: str) -> list[str]:
    """hpccell's lines about the fault (not the step lines), and mpirun's first one."""
    lines = stderr.splitlines()
    errors = [ln for ln in lines if ln.startswith("hpccell: error:")]
    keep = [ln for ln in lines if ln not in errors and (ln.startswith(("hpccell:", "restart:"))
                                                        or "stopped after step" in ln)]
    mpi = [ln.strip() for ln in lines if ln.startswith(("mpirun", "MPI_ABORT", "Primary job"))]
    return errors + keep + mpi[:1]


def ranks_status(out: Path):
    f = out / "exit_status"
    return int(f.read_text().split()[0]) if f.exists() and f.read_text().strip() else None


# -- the faults: each returns (mpirun status, stderr, seconds from the fault, expected status)
def disk_full(kind: str, after: int):
    def case(ranks, out):
        extra = {"HPCCELL_TEST_DISK_FULL": f"{kind}:{after}"}
        rc, err, took = run_to_end(ranks, ["run", "cluster", "--out", str(out), "--set", "time.end=8", *BASE], extra)
        return rc, err, took, 5
    return case


def busy_folder(ranks, out):
    first = start(ranks, ["run", "cluster", "--out", str(out), "--set", "time.end=400", *BASE])
    wait_for(lambda: len(checkpoints(out)) >= 1)
    t0 = time.perf_counter()
    r = subprocess.run(hpccell(ranks, ["run", "cluster", "--out", str(out), "--set", "time.end=400", *BASE]),
                       capture_output=True, text=True, timeout=240, env=env_with())
    took = time.perf_counter() - t0
    first.send_signal(signal.SIGUSR1)  # end the first one with a checkpoint
    finish(first, time.perf_counter())
    (out / "exit_status").unlink(missing_ok=True)  # the first run's: the refused one writes none
    return r.returncode, r.stderr, took, 2


def exception_one_rank(ranks, out):
    extra = {"HPCCELL_TEST_RAISE": f"{ranks - 1}:5"}
    rc, err, took = run_to_end(ranks, ["run", "cluster", "--out", str(out), "--set", "time.end=8", *BASE], extra)
    return rc, err, took, 6


def kill9_one_rank(ranks, out):
    proc = start(ranks, ["run", "cluster", "--out", str(out), "--set", "time.end=400", *BASE])
    wait_for(lambda: len(checkpoints(out)) >= 2)
    pids = rank_pids(proc)
    t0 = time.perf_counter()
    if pids:
        os.kill(pids[-1], signal.SIGKILL)
    rc, err, took = finish(proc, t0)
    return rc, err, took, None  # whatever mpirun returns: reported


#: mpirun kills the ranks 2 x odls_base_sigkill_timeout after it forwarded a SIGTERM or
#: SIGINT (default 1 s), and waits as long before it returns. The signal cases allow 3 s
#: (6 s to finish the step under way and write the checkpoint; the job scripts set 10,
#: jobs/slurm.sbatch): with the default 2 s the ranks' status 4 was once never written,
#: the step and checkpoint outlasting them on a machine loaded by the test suite
SIGKILL_TIMEOUT = {"OMPI_MCA_odls_base_sigkill_timeout": "3"}


def signal_mpirun(sig, expected):
    def case(ranks, out):
        proc = start(ranks, ["run", "cluster", "--out", str(out), "--set", "time.end=400", *BASE], SIGKILL_TIMEOUT)
        wait_for(lambda: len(checkpoints(out)) >= 2)
        t0 = time.perf_counter()
        proc.send_signal(sig)
        rc, err, took = finish(proc, t0)
        return rc, err, took, expected
    return case


def corrupt_checkpoint(ranks, out):
    rc, err, _ = run_to_end(ranks, ["run", "cluster", "--out", str(out), "--set", "time.end=4", *BASE])
    (out / "exit_status").unlink(missing_ok=True)  # the run before the fault's
    newest = checkpoints(out)[-1]
    data = bytearray(newest.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 64] = bytes(64)  # zeros over cell data: its CRC no longer matches
    newest.write_bytes(bytes(data))
    t0 = time.perf_counter()
    r = subprocess.run(hpccell(ranks, ["run", "--restart", str(newest), "--out", str(out)]), capture_output=True,
                       text=True, timeout=240, env=env_with())
    return r.returncode, r.stderr, time.perf_counter() - t0, 2


def changed_values(ranks, out):
    run_to_end(ranks, ["run", "cluster", "--out", str(out), "--set", "time.end=4", *BASE])
    (out / "exit_status").unlink(missing_ok=True)  # the run before the fault's
    t0 = time.perf_counter()
    r = subprocess.run(hpccell(ranks, ["run", "--restart", "latest", "--out", str(out), "--set",
                                       "mesh.surface_level=2"]), capture_output=True, text=True, timeout=240,
                       env=env_with())
    return r.returncode, r.stderr, time.perf_counter() - t0, 2


FAULTS = {
    "disk_full_checkpoint": disk_full("checkpoint", 2),
    "disk_full_series": disk_full("series", 6),
    "disk_full_surfaces": disk_full("surfaces", 4),
    "disk_full_summary": disk_full("summary", 0),
    "disk_full_plot": disk_full("plot", 0),
    "busy_folder": busy_folder,
    "exception_one_rank": exception_one_rank,
    "kill9_one_rank": kill9_one_rank,
    "sigterm_mpirun": signal_mpirun(signal.SIGTERM, 4),
    "sigusr1_mpirun": signal_mpirun(signal.SIGUSR1, 4),
    "sigint_mpirun": signal_mpirun(signal.SIGINT, 4),
    "corrupt_checkpoint": corrupt_checkpoint,
    "changed_values": changed_values,
}


def run_case(name: str, ranks: int, work: Path) -> dict:
    out = work / f"{name}-{ranks}"
    rc, err, took, expected = FAULTS[name](ranks, out)
    own = ranks_status(out)
    status = own if own is not None else rc
    left = what_is_left(out)
    lines = said(err)
    row = {"fault": name, "ranks": ranks, "mpirun_status": rc, "ranks_status": own, "expected_status": expected,
           "seconds": round(took, 2), "lines": lines, "traceback": "Traceback" in err, **left}
    row["passed"] = bool(took <= LIMIT_S and (expected is None or status == expected) and not row["traceback"]
                         and left["checkpoint"] and left["restarts"] and (lines or expected is None))
    return row


def table(rows: list[dict]) -> str:
    out = ["| fault | ranks | mpirun status | ranks' status | s to exit | checkpoint left, restarts | passed | "
           "what hpccell said |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        first = r["lines"][0] if r["lines"] else "-"
        first = first if len(first) <= 110 else first[:107] + "..."
        out.append(f"| {r['fault']} | {r['ranks']} | {r['mpirun_status']} | {r['ranks_status'] or '-'} | "
                   f"{r['seconds']:.1f} | {r['checkpoint'] or 'none'}, {'yes' if r['restarts'] else 'NO'} | "
                   f"{'yes' if r['passed'] else 'NO'} | {first.replace('|', '/')} |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--faults", nargs="+", default=list(FAULTS), choices=list(FAULTS))
    ap.add_argument("--json")
    ap.add_argument("--table")
    a = ap.parse_args(argv)
    load = os.getloadavg()[0]
    rows = []
    with tempfile.TemporaryDirectory(prefix="hpccell-faults-") as tmp:
        for name in a.faults:
            for p in a.ranks:
                row = run_case(name, p, Path(tmp))
                rows.append(row)
                print(f"{name:22s} {p} rank(s): status {row['mpirun_status']} (ranks {row['ranks_status']}), "
                      f"{row['seconds']:.1f} s, {'passed' if row['passed'] else 'FAILED'}", flush=True)
    text = table(rows)
    print("\n" + text)
    if a.json:
        Path(a.json).write_text(json.dumps({"machine": machine(load), "limit_s": LIMIT_S, "rows": rows}, indent=1)
                                + "\n")
    if a.table:
        Path(a.table).write_text(text + "\n")
    return 0 if all(r["passed"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
