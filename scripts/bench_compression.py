#!/usr/bin/env python3
"""Run time against accuracy of the compression test, over mesh levels and step counts.

Runs the built-in ``compression`` scene in-process on one rank
(``CompressionRun(load_scene("compression", overrides), MPI.COMM_SELF)``, no writers) for
every mesh level (s, r) and every step count, all to ``--max-strain``. One tiny run is
done first so that numba's JIT / cache load is not in any timing. For each run:

* wall time (``time.perf_counter`` around ``run.run()``; mesh generation, assembly set-up
  and PETSc object creation are outside it), nodes, tets, mean surface edge h, Newton
  iterations, step cuts, the largest plate penetration;
* the force at each report strain (``--strains``, default 20 % and 40 %; every one must
  be a load step of every step count, which the script checks), its relative error
  against the FEBio tet10 reference curve (``hpccell.cli.reference_curve()``) and
  against a Richardson extrapolation of the three finest meshes at the largest step
  count (finest by h; levels sharing a surface level share h, and of those the one with
  the most layers is used): the observed order p solves (F₁ − F₂)/(F₂ − F₃) = (h₁ᵖ − h₂ᵖ)/(h₂ᵖ − h₃ᵖ)
  (1 coarsest, 3 finest; h = ``run.h``) and F∞ = F₃ + (F₃ − F₂)/((h₂/h₃)ᵖ − 1). It is
  reported only when p is positive and finite; the JSON says why otherwise;
* the whole force curve and F/F_Hertz at every step (``hpccell.analytic.hertz_force``).

Output: a table on stdout, ``--json FILE`` (everything above plus the commands and the
machine), ``--png FILE`` (wall time, log x, against |error vs reference|, log y, one panel
per report strain; markers per mesh level, lines per step count; FEBio's fine linear-tet
run, ``--febio SECONDS ERROR``, marked on the panel of its strain) and ``--target-csv
FILE`` (the curve of the finest mesh at the largest step count, columns
relative_diameter_change,force_nN: a calibration target for ``hpccell calibrate``).
``--set section.key=value`` overrides every run's scene (penalty, drag, pole refinement).
``--from-json A.json B.json ...`` runs nothing and redoes table, Richardson, chart and
JSON from earlier results (e.g. to put the slow fine meshes, run once, beside the
default sweep); ``--richardson-levels`` / ``--richardson-steps`` pick the extrapolation's
three levels and step count.
Units: µm, kPa, nN, s (wall time). One rank, and one BLAS/OpenMP thread unless
OMP_NUM_THREADS / OPENBLAS_NUM_THREADS / MKL_NUM_THREADS are set (the JSON records them
and the load average at start and end: timings on a shared machine are only as good as
its load).

    .venv/bin/python scripts/bench_compression.py --json docs/data/bench_compression.json \\
        --png docs/img/bench_compression.png
    .venv/bin/python scripts/bench_compression.py --levels 1,1 2,2 3,4 4,8 --steps 4 8 16 --fine
    .venv/bin/python scripts/bench_compression.py --levels 3,4 --steps 8 --set plates.penalty_factor=300
    .venv/bin/python scripts/bench_compression.py --levels 4,8 --steps 10 --max-strain 0.5 \\
        --target-csv docs/data/calibration_target_fine.csv
    .venv/bin/python scripts/bench_compression.py --from-json docs/data/bench_compression.json \\
        docs/data/bench_compression_fine.json --richardson-levels 3,4 4,8 5,12 --richardson-steps 4 \\
        --png docs/img/bench_compression_all.png
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

# one core, as FEBio's comparison run: one BLAS/OpenMP thread unless the caller says otherwise
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import petsc4py  # noqa: E402

petsc4py.init(sys.argv[:1])

import numpy as np  # noqa: E402
from mpi4py import MPI  # noqa: E402
from scipy.optimize import brentq  # noqa: E402

from _benchlib import machine  # noqa: E402
from hpccell.analytic import hertz_force  # noqa: E402
from hpccell.cli import reference_curve  # noqa: E402
from hpccell.scene import load_scene  # noqa: E402
from hpccell.simulation import CompressionRun, StepFailure  # noqa: E402

DEFAULT_LEVELS = [(1, 1), (2, 2), (3, 4), (4, 8)]
FINE_LEVELS = [(4, 12), (5, 12)]


def parse_level(text: str) -> tuple[int, int]:
    try:
        s, r = text.split(",")
        return int(s), int(r)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected S,R (e.g. 3,4), got {text!r}") from None


def git_state() -> dict | None:
    """Commit, modified tracked files and a hash of their diff, taken when the runs start."""
    try:
        here = Path(__file__).resolve().parent.parent

        def git(*a):
            return subprocess.run(["git", "-C", str(here), *a], capture_output=True, text=True, timeout=10)

        head = git("rev-parse", "--short", "HEAD")
        if head.returncode != 0:
            return None
        modified = git("diff", "--name-only", "HEAD").stdout.split()
        diff = git("diff", "HEAD").stdout
        return {"commit": head.stdout.strip() + ("+dirty" if modified else ""), "modified": modified,
                "diff_sha1": hashlib.sha1(diff.encode()).hexdigest() if modified else None}
    except Exception:  # noqa: BLE001 - metadata only
        return None


def step_index(strain: float, max_strain: float, steps: int) -> int | None:
    """1-based load step at ``strain`` or None when no step lands on it."""
    k = strain / max_strain * steps
    kr = round(k)
    return kr if abs(k - kr) < 1e-9 and 1 <= kr <= steps else None


def one_run(overrides: list[str]) -> dict:
    scene = load_scene("compression", overrides)
    run = CompressionRun(scene, MPI.COMM_SELF)
    failure = None
    t0 = time.perf_counter()
    try:
        run.run(writers=False)
    except StepFailure as exc:
        failure = str(exc)
    wall = time.perf_counter() - t0
    recs = run.records
    lam, mu = scene.material.lam, scene.material.mu
    strain = np.array([r.strain for r in recs])
    force = np.array([r.force for r in recs])
    out = {
        "overrides": overrides,
        "nodes": run.quality.n_nodes, "tets": run.quality.n_tets, "h_um": run.h, "radius_um": run.R,
        "kappa_kPa_per_um": run.kappa, "lambda": lam, "mu": mu,
        "wall_s": wall, "newton_its": int(sum(r.newton_its for r in recs)),
        "linear_its": int(sum(r.linear_its for r in recs)),
        "step_cuts": int(sum(r.cuts for r in recs)),
        "max_penetration_um": max((r.penetration for r in recs), default=0.0),
        "failed": failure,
        "curve": {"strain": strain.tolist(), "force_nN": force.tolist(),
                  "force_bottom_nN": [r.force_bottom for r in recs],
                  "penetration_um": [r.penetration for r in recs],
                  "newton_its": [r.newton_its for r in recs], "min_J": [r.min_J for r in recs],
                  "wall_s": [r.wall for r in recs],
                  "F_over_F_hertz": (force / hertz_force(strain, run.R, lam, mu)).tolist() if len(recs) else []},
    }
    run.destroy()
    return out


def observed_order(h, F) -> tuple[float | None, str]:
    """Order p from three (h, F), coarsest first; (None, why) when there is none > 0."""
    (h1, h2, h3), (F1, F2, F3) = h, F
    if not (h1 > h2 > h3 > 0):
        return None, f"mesh sizes not strictly decreasing: h = {h1:.4g}, {h2:.4g}, {h3:.4g}"
    d12, d23 = F1 - F2, F2 - F3
    if d23 == 0 or d12 / d23 <= 0:
        return None, (f"not monotone in h (F = {F1:.6g}, {F2:.6g}, {F3:.6g} nN): differences "
                      f"{d12:.4g} and {d23:.4g} change sign; no positive order")
    D = d12 / d23

    def g(p):
        return (h1**p - h2**p) / (h2**p - h3**p) - D

    lo = math.log(h1 / h2) / math.log(h2 / h3)  # the ratio's limit as p -> 0+
    if D <= lo:
        return None, f"difference ratio {D:.4g} <= {lo:.4g} (its p -> 0 limit): observed order <= 0"
    hi = 1.0
    while g(hi) < 0:
        hi *= 2
        if hi > 64:
            return None, f"difference ratio {D:.4g} needs an order above 64"
    return brentq(g, 1e-9, hi, xtol=1e-12), ""


def richardson(runs: list[dict], strains, steps_max: int, levels=None) -> dict:
    done = [r for r in runs if r["steps"] == steps_max and not r["failed"]]
    out = {"steps": steps_max}
    if levels:
        pick = {(r["s"], r["r"]): r for r in done}
        missing = [lv for lv in levels if tuple(lv) not in pick]
        if missing:
            out["available"] = False
            out["why"] = f"no finished run of s,r = {missing} at {steps_max} steps"
            return out
        three = sorted((pick[tuple(lv)] for lv in levels), key=lambda r: -r["h_um"])
        out["chosen"] = "given (--richardson-levels)"
    else:
        # levels of one surface level share h: keep the one with the most nodes (most layers)
        by_h = {}
        for r in done:
            k = round(r["h_um"], 9)
            if k not in by_h or r["nodes"] > by_h[k]["nodes"]:
                by_h[k] = r
        fin = sorted(by_h.values(), key=lambda r: -r["h_um"])
        if len(fin) < 3:
            out["available"] = False
            out["why"] = f"needs three mesh levels at {steps_max} steps, have {len(fin)}"
            return out
        three = fin[-3:]
        out["chosen"] = "the three finest h"
    out["levels"] = [[r["s"], r["r"]] for r in three]
    out["h_um"] = [r["h_um"] for r in three]
    per = {}
    for e in strains:
        key = f"{e:g}"
        F = [r["force_at"][key] for r in three]
        p, why = observed_order(out["h_um"], F)
        item = {"F_nN": F}
        if p is None or not math.isfinite(p) or p <= 0:
            item.update(available=False, why=why or f"observed order {p} not positive and finite")
        else:
            h2, h3 = out["h_um"][1], out["h_um"][2]
            finf = F[2] + (F[2] - F[1]) / ((h2 / h3) ** p - 1.0)
            item.update(available=True, p=p, F_inf_nN=finf)
        per[key] = item
    out["at"] = per
    return out


def plot(path: Path, data: dict, febio) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    strains = data["strains"]
    runs = [r for r in data["runs"] if not r["failed"]]
    levels = sorted({(r["s"], r["r"]) for r in runs}, key=lambda sr: min(x["nodes"] for x in runs
                                                                        if (x["s"], x["r"]) == sr))
    steps = sorted({r["steps"] for r in runs})
    markers = "osD^vP*Xh"
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig, axes = plt.subplots(1, len(strains), figsize=(5.6 * len(strains), 4.6), dpi=120, squeeze=False)
    for ax, e in zip(axes[0], strains):
        key = f"{e:g}"
        for j, n in enumerate(steps):
            sel = sorted((r for r in runs if r["steps"] == n), key=lambda r: r["nodes"])
            w = [r["wall_s"] for r in sel]
            err = [100 * abs(r["err_ref"][key]) for r in sel]
            ax.plot(w, err, "-", color=colors[j % len(colors)], alpha=0.7, label=f"{n} steps")
            for r in sel:
                i = levels.index((r["s"], r["r"]))
                ax.plot(r["wall_s"], 100 * abs(r["err_ref"][key]), markers[i % len(markers)],
                        color=colors[j % len(colors)], ms=7, mfc="none" if j else None)
        for i, (s, r) in enumerate(levels):
            nodes = next(x["nodes"] for x in runs if (x["s"], x["r"]) == (s, r))
            ax.plot([], [], markers[i % len(markers)], color="0.3", mfc="none", label=f"s={s} r={r} ({nodes} nodes)")
        if febio is not None and abs(febio[2] - e) < 1e-12:
            ax.plot([febio[0]], [100 * febio[1]], "*", color="k", ms=14,
                    label=f"FEBio linear tets, 1 core ({febio[0]:g} s, {100 * febio[1]:g} %)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("wall time of the whole run (s, one core)")
        ax.set_ylabel(f"|force error| at {100 * e:g} % vs FEBio tet10 reference (%)")
        ax.yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.yaxis.set_minor_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.set_title(f"Δ/2R = {100 * e:g} %")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.suptitle(f"compression test to {100 * data['max_strain']:g} %: run time against error", fontsize=11)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--levels", nargs="+", type=parse_level, default=None, metavar="S,R",
                    help=f"mesh levels (default: {' '.join(f'{s},{r}' for s, r in DEFAULT_LEVELS)})")
    ap.add_argument("--fine", action="store_true",
                    help=f"also {' '.join(f'{s},{r}' for s, r in FINE_LEVELS)} (tens of thousands of nodes: minutes)")
    ap.add_argument("--steps", nargs="+", type=int, default=[4, 8, 16], help="load step counts")
    ap.add_argument("--max-strain", type=float, default=0.4, help="final relative diameter change")
    ap.add_argument("--strains", nargs="+", type=float, default=[0.2, 0.4],
                    help="report strains; each must be a load step of every step count")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="scene override applied to every run")
    ap.add_argument("--febio", nargs=3, type=float, default=[136.0, 0.019, 0.4], metavar=("SECONDS", "ERROR", "STRAIN"),
                    help="FEBio's point for the chart: wall time, relative error, its strain "
                         "(default: the project brief's fine linear-tet run, 136 s, 1.9 %% at 40 %%)")
    ap.add_argument("--richardson-levels", nargs=3, type=parse_level, metavar="S,R",
                    help="the three levels to extrapolate from (default: the three finest h)")
    ap.add_argument("--richardson-steps", type=int, help="their step count (default: the largest)")
    ap.add_argument("--from-json", nargs="+", metavar="FILE",
                    help="run nothing: table, Richardson, chart and JSON from the runs in these earlier "
                         "--json files (same max strain, report strains and --set; the first file's run "
                         "of a repeated (s, r, steps) is kept)")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--png", help="write the time-error chart here")
    ap.add_argument("--target-csv", help="write the finest mesh's curve at the largest step count here")
    args = ap.parse_args(argv)

    sources = []
    if args.from_json:
        loaded = []
        for f in args.from_json:
            d = json.loads(Path(f).read_text())
            got = (d["max_strain"], d["strains"], d["overrides"])
            if loaded and got != loaded[0][1]:
                ap.error(f"{f}: max strain, strains or --set {got} differ from {args.from_json[0]}'s {loaded[0][1]}")
            loaded.append((d, got))
            sources.append({"file": f, "meta": d["meta"], "warmup_s": d.get("warmup_s")})
        args.max_strain, args.strains, args.overrides = loaded[0][1]
        old_runs, seen = [], set()
        for d, _ in loaded:
            for r in d["runs"]:
                if (r["s"], r["r"], r["steps"]) not in seen:
                    seen.add((r["s"], r["r"], r["steps"]))
                    old_runs.append(r)
        old_runs.sort(key=lambda r: (r["nodes"], r["steps"]))
        levels = list(dict.fromkeys((r["s"], r["r"]) for r in old_runs))
        steps = sorted({r["steps"] for r in old_runs})
    else:
        levels = list(args.levels or DEFAULT_LEVELS)
        if args.fine:
            levels += [lv for lv in FINE_LEVELS if lv not in levels]
        steps = sorted(set(args.steps))
    for e in args.strains:
        for n in steps:
            if step_index(e, args.max_strain, n) is None:
                ap.error(f"strain {e:g} is not a load step of {n} steps to {args.max_strain:g} "
                         f"(steps land on multiples of {args.max_strain / n:g})")
    ref_e, ref_f = reference_curve()
    ref = {}
    for e in args.strains:
        ref[f"{e:g}"] = float(np.interp(e, ref_e, ref_f)) if ref_e.min() <= e <= ref_e.max() else None

    state = git_state()
    load_start = os.getloadavg()
    import hpccell
    if args.from_json:
        warm = None
        runs = old_runs
    else:
        # numba JIT / cache load, outside every timing
        t0 = time.perf_counter()
        one_run(["mesh.surface_level=1", "mesh.layers=1", "loading.steps=1", "loading.max_strain=0.05"])
        warm = time.perf_counter() - t0
        print(f"warm-up run (JIT / cache load): {warm:.2f} s")
        runs = []
    for s, r in ([] if args.from_json else levels):
        for n in steps:
            ov = [f"mesh.surface_level={s}", f"mesh.layers={r}", f"loading.steps={n}",
                  f"loading.max_strain={args.max_strain!r}"] + list(args.overrides)
            res = one_run(ov)
            res.update(s=s, r=r, steps=n)
            res["force_at"] = {}
            for e in args.strains:
                k = step_index(e, args.max_strain, n)
                c = res["curve"]
                ok = len(c["strain"]) >= k and abs(c["strain"][k - 1] - e) < 1e-9
                res["force_at"][f"{e:g}"] = c["force_nN"][k - 1] if ok else None
            res["err_ref"] = {key: (f / ref[key] - 1.0 if f is not None and ref[key] else None)
                              for key, f in res["force_at"].items()}
            runs.append(res)
            fs = "  ".join(f"F({key})={f:9.3f}" if f is not None else f"F({key})=   failed"
                           for key, f in res["force_at"].items())
            print(f"s={s} r={r:2d} steps={n:3d}: {res['nodes']:6d} nodes  {res['wall_s']:8.2f} s  "
                  f"its={res['newton_its']:4d}  {fs}" + (f"  FAILED: {res['failed']}" if res["failed"] else ""),
                  flush=True)

    rich = richardson(runs, args.strains, args.richardson_steps or steps[-1], args.richardson_levels)
    for res in runs:
        res["err_richardson"] = {}
        for key, f in res["force_at"].items():
            it = rich.get("at", {}).get(key, {})
            res["err_richardson"][key] = (f / it["F_inf_nN"] - 1.0) if f is not None and it.get("available") else None

    # table
    keys = [f"{e:g}" for e in args.strains]
    head = (f"{'s':>2} {'r':>3} {'nodes':>6} {'tets':>7} {'h µm':>6} {'steps':>5} {'wall s':>8} {'its':>5} "
            + " ".join(f"{'F'+k+' nN':>10} {'ref %':>7} {'Rich %':>7}" for k in keys))
    print()
    print(head)
    print("-" * len(head))

    def pct(v):
        return f"{100 * v:7.2f}" if v is not None else f"{'-':>7}"

    for res in runs:
        cols = " ".join(f"{res['force_at'][k]:10.3f} {pct(res['err_ref'][k])} {pct(res['err_richardson'][k])}"
                        if res["force_at"][k] is not None else f"{'failed':>10} {'-':>7} {'-':>7}" for k in keys)
        print(f"{res['s']:2d} {res['r']:3d} {res['nodes']:6d} {res['tets']:7d} {res['h_um']:6.3f} {res['steps']:5d} "
              f"{res['wall_s']:8.2f} {res['newton_its']:5d} {cols}")
    print()
    print("reference (FEBio tet10): " + ", ".join(f"F({k}) = {v} nN" for k, v in ref.items()))
    if not rich.get("available", True):
        print(f"Richardson: not available ({rich['why']})")
    else:
        for k, it in rich["at"].items():
            if it["available"]:
                print(f"Richardson at {k} from s,r = {rich['levels']} ({rich['steps']} steps): p = {it['p']:.3f}, "
                      f"F_inf = {it['F_inf_nN']:.3f} nN"
                      + (f" ({100 * (it['F_inf_nN'] / ref[k] - 1):+.2f} % vs reference)" if ref[k] else ""))
            else:
                print(f"Richardson at {k}: not available ({it['why']})")

    data = {
        "max_strain": args.max_strain, "strains": args.strains, "steps": steps,
        "levels": [list(lv) for lv in levels], "overrides": args.overrides,
        "reference_force_nN": ref, "reference": "hpccell.cli.reference_curve() (FEBio 4.11, tet10)",
        "richardson": rich, "febio_point": {"wall_s": args.febio[0], "rel_error": args.febio[1],
                                            "strain": args.febio[2],
                                            "what": "FEBio fine linear-tet mesh on one core (project brief)"},
        "warmup_s": warm, "from_json": sources or None, "runs": runs,
        "meta": {**machine(load_start), "git_at_start": state,
                 "hpccell": str(Path(hpccell.__file__).resolve().parent)},
    }
    if args.json:
        p = Path(args.json)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(data, indent=2) + "\n")
        print(f"wrote {p}")
    if args.png:
        p = Path(args.png)
        p.parent.mkdir(parents=True, exist_ok=True)
        plot(p, data, args.febio)
        print(f"wrote {p}")
    if args.target_csv:
        ok = [r for r in runs if r["steps"] == steps[-1] and not r["failed"]]
        if not ok:
            print("no finished run for --target-csv", file=sys.stderr)
            return 1
        best = min(ok, key=lambda r: r["h_um"])
        p = Path(args.target_csv)
        p.parent.mkdir(parents=True, exist_ok=True)
        lines = ["relative_diameter_change,force_nN"]
        lines += [f"{e:.6g},{f:.10g}" for e, f in zip(best["curve"]["strain"], best["curve"]["force_nN"])]
        p.write_text("\n".join(lines) + "\n")
        print(f"wrote {p} (s={best['s']} r={best['r']}, {best['steps']} steps, λ={best['lambda']:g}, μ={best['mu']:g})")
    return 1 if any(r["failed"] for r in runs) else 0


if __name__ == "__main__":
    sys.exit(main())
