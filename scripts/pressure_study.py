#!/usr/bin/env python3
"""Growth against external pressure: the `cluster_pressure` scene at several pressures
and seeds, each run free until ``--start`` hours and then under the pressure.

    .venv/bin/python scripts/pressure_study.py --pressures 0 5 10 20 --seeds 1 2 3 \\
        --json docs/data/pressure_study.json --plot docs/img/pressure_study.png

Every run is ``hpccell run cluster_pressure --set confinement.pressure=P --set
lifecycle.seed=S ...`` in its own process (``--jobs`` at a time, one rank each). The
same seed gives the same history for every pressure until the pressure starts, so the
runs differ by the pressure alone. Per run, over the window from the end of the ramp
to the end: the growth rate (least-squares slope of ln N against time, 1/h), the
cells at the end, the mean cell pressure, the quiescent fraction, and the pressure the
shell held (its force over its area, mean over the window's steps). The table gives
the mean and standard deviation over the seeds and the rate relative to 0 kPa; the
plot shows ln N(t) per pressure and the rate against the pressure, next to the
references of docs/model.md §5 (inhibition by 6-16 kPa, Helmlinger et al. 1997; strongly
reduced at 10 kPa, Montel et al. 2011).
"""
import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))


def read_csv(path: Path) -> dict[str, np.ndarray]:
    with path.open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def one_run(P: float, seed: int, a, base: Path) -> dict:
    out = base / f"p{P:g}_s{seed}"
    cmd = [sys.executable, "-m", "hpccell.cli", "run", "cluster_pressure", "--out", str(out), "--quiet",
           "--set", f"confinement.pressure={P}", "--set", f"lifecycle.seed={seed}",
           "--set", f"confinement.start={a.start}", "--set", f"confinement.ramp={a.ramp}",
           "--set", f"time.end={a.end}", "--set", "output.every=0", "--set", "checkpoint.every=0"]
    for s in a.set:
        cmd += ["--set", s]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=a.timeout,
                           env=dict(os.environ, OMP_NUM_THREADS="1"))
        rc, err = p.returncode, p.stderr.strip().splitlines()[-1:] if p.returncode else []
    except subprocess.TimeoutExpired:
        rc, err = 124, [f"timed out after {a.timeout} s"]
    wall = time.perf_counter() - t0
    rec = {"pressure_kPa": P, "seed": seed, "rc": rc, "error": err[0] if err else None, "wall_s": wall}
    s = read_csv(out / "series.csv") if (out / "series.csv").exists() else {}
    if not s:
        return rec
    t, n = s["time"], s["n_cells"]
    w = t >= a.start + a.ramp - 1e-9
    rec.update(time_end=float(t[-1]), cells_end=int(n[-1]), cells_at_window_start=int(n[w][0]) if w.any() else None,
               newton_its=int(s["newton_its"].sum()), steps=len(t),
               history=[[float(x), int(y)] for x, y in zip(t, n)])
    if w.sum() >= 2:
        rec["growth_rate_per_h"] = float(np.polyfit(t[w], np.log(n[w]), 1)[0])
        rec["mean_cell_pressure_kPa"] = float(s["mean_pressure_kPa"][w].mean())
        rec["max_cell_pressure_kPa"] = float(s["max_pressure_kPa"][w].max())
        rec["quiescent_fraction"] = float((s["n_quiescent"][w] / n[w]).mean())
    c = out / "confinement.csv"
    if c.exists():
        cr = read_csv(c)
        if cr:
            cw = cr["time"] >= a.start + a.ramp - 1e-9
            rec["shell_pressure_kPa"] = float(cr["shell_kPa"][cw].mean()) if cw.any() else None
            rec["shell_pressure_sd_kPa"] = float(cr["shell_kPa"][cw].std()) if cw.any() else None
    else:
        rec["shell_pressure_kPa"] = 0.0
    return rec


def summarise(runs: list[dict], pressures) -> list[dict]:
    rows = []
    ok = [r for r in runs if "growth_rate_per_h" in r and r["rc"] == 0]
    base = [r["growth_rate_per_h"] for r in ok if r["pressure_kPa"] == 0]
    k0 = float(np.mean(base)) if base else None
    for P in sorted(set(pressures)):
        rs = [r for r in ok if r["pressure_kPa"] == P]
        if not rs:
            rows.append({"pressure_kPa": P, "runs": 0})
            continue
        k = np.array([r["growth_rate_per_h"] for r in rs])

        def m(key):
            v = [r[key] for r in rs if r.get(key) is not None]
            return float(np.mean(v)) if v else None
        rows.append({"pressure_kPa": P, "runs": len(rs), "growth_rate_per_h": float(k.mean()),
                     "growth_rate_sd": float(k.std(ddof=1)) if len(k) > 1 else 0.0,
                     "relative_rate": float(k.mean() / k0) if k0 else None,
                     "doubling_time_h": float(np.log(2) / k.mean()) if k.mean() > 1e-9 else None,
                     "cells_end": m("cells_end"), "shell_pressure_kPa": m("shell_pressure_kPa"),
                     "mean_cell_pressure_kPa": m("mean_cell_pressure_kPa"),
                     "quiescent_fraction": m("quiescent_fraction"), "wall_s": m("wall_s")})
    return rows


