"""Fit (λ, μ) of a mesh level so its compression curve matches a target curve.

As the chapter did for each mesh density: the coarse mesh is stiffer than the continuum,
so each mesh level gets its own constants. The misfit is the relative force error at the
target's strains, Σ ((F(ε_i; λ, μ) − F_i) / F_i)², minimised over (ln λ, ln μ) with
scipy's trust-region least squares (finite-difference Jacobian: each evaluation is one
compression run of the scene, linearly interpolated at the target strains).
Collective: every rank runs the same optimiser on the same reduced forces.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from hpccell.analytic import young_poisson
from hpccell.parallel import on_root
from hpccell.simulation import CompressionRun, StepFailure


def compression_curve(run: CompressionRun, lam: float, mu: float) -> tuple[np.ndarray, np.ndarray]:
    run.reset(lam, mu)
    run.run(writers=False)
    strain = np.array([0.0] + [r.strain for r in run.records])
    force = np.array([0.0] + [r.force for r in run.records])
    return strain, force


def calibrate(scene, comm, strain, force, log=print, out: Path | None = None, target_label: str = "") -> dict:
    strain = np.asarray(strain, dtype=float)
    force = np.asarray(force, dtype=float)
    keep = (strain > 0) & (force > 0)
    if keep.sum() < 2:
        raise ValueError("the target curve needs at least two points with positive strain and force")
    eps_t, f_t = strain[keep], force[keep]
    loading = dataclasses.replace(scene.loading, max_strain=float(eps_t.max()))
    sc = dataclasses.replace(scene, loading=loading)
    run = CompressionRun(sc, comm)
    history = []

    failed = []

    def residual(p):
        lam, mu = np.exp(p)
        try:
            e, f = compression_curve(run, lam, mu)
        except StepFailure as exc:  # this trial (λ, μ) cannot be loaded: a large misfit, not a crash
            failed.append((float(lam), float(mu), str(exc)))
            log(f"  λ = {lam:9.4f}  μ = {mu:8.4f}  run failed: {exc}")
            return np.full(len(eps_t), 10.0)
        r = np.interp(eps_t, e, f) / f_t - 1.0
        history.append((float(lam), float(mu), float(np.sqrt(np.mean(r**2)))))
        log(f"  λ = {lam:9.4f}  μ = {mu:8.4f}  rms relative misfit {history[-1][2]:.5f}")
        return r

    p0 = np.log([sc.material.lam, sc.material.mu])
    fit = least_squares(residual, p0, diff_step=1e-4, xtol=1e-8, ftol=1e-10, max_nfev=60)
    lam, mu = np.exp(fit.x)
    e, f = compression_curve(run, lam, mu)
    run.destroy()
    E, nu = young_poisson(lam, mu)
    result = {
        "scene": sc.scene.name, "surface_level": sc.mesh.surface_level, "layers": sc.mesh.layers,
        "steps": sc.loading.steps, "lambda": float(lam), "mu": float(mu), "E": float(E), "nu": float(nu),
        "rms_rel": float(np.sqrt(np.mean(fit.fun**2))), "max_rel": float(np.abs(fit.fun).max()),
        "evaluations": len(history), "target_strain": eps_t.tolist(), "target_force": f_t.tolist(),
        "fitted_force": np.interp(eps_t, e, f).tolist(), "start": {"lambda": float(np.exp(p0[0])),
                                                                  "mu": float(np.exp(p0[1]))},
        "optimizer": {"status": int(fit.status), "message": str(fit.message), "nfev": int(fit.nfev),
                      "hit_max_nfev": bool(fit.status == 0)},
        "warnings": [], "target_file": target_label,
    }
    if nu > 0.499:
        result["warnings"].append(
            f"ν = {nu:.5f}: the fit ran to the incompressible limit, where the misfit hardly depends on λ; "
            "λ is not determined by this target (the mesh cannot reproduce the target curve's shape)")
    if fit.status == 0:
        result["warnings"].append(f"the optimiser stopped at max_nfev = {fit.nfev} before converging")
    if failed:
        result["warnings"].append(f"{len(failed)} trial run(s) failed and counted as misfit 10: "
                                  + "; ".join(f"λ={a:.4g}, μ={b:.4g}" for a, b, _ in failed[:5]))
    for w in result["warnings"]:
        log(f"warning: {w}")
    if out is not None:
        on_root(comm, _write, out, result, e, f)
    return result


def _write(out: Path, result: dict, e, f) -> None:
    (out / "calibration.json").write_text(json.dumps(result, indent=2) + "\n")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4.4), dpi=120)
    ax.plot(result["target_strain"], result["target_force"], "s", mfc="none", label="target")
    ax.plot(e, f, "-", label=f"fit: λ={result['lambda']:.2f}, μ={result['mu']:.2f} kPa")
    ax.set_xlabel("relative diameter change")
    ax.set_ylabel("force (nN)")
    ax.set_title(f"calibration, s={result['surface_level']}, r={result['layers']}")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "calibration.png")
    plt.close(fig)
