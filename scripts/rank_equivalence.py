#!/usr/bin/env python3
"""The same mechanics on every rank count: the growing cluster on 1, 2, 3 ranks, and a
run restarted on another rank count, compared step by step.

    .venv/bin/python scripts/rank_equivalence.py --seeds 1 5 --ranks 1 2 3 --end 24 \\
        --restart 2 3 --json docs/data/rank_equivalence.json

For every seed: ``hpccell run cluster --set lifecycle.seed=S --set time.end=END`` under
``mpirun -n P`` for each P of --ranks, each compared with the first rank count:
series.csv row by row (the same times, cell counts, events and Newton iterations; the
largest relative difference of radius, mean and max pressure, pressures below 1e-9 kPa
counting as zero: a state just after a division is stress-free to round-off), the
lineage, and the final positions of every node (from the final checkpoints, by cell
id). With --restart A B: one run on A ranks to END + --horizon hours, checkpointing every
4 steps; its last checkpoint at or before END is restarted on B ranks and compared with
the uninterrupted run --horizon hours later. Writes JSON and prints a table.
"""
import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
from _benchlib import git_commit, mpirun_cmd, mpirun_env  # noqa: E402

PRESSURE_FLOOR = 1e-9  # kPa
COLUMNS = ("radius_um", "mean_pressure_kPa", "max_pressure_kPa")


def hpccell(ranks: int, args: list[str], timeout: float) -> float:
    cmd = mpirun_cmd(ranks) + [sys.executable, "-m", "hpccell.cli", *args, "--quiet"]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=mpirun_env())
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stderr[-2000:]}")
    return time.perf_counter() - t0


def series(folder: Path) -> tuple[list[str], np.ndarray]:
    with (folder / "series.csv").open() as f:
        head = f.readline().strip().split(",")
    return head, np.loadtxt(folder / "series.csv", delimiter=",", skiprows=1, ndmin=2)


def final_state(folder: Path):
    import h5py
    path = sorted((folder / "checkpoints").glob("ckpt_*.h5"))[-1]
    with h5py.File(path, "r") as f:
        return f["cells/id"][()], f["nodes/x"][()]


