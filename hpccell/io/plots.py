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
