"""The ``hpccell`` command.

    hpccell run SCENE [--out DIR] [--set section.key=value ...] [PETSc options]
    hpccell run [SCENE] --restart PATH|latest [--out DIR] [--set ...]   continue a checkpoint
    hpccell info CHECKPOINT             a checkpoint's summary (valid or not, and why)
    hpccell export CHECKPOINT --npz FILE   its cells as NumPy arrays
    hpccell calibrate --target CURVE.csv [SCENE] [--set ...] [--out DIR]
    hpccell scenes                      list the built-in scenes
    hpccell mesh --set mesh.surface_level=3 --set mesh.layers=4   mesh size and quality

PETSc options (one dash: ``-snes_monitor``, ``-ksp_type cg``, ``-log_view``) go to PETSc
unchanged. Exit status: 0 done, 2 bad input (scene, file, option, checkpoint), 3 the run
stopped because a step could not be taken (what was done is kept), 4 the run stopped on
a signal (SIGTERM, SIGINT, SIGUSR1) after writing a checkpoint: restart it, 5 an output
could not be written, 6 an unexpected error (one line on stderr, its traceback in
OUT/crash-rank<R>.txt; on several ranks the whole job is aborted). docs/checkpoints.md#faults.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hpccell.exits import (EXIT_INPUT, EXIT_INTERNAL, EXIT_IO, EXIT_SIGNAL, EXIT_STEP,  # noqa: F401
                           RUN_OUT, unexpected, warn_unused, write_exit_status)


def split_argv(argv: list[str]) -> tuple[list[str], list[str]]:
    """Separate hpccell's own arguments from PETSc options (``-name [value]``)."""
    ours, petsc = [], []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a.startswith("-") and not a.startswith("--") and len(a) > 2 and a[1].isalpha():
            petsc.append(a)
            nxt = argv[i + 1] if i + 1 < len(argv) else None
            if nxt is not None and (not nxt.startswith("-") or _is_number(nxt)):
                petsc.append(nxt)
                i += 1
        else:
            ours.append(a)
        i += 1
    return ours, petsc


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hpccell", description="Parallel FE simulator of growing cell clusters.",
                                epilog="PETSc options (-snes_monitor, -ksp_type ..., -log_view) pass through.")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run a scene (built-in name or TOML file)")
    r.add_argument("scene", nargs="?", help="built-in scene name (see 'hpccell scenes') or path to a TOML file "
                                            "(with --restart: default the checkpoint's own scene)")
    r.add_argument("--out", help="output folder (default: out/<scene name>)")
    r.add_argument("--restart", metavar="PATH|latest",
                   help="continue from a checkpoint file, or the newest valid one in OUT/checkpoints/ "
                        "(cluster scenes; any number of ranks)")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a scene value (validated like the file)")
    r.add_argument("--quiet", action="store_true", help="no progress lines")
    c = sub.add_parser("calibrate", help="fit (λ, μ) so the compression curve matches a target curve")
    c.add_argument("scene", nargs="?", default="compression")
    c.add_argument("--target", required=True, help="CSV with relative_diameter_change,force_nN")
    c.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE")
    c.add_argument("--out", help="folder for calibration.json and calibration.png")
    c.add_argument("--quiet", action="store_true")
    sub.add_parser("scenes", help="list the built-in scenes")
    i = sub.add_parser("info", help="summary of a checkpoint file")
    i.add_argument("checkpoint")
    e = sub.add_parser("export", help="a checkpoint's cells as a NumPy .npz (cell_id, node_offset, x, age, g, phase)")
    e.add_argument("checkpoint")
    e.add_argument("--npz", required=True, help="output file")
    m = sub.add_parser("mesh", help="mesh size and quality of a scene's cell mesh")
    m.add_argument("scene", nargs="?", default="compression")
    m.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE")
    return p


