"""The scene kinds: for each, how its run is built, what it writes and how it is plotted.
The CLI (``hpccell run``) has no per-kind code: it builds the run through this registry,
runs it, writes its summary, draws its plot and lists its results. A new kind is a run
class with the step loop's parts (hpccell/stepper.py) and one entry here (its name also
in ``scene.KINDS``, which the scene's validation uses)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from hpccell.parallel import agreed_write


@dataclass(frozen=True)
class Kind:
    """One scene kind."""
    name: str
    #: (scene, comm, out, log, restart) -> the run (collective); restart: a checkpoint path or None
    build: Callable
    #: the result files besides summary.json and scene.toml (the plot's last)
    files: tuple[str, ...]
    #: (run, out) -> None, collective: the run's plot (output.plot), or None
    plot: Callable | None = None
    #: writes checkpoints and restarts from them
    restartable: bool = False

    def results(self, scene) -> str:
        """The closing line's list of what the run wrote."""
        names = list(self.files[:-1] if self.plot else self.files) + ["summary.json"]
        if self.plot and scene.output.plot:
            names.append(self.files[-1])
        if scene.output.every:
            names.append("paraview/cells.xmf")
        return ", ".join(names + ["scene.toml"])


def _compression(scene, comm, out, log, restart):
    from hpccell.simulation import CompressionRun
    return CompressionRun(scene, comm, out, log=log)


def _two_cells(scene, comm, out, log, restart):
    from hpccell.twocells import TwoCellRun
    return TwoCellRun(scene, comm, out, log=log)


def _lattice(scene, comm, out, log, restart):
    from hpccell.lattice import LatticeRun
    return LatticeRun(scene, comm, out, log=log)


def _cluster(scene, comm, out, log, restart):
    from hpccell.growing import GrowingClusterRun
    if restart is not None:
        return GrowingClusterRun.from_checkpoint(scene, comm, restart, out_dir=out, log=log)
    return GrowingClusterRun(scene, comm, out, log=log)


def _draw_compression(run, out: Path) -> None:
    from hpccell.io.plots import compression_plot, force_time_plot
    sc = run.scene
    if sc.loading.max_strain == 0.0:
        force_time_plot(out / "compression.png", [0.0] + [r.time for r in run.records],
                        [0.0] + [r.force for r in run.records], f"{sc.scene.name}: plate force")
        return
    from hpccell.cli import reference_curve
    ref = reference_curve() if sc.cell.aspect == (1.0, 1.0, 1.0) else None
    compression_plot(out / "compression.png", [0.0] + [r.strain for r in run.records],
                     [0.0] + [r.force for r in run.records], run.R, sc.material.lam, sc.material.mu,
                     f"{sc.scene.name}: s={sc.mesh.surface_level}, r={sc.mesh.layers} "
                     f"({run.quality.n_nodes} nodes), λ={sc.material.lam:g}, μ={sc.material.mu:g} kPa",
                     reference=ref if abs(sc.cell.volume - 2520.0) < 1e-9 else None)


def _draw_growth(run, out: Path, stats) -> None:
    from hpccell.io.plots import growth_plot
    rows = run.series_rows
    growth_plot(out / "growth.png", [0.0] + [r[0] for r in rows],
                [run.scene.cluster.initial_cells] + [r[1] for r in rows], run.rates.growth_rate(), stats[5], stats[4],
                f"{run.scene.scene.name}: {rows[-1][1]} cells at t = {rows[-1][0]:g} h, {run.comm.size} rank(s)")


def _draw_two_cells(run, out: Path) -> None:
    from hpccell.io.plots import two_cells_plot
    two_cells_plot(out / "two_cells.png", run.records, run.scene.pulling.start, run.scene.scene.name)


def _plot_loading(run, out: Path) -> None:
    if run.records:
        two = run.scene.scene.kind == "two_cells"
        path = out / ("two_cells.png" if two else "compression.png")
        agreed_write(run.comm, lambda: (_draw_two_cells if two else _draw_compression)(run, out), path, "plot")


def _plot_cluster(run, out: Path) -> None:
    _, cell_p = run.pressures()
    from hpccell.population import cluster_stats
    stats = cluster_stats(run.comm, run.store, cell_p)  # collective
    if run.series_rows:
        agreed_write(run.comm, lambda: _draw_growth(run, out, stats), out / "growth.png", "plot")


KINDS: dict[str, Kind] = {k.name: k for k in (
    Kind("compression", _compression, ("compression.csv", "steps.csv", "compression.png"), _plot_loading),
    Kind("two_cells", _two_cells, ("two_cells.csv", "two_cells.png"), _plot_loading),
    Kind("lattice", _lattice, ("lattice.csv",)),
    Kind("cluster", _cluster, ("series.csv", "lineage.csv", "growth.png"), _plot_cluster, restartable=True),
)}


def kind_of(scene) -> Kind:
    return KINDS[scene.scene.kind]
