"""PNG plots of a run (matplotlib, Agg backend, rank 0 only)."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def force_time_plot(path: Path, time, force, title: str) -> None:
    """Plate force against time (runs whose plates do not move, e.g. growth_plates)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 4.6), dpi=120)
    ax.plot(time, force, "o-", ms=3)
    ax.set_xlabel("time (h)")
    ax.set_ylabel("plate force (nN)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def compression_plot(path: Path, strain, force, radius: float, lam: float, mu: float, title: str,
                     reference: tuple[np.ndarray, np.ndarray] | None = None) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hpccell.analytic import hertz_force

    strain = np.asarray(strain)
    fig, ax = plt.subplots(figsize=(6.4, 4.6), dpi=120)
    ax.plot(strain, force, "o-", ms=3, label="hpccell")
    s = np.linspace(0, max(strain.max(), 1e-3), 200)
    ax.plot(s, hertz_force(s, radius, lam, mu), "--", label="Hertz (small strain)")
    if reference is not None:
        ax.plot(reference[0], reference[1], "s", mfc="none", label="FEBio tet10 reference")
    ax.set_xlabel("relative diameter change Δ/2R")
    ax.set_ylabel("plate force (nN)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def two_cells_plot(path: Path, records, pull_start: float, title: str) -> None:
    """Forces on cell 2 against centre distance (pulling phase) and against time, and the
    maximum contact pressure against time."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    t = np.array([r.time for r in records])
    d = np.array([r.distance for r in records])
    fc = np.array([r.contact for r in records])
    fa = np.array([r.adhesion for r in records])
    p = np.array([r.max_pressure for r in records])
    fig, ax = plt.subplots(1, 3, figsize=(14, 4.2), dpi=110)
    pull = t >= pull_start
    for a, xv, lab in ((ax[0], t, "time (h)"), (ax[1], d, "centre distance (µm)")):
        sel = slice(None) if a is ax[0] else pull
        a.plot(xv[sel], fc[sel], "-", label="contact (pushing apart)")
        a.plot(xv[sel], fa[sel], "-", label="adhesion (pulling together)")
        a.plot(xv[sel], (fc - fa)[sel], "k--", lw=1, label="net")
        a.set_xlabel(lab)
        a.set_ylabel("force on cell 2 (nN)")
        a.grid(alpha=0.3)
    ax[0].axvline(pull_start, color="grey", lw=0.8)
    ax[0].legend(fontsize=8)
    ax[1].set_title("pulling phase")
    ax[2].plot(t, p, "-")
    ax[2].axvline(pull_start, color="grey", lw=0.8)
    ax[2].set_xlabel("time (h)")
    ax[2].set_ylabel("max contact pressure κ_p π (kPa)")
    ax[2].grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def growth_plot(path: Path, time, n_cells, rate: float, distance, pressure, title: str) -> None:
    """Cell count against time (log scale, with the exponential the hazards imply) and
    the cells' mean pressure against their distance from the cluster's centre at the end."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (a, b) = plt.subplots(1, 2, figsize=(10.5, 4.4), dpi=120)
    t = np.asarray(time, float)
    n = np.asarray(n_cells, float)
    a.semilogy(t, n, "o-", ms=2, label="cells")
    if len(t) and rate > 0:
        n0 = n[0] if n[0] > 0 else 1.0
        a.semilogy(t, n0 * np.exp(rate * t), "--", label=f"exp(r t), r = {rate:.3f}/h (hazards)")
    a.set_xlabel("time (h)")
    a.set_ylabel("cells")
    a.grid(alpha=0.3, which="both")
    a.legend()
    b.plot(distance, pressure, "o", ms=3)
    b.set_xlabel("distance from the cluster centre (µm)")
    b.set_ylabel("mean cell pressure (kPa)")
    b.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