def main(argv: list[str] | None = None) -> int:
    """The ``hpccell`` command; returns its exit status. Its safety net: an exception
    that no part of hpccell handled ends the command with one line naming the rank, the
    error and the last valid checkpoint (status 6); on several ranks, MPI_Abort ends every
    rank at once (the others may be waiting in a collective that this rank will not join),
    and mpirun returns the same status."""
    RUN_OUT.clear()
    try:
        return _main(argv)
    except SystemExit:
        raise
    except BaseException as exc:  # noqa: BLE001 - the safety net
        return unexpected(exc)


def _main(argv: list[str] | None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ours, petsc_args = split_argv(argv)
    args = _parser().parse_args(ours)
    if args.command == "scenes":
        from hpccell.scene import builtin_names, load_scene
        for name in builtin_names():
            print(f"{name:16s} {load_scene(name).scene.description}")
        return 0

    if args.command in ("info", "export"):
        return _checkpoint_tool(args)

    import petsc4py
    petsc4py.init([sys.argv[0]] + petsc_args)
    from hpccell.parallel import Log, on_root, world
    from hpccell.petsc import check_options
    from hpccell.scene import SceneError, load_scene

    comm = world()
    log = Log(comm, quiet=getattr(args, "quiet", False))
    bad = check_options()  # every rank alike (the same options), before anything is written
    if bad:
        if comm.rank == 0:
            print(f"hpccell: error: {bad}", file=sys.stderr)
        return EXIT_INPUT
    if args.command == "run" and args.restart:
        return _restart(args, comm, log)
    if args.scene is None:
        if comm.rank == 0:
            print("hpccell: error: run: a SCENE is required (or --restart PATH|latest)", file=sys.stderr)
        return EXIT_INPUT
    try:
        scene = on_root(comm, load_scene, args.scene, args.overrides)
    except SceneError as exc:
        if comm.rank == 0:
            print(f"hpccell: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    if args.command == "mesh":
        return _mesh(scene)
    if args.command == "run":
        return _run(scene, args, comm, log)
    if args.command == "calibrate":
        return _calibrate(scene, args, comm, log)
    return EXIT_INPUT  # pragma: no cover


def _make_out(comm, out: str | None, default: str) -> Path:
    from hpccell.parallel import on_root

    path = Path(out) if out else Path("out") / default

    def mk():
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".hpccell-write-test"
        probe.write_text("")
        probe.unlink()
        return path

    return on_root(comm, mk)


def _mesh(scene) -> int:
    from hpccell import mesh as M
    m = scene.cell_mesh()
    q = M.quality(m.nodes, m.tets)
    print(f"surface level {scene.mesh.surface_level}, {scene.mesh.layers} layer(s), shell levels "
          f"{M.shell_levels(scene.mesh.surface_level, scene.mesh.layers, scene.mesh.pole_refinement)}: {q}; "
          f"{len(m.surface_nodes)} surface nodes, mean surface edge {M.mean_surface_edge(m.nodes, m.tris):.3f} µm, "
          f"volume {M.mesh_volume(m.nodes, m.tets):.2f} µm³ (sphere {scene.cell.volume:.2f})")
    return 0


def _checkpoint_tool(args) -> int:
    from hpccell import checkpoint as ckpt
    try:
        if args.command == "info":
            print(ckpt.info(args.checkpoint))
            ok, _ = ckpt.validate(args.checkpoint)
            return 0 if ok else EXIT_INPUT
        ckpt.export_npz(args.checkpoint, args.npz)
        print(f"{args.checkpoint}: cells written to {args.npz}")
        return 0
    except (ckpt.CheckpointError, OSError) as exc:
        print(f"hpccell: error: {exc}", file=sys.stderr)
        return EXIT_INPUT


class _Refused(Exception):
    """A restart that cannot go on: the message says why (status 2)."""


def _restart(args, comm, log) -> int:
    """``run --restart PATH|latest``: the checkpoint's scene (or SCENE's, with --set
    overrides either way, within the restart policy), its cells on this many ranks, the
    output series continued."""
    from hpccell import checkpoint as ckpt
    try:
        if args.scene:  # a kind without checkpoints: say so before looking for one
            _restartable(_load(comm, args.scene, args.overrides))
        path = _restart_checkpoint(args, comm)
        try:
            meta = ckpt.read_meta(path, comm)
        except (ckpt.CheckpointError, OSError) as exc:  # its message names the file
            raise _Refused(f"--restart: {exc}" if str(exc).startswith(str(path)) else f"--restart {path}: {exc}")
        scene = _restart_scene(args, comm, log, path, meta)
    except _Refused as exc:
        if comm.rank == 0:
            print(f"hpccell: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    if args.out is None:
        args.out = str(Path(path).resolve().parent.parent)
    args.restart_path = path
    return _run(scene, args, comm, log)


def _load(comm, source: str, overrides, label: str | None = None, log=None):
    """Collective. A scene: ``source`` is a name or file, or a checkpoint's stored scene
    (TOML text) when ``label`` (what the text is, for messages) is given, whose keys
    removed from hpccell since get one note through ``log`` (scene.load_stored_scene);
    _Refused for a bad one."""
    from hpccell.parallel import on_root
    from hpccell.scene import SceneError, load_scene, load_stored_scene
    try:
        if label is not None:
            scene, note = on_root(comm, load_stored_scene, source, label, overrides)
            if note is not None and log is not None:
                log(f"restart: {note}")
            return scene
        return on_root(comm, load_scene, source, overrides)
    except SceneError as exc:
        raise _Refused(str(exc)) from None


def _restartable(scene):
    from hpccell.kinds import KINDS, kind_of
    if not kind_of(scene).restartable:
        restartable = ", ".join(k.name for k in KINDS.values() if k.restartable)
        raise _Refused(f"--restart: scene kind {scene.scene.kind!r} writes no checkpoints (only: {restartable})")
    return scene


def _restart_checkpoint(args, comm):
    """Collective. The checkpoint --restart names: the path, or the newest valid one of
    the output folder (``latest``)."""
    from hpccell import checkpoint as ckpt
    if args.restart != "latest":
        return args.restart
    if args.out is None and args.scene is None:
        raise _Refused("--restart latest needs --out DIR (the run's output folder) or SCENE")
    folder = Path(args.out) if args.out else Path("out") / _load(comm, args.scene, []).scene.name
    path = ckpt.latest(folder / "checkpoints", comm)
    if path is None:
        raise _Refused(f"--restart latest: no valid checkpoint in {folder / 'checkpoints'}/")
    return path


def _restart_scene(args, comm, log, path, meta):
    """Collective. The scene the restart runs (SCENE's, or the stored one, with the --set
    overrides), checked against the stored one by the restart policy; a note per value
    it changes."""
    from hpccell.scene import RESTART_CHANGEABLE, restart_changes
    where = f"the scene stored in {path}"
    stored = _load(comm, meta["scene"], [], where, log)
    scene = _load(comm, args.scene, args.overrides) if args.scene else \
        _load(comm, meta["scene"], args.overrides, where)
    _restartable(scene)
    applied, refused = restart_changes(stored, scene)
    if refused:
        raise _Refused(f"--restart {path}: {refused[0].split(':')[0]} cannot change for the cells that already exist "
                       f"({'; '.join(refused)}); a restart may change only {', '.join(RESTART_CHANGEABLE)} "
                       f"(docs/checkpoints.md#restart-policy)")
    for line in applied:
        log(f"restart: {line} (applied)")
    return scene


def _run(scene, args, comm, log) -> int:
    from hpccell.parallel import on_root
    from hpccell.runlock import lock_folder, release_folder

    try:
        out = _make_out(comm, args.out, scene.scene.name)
    except OSError as exc:
        if comm.rank == 0:
            print(f"hpccell: error: --out {args.out}: cannot create or write the output folder: "
                  f"{exc.strerror or exc}", file=sys.stderr)
        return EXIT_INPUT
    holder = on_root(comm, lock_folder, out)
    if holder is not None:
        if comm.rank == 0:
            print(f"hpccell: error: --out {out}: another run is writing there ({holder}); wait for it to end, "
                  f"or give another --out", file=sys.stderr)
        return EXIT_INPUT
    status = None
    try:
        status = _run_in(scene, args, comm, log, out)
        return status
    finally:
        if comm.rank == 0:  # rank 0's alone (no collective on the way out of an error)
            if status is not None:
                write_exit_status(out, status)
            release_folder(out)


def _run_in(scene, args, comm, log, out: Path) -> int:
    """``_run`` with the output folder made and locked."""
    from petsc4py import PETSc

    from hpccell.checkpoint import CheckpointError, CheckpointWriteError
    from hpccell.kinds import kind_of
    from hpccell.parallel import is_agreed, on_root
    from hpccell.petsc import option_error
    from hpccell.simulation import StepFailure

    on_root(comm, lambda: (out / "scene.toml").write_text(scene.to_toml(), encoding="utf-8"))
    RUN_OUT.append(out)
    kind = kind_of(scene)
    try:
        run = kind.build(scene, comm, out, log, getattr(args, "restart_path", None))
    except CheckpointError as exc:
        if comm.rank == 0:
            print(f"hpccell: error: --restart: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except PETSc.Error as exc:  # an option of a solver part that only the run creates (every rank alike)
        if comm.rank == 0:
            print(f"hpccell: error: {option_error(str(exc), PETSc.Options().getAll(), '')}", file=sys.stderr)
        return EXIT_INPUT
    status = 0
    try:
        try:
            run.run()
        except StepFailure as exc:
            why = str(exc)
            log(f"hpccell: run stopped: {why}")
            on_root(comm, lambda: (out / "FAILED").write_text(why + "\n", encoding="utf-8"))
            status = EXIT_STEP
        if getattr(run, "stopped_by", None):
            status = EXIT_SIGNAL
        run.write_summary()
        if scene.output.plot and kind.plot is not None:
            kind.plot(run, out)
    except OSError as exc:  # every rank alike: checkpoint writes agree, on_root broadcasts the rest
        if not is_agreed(exc, comm):
            raise  # one rank's own: the safety net (main)
        if comm.rank == 0:
            print(f"hpccell: error: {exc if isinstance(exc, CheckpointWriteError) else _write_error(exc)}",
                  file=sys.stderr)
        run.destroy()
        return EXIT_IO
    run.destroy()
    log(f"results in {out}/ ({kind.results(scene)})")
    warn_unused(comm)
    return status


def _write_error(exc: OSError) -> str:
    """One line for an output that could not be written: which file, why."""
    where = f" {exc.filename}" if getattr(exc, "filename", None) else ""
    return f"could not write{where}: {exc.strerror or exc}; the checkpoints written before stay valid"


def reference_curve():
    """The FEBio reference curve shipped with the package (strain, force)."""
    from importlib import resources

    import numpy as np
    text = resources.files("hpccell.data").joinpath("compression_febio_tet10.csv").read_text()
    data = np.loadtxt(text.splitlines(), delimiter=",", skiprows=1)
    return data[:, 0], data[:, 1]


def _calibrate(scene, args, comm, log) -> int:
    from hpccell.calibrate import calibrate
    from hpccell.io.series import read_csv
    from hpccell.parallel import on_root

    try:
        cols = on_root(comm, read_csv, args.target)
        strain, force = cols["relative_diameter_change"], cols["force_nN"]
    except (OSError, KeyError, ValueError, IndexError) as exc:
        if comm.rank == 0:
            what = f"missing column {exc}" if isinstance(exc, KeyError) else str(exc)
            print(f"hpccell: error: --target {args.target}: expected a CSV with columns "
                  f"relative_diameter_change,force_nN ({what})", file=sys.stderr)
        return EXIT_INPUT
    out = _make_out(comm, args.out, f"calibrate-{scene.scene.name}-s{scene.mesh.surface_level}"
                                    f"-r{scene.mesh.layers}")
    result = calibrate(scene, comm, strain, force, log=log, out=out, target_label=str(args.target))
    log(f"fitted λ = {result['lambda']:.4f} kPa, μ = {result['mu']:.4f} kPa "
        f"(E = {result['E']:.3f} kPa, ν = {result['nu']:.4f}); rms relative misfit {result['rms_rel']:.4f} "
        f"after {result['evaluations']} runs; written to {out}/calibration.json")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
