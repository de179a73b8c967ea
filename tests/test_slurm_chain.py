"""jobs/chain.sbatch under a real single-node Slurm (Debian's slurm-wlm): the test starts
its own munged, slurmctld and slurmd on private ports and folders, submits the chain,
sends the first link SIGUSR1 the way ``--signal=B:USR1@...`` would before a time limit,
and checks that the link checkpoints, resubmits itself, and the next one restarts from
``latest`` and finishes the scene with the event history of an uninterrupted run.
Skipped, with the reason, where Slurm is not installed or the test is not root."""
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.test_restart import clean_env

ROOT = Path(__file__).resolve().parents[1]
ARGS = ("--set time.end=24 --set cluster.initial_cells=2 --set lifecycle.min_age=5 --set growth.duration=5 "
        "--set output.every=0 --set checkpoint.every=0 --quiet")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(cond, timeout, what):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if cond():
            return
        time.sleep(0.5)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture
def slurm(tmp_path):
    missing = [b for b in ("sbatch", "squeue", "scancel", "sinfo", "slurmctld", "slurmd", "munged")
               if shutil.which(b) is None]
    if missing:
        pytest.skip(f"Slurm is not installed ({', '.join(missing)} missing; Debian: slurm-wlm)")
    if os.geteuid() != 0:
        pytest.skip("starting slurmd needs root")
    key = Path("/etc/munge/munge.key")
    if not key.exists():
        pytest.skip("no munge key (/etc/munge/munge.key)")
    d = tmp_path / "slurm"
    for sub in ("state", "spool"):
        (d / sub).mkdir(parents=True)
    host = socket.gethostname().split(".")[0]
    sock = d / "munge.socket"
    conf = d / "slurm.conf"
    conf.write_text("\n".join([
        "ClusterName=hpccelltest", f"SlurmctldHost={host}", "SlurmUser=root", "SlurmdUser=root",
        f"SlurmctldPort={_free_port()}", f"SlurmdPort={_free_port()}", "AuthType=auth/munge",
        f"AuthInfo=socket={sock}", f"StateSaveLocation={d / 'state'}", f"SlurmdSpoolDir={d / 'spool'}",
        f"SlurmctldPidFile={d / 'slurmctld.pid'}", f"SlurmdPidFile={d / 'slurmd.pid'}",
        "ProctrackType=proctrack/linuxproc", "TaskPlugin=task/none", "ReturnToService=2",
        "SchedulerType=sched/builtin", "SelectType=select/cons_tres", "SelectTypeParameters=CR_Core",
        "JobCompType=jobcomp/none", "AccountingStorageType=accounting_storage/none", "MpiDefault=none",
        f"SlurmctldLogFile={d / 'slurmctld.log'}", f"SlurmdLogFile={d / 'slurmd.log'}",
        f"NodeName={host} CPUs={os.cpu_count()} State=UNKNOWN",
        "PartitionName=test Nodes=ALL Default=YES MaxTime=INFINITE State=UP", ""]))
    env = dict(clean_env(), SLURM_CONF=str(conf))  # for the jobs' own mpirun too
    procs = []
    try:
        subprocess.run(["munged", "--force", f"--socket={sock}", f"--key-file={key}", f"--log-file={d / 'munged.log'}",
                        f"--pid-file={d / 'munged.pid'}", f"--seed-file={d / 'munge.seed'}"], check=True, env=env,
                       timeout=30)
        procs.append(d / "munged.pid")
        for daemon in ("slurmctld", "slurmd"):
            subprocess.run([daemon, "-f", str(conf)], check=True, env=env, timeout=30)
            procs.append(d / f"{daemon}.pid")
        _wait(lambda: "idle" in subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True,
                                               env=env).stdout, 60, "the test node to be idle")
        yield env, d
    finally:
        subprocess.run(["scancel", "--full", "--state=RUNNING"], env=env, capture_output=True, timeout=30)
        subprocess.run(["scancel", "--state=PENDING"], env=env, capture_output=True, timeout=30)
        for pid_file in reversed(procs):
            try:
                os.kill(int(pid_file.read_text().split()[0]), 15)
            except (OSError, ValueError):
                pass


def test_the_chain_checkpoints_resubmits_and_finishes(slurm, tmp_path):
    env, d = slurm
    out = tmp_path / "chain"
    logs = tmp_path / "logs"
    logs.mkdir()
    env = dict(env, SCENE="cluster", OUT=str(out), HPCCELL_ARGS=ARGS, CHAIN_SCRIPT=str(ROOT / "jobs/chain.sbatch"),
               CHAIN_SBATCH_ARGS=f"--output={logs}/chain-%j.out --chdir={ROOT} --ntasks=1")
    r = subprocess.run(["sbatch", "--parsable", f"--output={logs}/chain-%j.out", f"--chdir={ROOT}", "--ntasks=1",
                        "--export=ALL", str(ROOT / "jobs/chain.sbatch")], capture_output=True, text=True, env=env,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    first = r.stdout.strip().split(";")[0]
    series = out / "series.csv"
    _wait(lambda: series.exists() and len(series.read_text().splitlines()) > 8, 300, "the first link's steps")
    # what Slurm's --signal=B:USR1@T does before the time limit
    subprocess.run(["scancel", "--signal=USR1", "--batch", first], check=True, env=env, timeout=30)

    def chain_done():
        q = subprocess.run(["squeue", "-h", "-o", "%i"], capture_output=True, text=True, env=env).stdout.split()
        return not q and len(list(logs.glob("chain-*.out"))) >= 2

    _wait(chain_done, 600, "the chain to finish")
    texts = [p.read_text() for p in sorted(logs.glob("chain-*.out"), key=lambda p: int(p.stem.split("-")[1]))]
    assert "ended with status 4" in texts[0], texts[0]
    assert "--restart latest" in texts[1] and "ended with status 0" in texts[-1], texts[-1]
    import json
    s = json.loads((out / "summary.json").read_text())
    assert s["time_h"] == pytest.approx(24.0) and s["stopped_by"] is None
    times = [float(ln.split(",")[0]) for ln in series.read_text().splitlines()[1:]]
    assert all(b > a for a, b in zip(times, times[1:])), "series.csv has duplicated or reordered rows"
    # the event history of an uninterrupted run of the same scene
    ref = tmp_path / "ref"
    r = subprocess.run([sys.executable, "-m", "hpccell.cli", "run", "cluster", "--out", str(ref), *ARGS.split()],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert (out / "lineage.csv").read_text() == (ref / "lineage.csv").read_text()
