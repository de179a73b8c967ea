"""The cluster scene from the command line, one rank: a few divisions, the outputs and a
consistent lineage."""
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hpccell.growth_outputs import SERIES_COLUMNS

ROOT = Path(__file__).resolve().parents[1]


def test_cli_cluster_run_divides_and_writes_its_outputs(tmp_path):
    out = tmp_path / "clu"
    r = subprocess.run([sys.executable, "-m", "hpccell.cli", "run", "cluster", "--out", str(out),
                        "--set", "time.end=10", "--set", "cluster.initial_cells=2", "--set", "lifecycle.min_age=3",
                        "--set", "growth.duration=3", "--set", "output.every=5"],
                       capture_output=True, text=True, timeout=300, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 0, r.stderr
    assert "ETA" in r.stderr  # the progress line
    rows = list(csv.DictReader((out / "series.csv").open()))
    assert tuple(rows[0]) == SERIES_COLUMNS
    n = [int(row["n_cells"]) for row in rows]
    divisions = [int(row["n_divisions"]) for row in rows]
    assert n[-1] > 2 and n[-1] == 2 + divisions[-1]  # no deaths: each division adds a cell
    assert float(rows[-1]["time"]) == 10.0
    lineage = {int(row["id"]): row for row in csv.DictReader((out / "lineage.csv").open())}
    assert len(lineage) == 2 + 2 * divisions[-1]
    for i, row in lineage.items():
        parent = int(row["parent"])
        if parent < 0:
            assert i < 2 and float(row["birth_time"]) == 0.0
        else:
            assert parent in lineage and parent < i  # daughters get ids after their mothers
            assert float(row["birth_time"]) > float(lineage[parent]["birth_time"])
    s = json.loads((out / "summary.json").read_text())
    assert s["cells"] == n[-1] and s["divisions"] == divisions[-1]
    assert (out / "growth.png").stat().st_size > 10_000 and (out / "paraview" / "cells.xmf").exists()


def test_a_confining_shell_stops_growth_through_quiescence():
    from mpi4py import MPI

    from hpccell.growing import GrowingClusterRun
    from hpccell.scene import load_scene
    # the local solves hold no shell term: off for both, the same solver either way
    base = ["time.end=20", "cluster.initial_cells=2", "lifecycle.min_age=5", "growth.duration=5",
            "lifecycle.quiescence_pressure=0.3", "output.every=0", "contact.local_solves=0"]
    out = {}
    for label, extra in (("free", []), ("shell", ["confinement.shell_radius=6"])):
        run = GrowingClusterRun(load_scene("cluster", base + extra), MPI.COMM_SELF)
        try:
            run.run(writers=False)
            out[label] = (run.n_cells_total, run.series_rows[-1][4], run.shell_pressure(),
                          run.series_rows[-1][7])
        finally:
            run.destroy()
    (n_free, q_free, _, p_free), (n_shell, q_shell, p_on_shell, p_max) = out["free"], out["shell"]
    assert q_free == 0 and p_free < 0.3  # free cells: no pressure to speak of, all growing
    assert p_on_shell > 0.1 and p_max > 0.3  # the shell presses back ...
    assert q_shell >= n_shell // 2 and n_shell < n_free  # ... and growth stops: cells quiescent


def test_apoptotic_bodies_shrink_then_go():
    """lifecycle.apoptosis_duration > 0: a cell that dies stays as a body whose growth
    stretch falls geometrically, g = v^(age / 3D), and is removed D hours after its death."""
    import numpy as np
    from mpi4py import MPI

    from hpccell import lifecycle as lc
    from hpccell import mesh as meshmod
    from hpccell.growing import GrowingClusterRun
    from hpccell.scene import load_scene
    D, v = 2.0, 0.25
    run = GrowingClusterRun(load_scene("cluster", [
        "time.end=5", "cluster.initial_cells=4", "lifecycle.min_age=100", "growth.law=none",
        "lifecycle.death_rate=0.3", f"lifecycle.apoptosis_duration={D}", f"lifecycle.apoptosis_volume={v}",
        "output.every=0"]), MPI.COMM_SELF)
    try:
        run.run(writers=False)
        deaths = {i: t for (_, t, kind, i, _) in run.pop.events if kind == "death"}
        removals = {i: t for (_, t, kind, i, _) in run.pop.events if kind == "removal"}
        assert deaths and removals  # the seed's history has both
        for i, t in removals.items():
            assert t == pytest.approx(deaths[i] + D)
        st = run.store
        assert run.n_cells_total == 4 - len(removals) and run.pop.n_deaths == len(deaths)
        dying = np.flatnonzero(st.phase == lc.DEAD)
        assert len(dying) == len(deaths) - len(removals) > 0
        V0 = np.bincount(st.cell_of_tet(), weights=meshmod.tet_volumes(st.X, st.tets))
        V = np.bincount(st.cell_of_tet(), weights=meshmod.tet_volumes(st.x, st.tets))
        for c in dying:
            assert st.g[c] == pytest.approx(v ** (st.age[c] / (3 * D)), rel=1e-12)
            assert st.age[c] > 0 and V[c] < V0[c] * st.g[c] ** 3 * 1.05  # it follows its shrinking rest size
        alive = st.phase != lc.DEAD
        assert np.all(st.g[alive] == 1.0)
    finally:
        run.destroy()


def test_watched_solves_refresh_the_lists_on_the_way_and_reach_the_same_cluster():
    """contact.watch_stops: a solve that sees a node leave the skin stops, the lists are
    rebuilt at its iterate and it goes on from there. The same scene with and without it:
    the watch stops at least once, re-solves after convergence less often, and ends with
    the same cells at the same places within the solver tolerance's reach (both are
    equilibria of the same energy at every step)."""
    import numpy as np
    from mpi4py import MPI

    from hpccell.growing import GrowingClusterRun
    from hpccell.scene import load_scene
    base = ["time.end=14", "cluster.initial_cells=2", "lifecycle.min_age=5", "growth.duration=5", "output.every=0"]
    out = {}
    for stops in (0, 3):
        run = GrowingClusterRun(load_scene("cluster", base + [f"contact.watch_stops={stops}"]), MPI.COMM_SELF)
        try:
            run.run(writers=False)
            st = run.store
            centres = {int(i): st.x[st.node_ptr[c]:st.node_ptr[c + 1]].mean(axis=0) for c, i in enumerate(st.ids)}
            out[stops] = (run.watch_stops, run.skin_resolves, centres)
        finally:
            run.destroy()
    (w0, r0, c0), (w3, r3, c3) = out[0], out[3]
    assert w0 == 0 and w3 > 0 and r3 < r0
    assert sorted(c0) == sorted(c3) and len(c0) >= 4
    assert max(np.linalg.norm(c0[i] - c3[i]) for i in c0) < 1e-3  # µm


def test_watch_below_gates_the_watch_by_the_residual_norm():
    """contact.watch_below: the watch checks the lists only once the solve's residual norm
    is below it. Above every norm a solve reaches (1e9 nN) it is the plain watch, stop
    for stop and bit for bit; below every norm (1e-12 nN, under the 1e-5 nN tolerance) it
    never checks, and the run is the one without a watch, bit for bit; at 1 nN (the
    cluster scenes') it stops, and re-solves after convergence no more often than that."""
    import numpy as np
    from mpi4py import MPI

    from hpccell.growing import GrowingClusterRun
    from hpccell.scene import load_scene
    base = ["time.end=14", "cluster.initial_cells=2", "lifecycle.min_age=5", "growth.duration=5", "output.every=0",
            "contact.local_solves=0"]
    out = {}
    for label, sets in (("none", ["contact.watch_stops=0"]),
                        ("plain", ["contact.watch_stops=3", "contact.watch_below=0"]),
                        ("high", ["contact.watch_stops=3", "contact.watch_below=1e9"]),
                        ("low", ["contact.watch_stops=3", "contact.watch_below=1e-12"]),
                        ("default", ["contact.watch_stops=1", "contact.watch_below=1"])):
        run = GrowingClusterRun(load_scene("cluster", base + sets), MPI.COMM_SELF)
        try:
            run.run(writers=False)
            out[label] = (run.watch_stops, run.skin_resolves, run.store.x.copy(), [r[8] for r in run.series_rows])
        finally:
            run.destroy()
    assert out["plain"][0] > 0 and out["none"][0] == 0
    assert out["high"][:2] == out["plain"][:2] and np.array_equal(out["high"][2], out["plain"][2])
    assert out["low"][:2] == out["none"][:2] and np.array_equal(out["low"][2], out["none"][2])
    assert out["low"][3] == out["none"][3]
    assert out["default"][0] > 0 and out["default"][1] <= out["none"][1]


def test_steps_split_the_time_to_the_next_tick_evenly():
    """A Δt that does not divide the decision interval (0.375 h of 0.5 h) takes each
    interval in equal steps, 0.25 + 0.25 h, not 0.375 h and a 0.125 h remainder (a short
    step costs nearly the Newton iterations of a whole one); the steps end on the ticks."""
    import numpy as np
    from mpi4py import MPI

    from hpccell.growing import GrowingClusterRun
    from hpccell.scene import load_scene
    run = GrowingClusterRun(load_scene("cluster", ["time.end=3", "time.dt=0.375", "time.grow=1.01",
                                                   "output.every=0"]), MPI.COMM_SELF)
    try:
        run.run(writers=False)
        steps = [s[1] for s in run.step_stats if s[2]]
    finally:
        run.destroy()
    ticks, t = {}, 0.0
    for h in steps:
        ticks.setdefault(int(np.floor(t / 0.5 + 1e-9)), []).append(h)
        t += h
    assert sorted(ticks) == list(range(6)) and abs(t - 3.0) < 1e-12
    for hs in ticks.values():
        assert abs(sum(hs) - 0.5) < 1e-12 and max(hs) - min(hs) < 1e-12
    assert max(len(hs) for hs in ticks.values()) == 2


def test_a_cluster_that_never_divides_runs_and_says_so(tmp_path):
    """division_rate = 0 (cells that grow but never divide, e.g. a confinement study of a
    fixed number of cells): the run starts, logs "no divisions" instead of a doubling
    time, and its summary has no doubling time (it was a traceback from the Euler-Lotka
    root finder)."""
    out = tmp_path / "nodiv"
    r = subprocess.run([sys.executable, "-m", "hpccell.cli", "run", "cluster", "--out", str(out),
                        "--set", "lifecycle.division_rate=0", "--set", "time.end=2", "--set", "cluster.initial_cells=2",
                        "--set", "output.every=0"], capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "no divisions (division_rate = 0)" in r.stdout + r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["implied_doubling_time_h"] is None and s["divisions"] == 0 and s["cells"] == 2


def test_step_driven_by_hand_gives_the_states_of_run():
    """``step()`` is the run loop's unit: a test that calls it by hand (start, step until
    done, finish) sees the same series, events and positions as ``run()``, bit for bit;
    each report says where the step ended, whether a tick ended it, and its row."""
    import numpy as np
    from mpi4py import MPI

    from hpccell.growing import GrowingClusterRun
    from hpccell.scene import load_scene
    sets = ["time.end=12", "cluster.initial_cells=2", "lifecycle.min_age=4", "growth.duration=4", "output.every=0",
            "time.dt=0.375"]
    whole = GrowingClusterRun(load_scene("cluster", sets), MPI.COMM_SELF)
    try:
        events = whole.run(writers=False)
        ref = (list(whole.series_rows), list(events), whole.store.x.copy())
    finally:
        whole.destroy()
    run = GrowingClusterRun(load_scene("cluster", sets), MPI.COMM_SELF)
    try:
        run.start(writers=False)
        reports = []
        while not run.done:
            reports.append(run.step())
        run.finish()
        assert [r.row[:9] for r in reports] == [r[:9] for r in ref[0]]  # all but the wall time
        assert run.pop.events == ref[1] and len(ref[1]) > 0  # it divided
        assert np.array_equal(run.store.x, ref[2])
        assert [r.step for r in reports] == list(range(1, len(reports) + 1))
        assert reports[-1].t == 12.0
        interval = run.scene.lifecycle.interval
        for r in reports:
            assert r.ticked == (abs(r.t / interval - round(r.t / interval)) < 1e-9)
            assert r.attempts >= 1 and r.newton_its == r.row[8]
        # Δt = 0.375 h: the first 0.5 h interval is taken in two equal steps, not 0.375 +
        # 0.125; the first one ends no interval, the second does
        assert [(r.t, r.dt, r.ticked) for r in reports[:2]] == [(0.25, 0.25, False), (0.5, 0.25, True)]
    finally:
        run.destroy()
