"""The scene kinds: for each, how its run is built, what it writes and how it is plotted.
The CLI (``hpccell run``) has no per-kind code: it builds the run through this registry,
runs it, writes its summary, draws its plot and lists its results. A new kind is a run
class with the step loop's parts (hpccell/stepper.py) and one entry here (its name also
in ``scene.KINDS``, which the scene's validation uses)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from hpccell.parallel import on_root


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
    return GrowingClusterRun(scene, comm, out, log=log, restart=restart)


def _plot_loading(run, out: Path) -> None:
    if not run.records:
        return
    from hpccell import cli
    on_root(run.comm, cli._plot_two_cells if run.scene.scene.kind == "two_cells" else cli._plot_compression,
            run, out)


def _plot_cluster(run, out: Path) -> None:
    from hpccell import cli
    _, cell_p = run.pressures()
    stats = run.cluster_stats(cell_p)  # collective
    if run.series_rows:
        on_root(run.comm, cli._plot_growth, run, out, stats)


KINDS: dict[str, Kind] = {k.name: k for k in (
    Kind("compression", _compression, ("compression.csv", "steps.csv", "compression.png"), _plot_loading),
    Kind("two_cells", _two_cells, ("two_cells.csv", "two_cells.png"), _plot_loading),
    Kind("lattice", _lattice, ("lattice.csv",)),
    Kind("cluster", _cluster, ("series.csv", "lineage.csv", "growth.png"), _plot_cluster, restartable=True),
)}


def kind_of(scene) -> Kind:
    return KINDS[scene.scene.kind]