def plot(runs, rows, a, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    colours = plt.cm.viridis(np.linspace(0, 0.9, len(a.pressures)))
    for P, col in zip(sorted(a.pressures), colours):
        for i, r in enumerate(x for x in runs if x["pressure_kPa"] == P and x.get("history")):
            h = np.array(r["history"])
            ax1.plot(h[:, 0], h[:, 1], color=col, lw=1.2, label=f"{P:g} kPa" if i == 0 else None)
    ax1.axvspan(a.start, a.start + a.ramp, color="0.85", label="pressure ramp")
    ax1.set_yscale("log")
    ax1.set_xlabel("time (h)")
    ax1.set_ylabel("cells")
    ax1.set_title("cell count (each seed)")
    ax1.legend(fontsize=8)
    ok = sorted((r for r in rows if r.get("runs")), key=lambda r: r["pressure_kPa"])
    ax2.axvspan(6, 16, color="tab:orange", alpha=0.2, label="inhibiting solid stress, Helmlinger 1997")
    ax2.axvline(10, color="tab:red", ls="--", lw=1, label="osmotic 10 kPa: strongly reduced, Montel 2011")
    ax2.errorbar([r["shell_pressure_kPa"] for r in ok], [r["growth_rate_per_h"] for r in ok],
                 yerr=[r["growth_rate_sd"] for r in ok], fmt="o-", color="k", capsize=3,
                 label=f"hpccell (mean ± sd, {max(r['runs'] for r in ok)} seeds)")
    ax2.set_xlabel("external pressure held (kPa)")
    ax2.set_ylabel("growth rate d ln N / dt (1/h)")
    ax2.set_title(f"growth rate, t = {a.start + a.ramp:g}-{a.end:g} h")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pressures", type=float, nargs="+", default=[0.0, 5.0, 10.0, 20.0], help="kPa")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--start", type=float, default=24.0, help="hours of free growth before the pressure")
    ap.add_argument("--ramp", type=float, default=2.0, help="hours over which the pressure rises")
    ap.add_argument("--end", type=float, default=60.0, help="end of each run (h)")
    ap.add_argument("--jobs", type=int, default=2, help="runs at a time")
    ap.add_argument("--timeout", type=float, default=1200.0, help="seconds per run")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="more scene overrides for every run")
    ap.add_argument("--out", type=Path, default=None, help="keep the runs' folders here (default: a temp dir)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--plot", type=Path, default=None)
    ap.add_argument("--replot", type=Path, default=None, metavar="JSON",
                    help="only redraw --plot from a JSON this script wrote")
    a = ap.parse_args()
    if a.replot:
        doc = json.loads(a.replot.read_text())
        a.start, a.ramp, a.end = doc["start_h"], doc["ramp_h"], doc["end_h"]
        a.pressures = [r["pressure_kPa"] for r in doc["summary"]]
        plot(doc["runs"], doc["summary"], a, a.plot or a.replot.with_suffix(".png"))
        return 0
    if a.end <= a.start + a.ramp:
        ap.error(f"--end ({a.end}) must be after --start + --ramp ({a.start + a.ramp})")
    tmp = None
    if a.out is None:
        tmp = tempfile.TemporaryDirectory(prefix="pressure_study_")
        base = Path(tmp.name)
    else:
        base = a.out
        base.mkdir(parents=True, exist_ok=True)
    todo = [(P, s) for P in a.pressures for s in a.seeds]
    # the slow (high-pressure... and the free) runs first: longest jobs start early
    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=a.jobs) as ex:
        futs = [ex.submit(one_run, P, s, a, base) for P, s in todo]
        runs = []
        for f, (P, s) in zip(futs, todo):
            r = f.result()
            runs.append(r)
            print(f"  {P:5g} kPa seed {s}: rc {r['rc']}, {r.get('cells_end')} cells at {r.get('time_end')} h, "
                  f"rate {r.get('growth_rate_per_h', float('nan')):.4f}/h, {r['wall_s']:.0f} s"
                  + (f"  ({r['error']})" if r.get("error") else ""), flush=True)
    rows = summarise(runs, a.pressures)
    print(f"\n{'P (kPa)':>8} {'held':>6} {'runs':>4} {'rate (1/h)':>14} {'rel.':>5} {'T2 (h)':>7} {'cells':>6} "
          f"{'p cells':>8} {'quiesc.':>7} {'wall s':>7}")

    def f(v, fmt):
        return format(v, fmt) if v is not None else "-"
    for r in rows:
        if not r.get("runs"):
            print(f"{r['pressure_kPa']:8g}  (no completed run)")
            continue
        print(f"{r['pressure_kPa']:8g} {f(r['shell_pressure_kPa'], '6.2f')} {r['runs']:4d} "
              f"{r['growth_rate_per_h']:7.4f}±{r['growth_rate_sd']:.4f} {f(r['relative_rate'], '5.2f')} "
              f"{f(r['doubling_time_h'], '7.1f')} {f(r['cells_end'], '6.1f')} {f(r['mean_cell_pressure_kPa'], '8.2f')} "
              f"{f(r['quiescent_fraction'], '7.2f')} {f(r['wall_s'], '7.0f')}")
    from _benchlib import git_commit
    doc = {"scene": "cluster_pressure", "commit": git_commit(), "start_h": a.start, "ramp_h": a.ramp, "end_h": a.end,
           "overrides": a.set, "total_wall_s": time.perf_counter() - t0, "jobs": a.jobs, "summary": rows, "runs": runs}
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(doc, indent=1))
        print(f"wrote {a.json}")
    if a.plot:
        plot(runs, rows, a, a.plot)
        print(f"wrote {a.plot}")
    if tmp is not None:
        tmp.cleanup()
    return 0 if all(r["rc"] == 0 for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