def compare(a: Path, b: Path) -> dict:
    """b against a: the series row by row, the lineage, the final positions."""
    head, sa = series(a)
    _, sb = series(b)
    col = {c: head.index(c) for c in head}
    out = {"rows": [len(sa), len(sb)]}
    same_rows = sa.shape == sb.shape
    exact = [col[c] for c in ("time", "n_cells", "n_divisions", "n_deaths", "n_quiescent", "newton_its")]
    out["same_steps_events_its"] = bool(same_rows and np.array_equal(sa[:, exact], sb[:, exact]))
    out["lineage_equal"] = (a / "lineage.csv").read_text() == (b / "lineage.csv").read_text()
    if same_rows:
        worst, first = {}, None
        for c in COLUMNS:
            u, v = sa[:, col[c]], sb[:, col[c]]
            floor = PRESSURE_FLOOR / 1e-6 if "pressure" in c else 0.0
            rel = np.abs(u - v) / np.maximum(np.maximum(np.abs(u), np.abs(v)), max(floor, 1e-300))
            worst[c] = float(rel.max())
            bad = np.flatnonzero(rel > 1e-6)
            if len(bad) and (first is None or sa[bad[0], 0] < first[0]):
                first = (float(sa[bad[0], 0]), c)
        out["max_rel"] = worst
        out["first_row_over_1e-6"] = first
    ia, xa = final_state(a)
    ib, xb = final_state(b)
    out["cells"] = int(len(ia))
    out["max_dx_um"] = float(np.abs(xa - xb).max()) if np.array_equal(ia, ib) and xa.shape == xb.shape else None
    out["meets_bar"] = bool(out["same_steps_events_its"] and out["lineage_equal"] and out.get("max_rel")
                            and max(out["max_rel"].values()) <= 1e-6 and out["max_dx_um"] is not None
                            and out["max_dx_um"] <= 1e-6)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 5])
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--end", type=float, default=24.0, help="simulated hours of the rank-count runs")
    ap.add_argument("--restart", type=int, nargs=2, metavar=("A", "B"), default=None,
                    help="also restart an A-rank run on B ranks at --end and compare --horizon hours later")
    ap.add_argument("--horizon", type=float, default=24.0)
    ap.add_argument("--set", action="append", default=[], help="more scene overrides (section.key=value)")
    ap.add_argument("--timeout", type=float, default=1800.0, help="per run (s)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--keep", type=Path, default=None, help="keep the runs' folders here")
    a = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="rankeq_")) if a.keep is None else a.keep
    root.mkdir(parents=True, exist_ok=True)
    sets = [x for s in ["output.every=0", "checkpoint.keep=1000"] + a.set for x in ("--set", s)]
    results = {"commit": git_commit(), "end_h": a.end, "ranks": a.ranks, "seeds": a.seeds, "set": a.set,
               "comparisons": []}
    try:
        for seed in a.seeds:
            base = sets + ["--set", f"lifecycle.seed={seed}", "--set", f"time.end={a.end:g}",
                           "--set", "checkpoint.every=100000"]
            folders = {}
            for p in a.ranks:
                folders[p] = root / f"s{seed}_np{p}"
                shutil.rmtree(folders[p], ignore_errors=True)
                wall = hpccell(p, ["run", "cluster", "--out", str(folders[p])] + base, a.timeout)
                print(f"seed {seed}: {p} rank(s) to {a.end:g} h in {wall:.1f} s", flush=True)
            for p in a.ranks[1:]:
                c = compare(folders[a.ranks[0]], folders[p])
                results["comparisons"].append({"seed": seed, "kind": f"{a.ranks[0]} vs {p} ranks", **c})
            if a.restart:
                ra, rb = a.restart
                end = a.end + a.horizon
                full = root / f"s{seed}_np{ra}_to{end:g}"
                shutil.rmtree(full, ignore_errors=True)
                hpccell(ra, ["run", "cluster", "--out", str(full)] + sets
                        + ["--set", f"lifecycle.seed={seed}", "--set", f"time.end={end:g}",
                           "--set", "checkpoint.every=4"], a.timeout)
                from hpccell.checkpoint import read_meta
                ck = [(read_meta(p)["time"], p) for p in sorted((full / "checkpoints").glob("ckpt_*.h5"))]
                t0, src = max((t, p) for t, p in ck if t <= a.end + 1e-9)
                rst = root / f"s{seed}_np{ra}_restart_np{rb}"
                shutil.rmtree(rst, ignore_errors=True)
                (rst / "checkpoints").mkdir(parents=True)
                shutil.copy(src, rst / "checkpoints")
                hpccell(rb, ["run", "--restart", str(rst / "checkpoints" / src.name), "--out", str(rst)], a.timeout)
                c = compare(full, rst)
                results["comparisons"].append({"seed": seed, "kind": f"{ra} ranks restarted on {rb} at {t0:g} h, "
                                                                     f"to {end:g} h", **c})
    finally:
        if a.keep is None:
            shutil.rmtree(root, ignore_errors=True)
    print(f"\n{'seed':>4}  {'comparison':<40} {'cells':>5} {'steps/events/its':>16} {'radius':>9} {'mean p':>9} "
          f"{'max p':>9} {'max |dx| µm':>11}  bar")
    for c in results["comparisons"]:
        m = c.get("max_rel", {})
        print(f"{c['seed']:>4}  {c['kind']:<40} {c['cells']:>5} {str(c['same_steps_events_its']):>16} "
              + " ".join(f"{m.get(k, float('nan')):9.1e}" for k in COLUMNS)
              + f" {c['max_dx_um'] if c['max_dx_um'] is None else format(c['max_dx_um'], '11.1e')}  "
              + ("met" if c["meets_bar"] else "NOT met"))
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0 if all(c["meets_bar"] for c in results["comparisons"]) else 1


if __name__ == "__main__":
    sys.exit(main())
