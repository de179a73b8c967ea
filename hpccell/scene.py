"""Scenes: TOML files parsed into frozen dataclasses, validated once (no PETSc, no MPI).

A scene has sections (``[material]``, ``[mesh]``, ...) of typed keys, each with a default,
a unit and a range. Loading rejects, with one line naming the file, the key and what was
expected: TOML syntax errors, unknown sections or keys, wrong types, NaN/inf, values out
of range (including a mesh too large for this machine's memory), missing or unreadable
files. Command-line overrides ``section.key=value`` go through the same checks.

Units everywhere: µm, kPa (= nN/µm²), nN, hours.
"""
from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

from hpccell import mesh as meshmod
from hpccell.analytic import young_poisson
from hpccell.physics.growth import LAWS

NODE_SETS = ("centre", "surface", "top", "bottom")
KINDS = ("compression", "two_cells", "lattice", "cluster")


class SceneError(ValueError):
    """A scene that cannot be run: says which file, which key, what was expected."""

    def __init__(self, source: str, key: str | None, message: str):
        self.source, self.key, self.message = source, key, message
        where = f"{source}: {key}: " if key else f"{source}: "
        super().__init__(where + message)

    def __reduce__(self):  # survives the pickling of an MPI broadcast
        return (type(self), (self.source, self.key, self.message))


def param(default, *, unit: str = "", doc: str = "", gt=None, ge=None, lt=None, le=None,
          choices=None, length=None, item_choices=None):
    meta = dict(unit=unit, doc=doc, gt=gt, ge=ge, lt=lt, le=le, choices=choices, length=length,
                item_choices=item_choices)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class SceneInfo:
    name: str = param("unnamed", doc="scene name, used in output headers")
    kind: str = param("compression", choices=KINDS, doc="which experiment drives the run")
    description: str = param("", doc="free text")


@dataclass(frozen=True)
class CellSpec:
    volume: float = param(2520.0, unit="µm³", gt=0.0, doc="volume of the reference ellipsoid")
    aspect: tuple[float, float, float] = param((1.0, 1.0, 1.0), gt=0.0, length=3,
                                               doc="relative semi-axes (a:b:c), volume kept")


@dataclass(frozen=True)
class Material:
    lam: float = param(40.3, unit="kPa", gt=0.0, doc="Lamé λ (key 'lambda')")
    mu: float = param(4.48, unit="kPa", gt=0.0, doc="shear modulus μ")

    @property
    def young(self) -> float:
        return young_poisson(self.lam, self.mu)[0]

    @property
    def poisson(self) -> float:
        return young_poisson(self.lam, self.mu)[1]


@dataclass(frozen=True)
class MeshSpec:
    surface_level: int = param(1, ge=0, doc="icosphere level: 12, 42, 162, 642, ... surface nodes")
    layers: int = param(1, ge=1, le=64, doc="radial layers (1 = one centre node)")
    pole_refinement: float = param(1.0, ge=1.0, le=8.0,
                                   doc="node spacing at the ±z poles is 1/c of the uniform one (1 = uniform)")


@dataclass(frozen=True)
class Growth:
    law: str = param("none", choices=LAWS, doc="g(age): none, linear ramp or smooth ramp to G")
    final: float = param(1.0, ge=1.0, le=10.0, doc="G, the final growth stretch (volume × G³)")
    duration: float = param(1.0, unit="h", gt=0.0, doc="age at which g reaches G")


@dataclass(frozen=True)
class DragSpec:
    eta: float = param(1e-5, unit="nN·h/µm⁴", ge=0.0,
                       doc="drag coefficient; default changes the compression curve < 0.1 %")


class _PenaltyScale:
    """A penalty given as a stiffness or as a factor of the material's E / h."""

    def stiffness(self, E: float, h: float) -> float:
        """The penalty (kPa/µm): ``penalty``, or ``penalty_factor`` · E / h when it is 0,
        for a Young's modulus E (kPa) and a mean surface edge h (µm)."""
        return self.penalty if self.penalty > 0 else self.penalty_factor * E / h


@dataclass(frozen=True)
class PlatesSpec(_PenaltyScale):
    penalty: float = param(0.0, unit="kPa/µm", ge=0.0, doc="κ; 0 = penalty_factor · E / h")
    penalty_factor: float = param(100.0, gt=0.0, doc="κ = factor · E / h when penalty = 0")


@dataclass(frozen=True)
class ContactSpec(_PenaltyScale):
    penalty: float = param(0.0, unit="kPa/µm", ge=0.0, doc="κ_p; 0 = penalty_factor · E / h")
    penalty_factor: float = param(100.0, gt=0.0, doc="κ_p = factor · E / h when penalty = 0")
    skin: float = param(0.4, unit="µm", gt=0.0, doc="neighbour-list skin; rebuilt when a node moves skin/2 "
                                                        "beyond a common translation and dilation")
    formulation: str = param("smooth", choices=("smooth",),
                             doc="cluster runs: the node-to-surface penalty, its only formulation: every "
                                 "evaluation measures each slave point (the surface nodes and every edge "
                                 "midpoint) against its closest point on the other cell's surface afresh, "
                                 "energy κ_p/2 A d² (C¹ where the closest feature changes)")
    watch_stops: int = param(0, ge=0, le=100,
                             doc="cluster runs: a Newton solve stops up to this many times when a node "
                                 "leaves the neighbour-list skin on the way, and goes on from there with lists "
                                 "rebuilt at its iterate (0: the lists are checked at the solution only, and the "
                                 "solve is repeated)")
    watch_below: float = param(0.0, unit="nN", ge=0.0,
                               doc="with watch_stops: the lists are checked during a solve "
                                   "only once its residual norm is below this, so that a solve whose nodes left "
                                   "the skin stops before its last, quadratic iterations instead of converging "
                                   "on the stale lists and being repeated (0: after every iteration; "
                                   "docs/lifecycle.md#watch-below)")
    local_solves: int = param(0, ge=0, le=100,
                              doc="cluster runs: a Newton solve whose residual has gathered in a few "
                                  "cells while it fell by less than half in an iteration stops up to this many "
                                  "times, those cells are solved alone against their neighbours held in place "
                                  "(nonlinear elimination), and the solve goes on from there "
                                  "(docs/lifecycle.md#local-solves); 0 = off")
    max_resolves: int = param(6, ge=0, le=100,
                              doc="cluster runs: re-solves of a step whose nodes left the neighbour-list skin "
                                  "at the solution (each from lists rebuilt there), else the step is cut")
    max_step: float = param(0.4, unit="µm", gt=0.0,
                            doc="cluster runs: Newton steps moving a node farther are shortened by a "
                                "Levenberg-Marquardt shift (docs/solvers.md); the bound's only setting")


@dataclass(frozen=True)
class AdhesionSpec:
    kappa: float = param(0.0, unit="nN/µm⁴", ge=0.0, doc="κ_a, force per unit area squared; 0 = no adhesion")
    delta0: float = param(0.5, unit="µm", gt=0.0, doc="δ₀, bonds act between triangle centres closer than this")
    smoothing: float = param(0.3, unit="µm", ge=0.0,
                             doc="w, C¹ cut-off width below δ₀ (0 = the chapter's kinked potential)")


@dataclass(frozen=True)
class LatticeSpec:
    n: int = param(3, ge=1, le=64, doc="cells per side of the cubic lattice (lattice scene)")
    spacing: float = param(1.0, gt=0.5, le=2.0, doc="centre spacing / cell diameter (< 1: pressed together)")


@dataclass(frozen=True)
class Lifecycle:
    seed: int = param(1, ge=0, doc="seed of the counter-based random streams")
    min_age: float = param(10.0, unit="h", ge=0.0, doc="a_min, no division below this age")
    cycle: str = param("exponential", choices=("exponential", "gamma"),
                       doc="division hazard above a_min: constant rate, or a gamma-distributed cycle time")
    division_rate: float = param(0.2, unit="1/h", ge=0.0, doc="k_div for cycle = exponential")
    gamma_shape: float = param(8.0, gt=0.0, doc="shape of the gamma cycle time")
    gamma_mean: float = param(15.0, unit="h", gt=0.0, doc="mean of the gamma cycle time")
    quiescence_pressure: float = param(1e6, unit="kPa", doc="p_q: above it a cell stops growing and ageing")
    death_rate: float = param(0.0, unit="1/h", ge=0.0, doc="base death hazard")
    death_pressure: float = param(1e6, unit="kPa", doc="p_d: the death hazard rises above it")
    death_slope: float = param(0.0, unit="1/(h·kPa)", ge=0.0, doc="added death hazard per kPa above p_d")
    apoptosis_duration: float = param(0.0, unit="h", ge=0.0,
                                      doc="0: a cell that dies is removed at once; > 0: it shrinks (g falls "
                                          "geometrically) to apoptosis_volume of its stress-free volume over this "
                                          "time, then is removed")
    apoptosis_volume: float = param(0.25, gt=0.0, lt=1.0,
                                    doc="an apoptotic body's stress-free volume at removal, relative to its volume "
                                        "when it died")
    interval: float = param(0.5, unit="h", gt=0.0,
                            doc="decisions are taken every this many hours (steps end on these times)")
    axis_tolerance: float = param(0.01, ge=0.0, lt=1.0,
                                  doc="principal variances of a dividing cell (and of its halves) within this "
                                      "relative difference count as equal: the division axis (the daughters' "
                                      "frames) inside their eigenspace is drawn from the keyed random stream")


@dataclass(frozen=True)
class TimeSpec:
    end: float = param(48.0, unit="h", gt=0.0, doc="simulated time of the run (cluster)")
    dt: float = param(0.5, unit="h", gt=0.0, doc="initial step")
    dt_min: float = param(1e-4, unit="h", gt=0.0, doc="the run stops cleanly when a step fails at this Δt")
    dt_max: float = param(1.0, unit="h", gt=0.0, doc="largest step")
    grow: float = param(1.5, gt=1.0, le=4.0, doc="Δt factor after an easy step")
    easy_its: int = param(8, ge=1, doc="a step whose solves took at most this many Newton iterations each is easy")


@dataclass(frozen=True)
class ClusterSpec:
    initial_cells: int = param(1, ge=1, le=64, doc="cells at the start, on a line along x, touching")


@dataclass(frozen=True)
class Confinement:
    shell_radius: float = param(0.0, unit="µm", ge=0.0,
                                doc="rigid spherical shell around the cluster's start (0 = none; cluster)")
    pressure: float = param(0.0, unit="kPa", ge=0.0, le=1000.0,
                            doc="external pressure: a soft spherical shell whose radius is servo-controlled "
                                "so that its mean radial stress on the cells is this (0 = none; cluster)")
    start: float = param(0.0, unit="h", ge=0.0, doc="time the external pressure starts to act")
    ramp: float = param(2.0, unit="h", ge=0.0, doc="hours over which it rises linearly from 0 to `pressure`")
    depth: float = param(0.5, unit="µm", gt=0.0,
                         doc="the soft shell's stiffness is pressure / depth: how far the cells sink into it")
    tolerance: float = param(0.05, gt=0.0, lt=1.0,
                             doc="relative band around the target pressure; outside it the shell radius is "
                                 "corrected and the step solved again (at most 4 times per step)")


@dataclass(frozen=True)
class CheckpointSpec:
    every: int = param(0, ge=0, doc="write a checkpoint every N steps (0 = not by steps; cluster)")
    minutes: float = param(0.0, unit="min", ge=0.0,
                           doc="... and every T wall-clock minutes (0 = not by time); also on SIGTERM, "
                               "SIGINT, SIGUSR1, at the end and when a step cannot be taken")
    keep: int = param(3, ge=1, doc="the newest K checkpoints are kept in OUT/checkpoints/")


@dataclass(frozen=True)
class Balance:
    threshold: float = param(1.2, ge=1.0, doc="repartition when max/mean rank DOFs exceeds this")
    every: int = param(0, ge=0, doc="also repartition every N steps (0 = only on imbalance)")


@dataclass(frozen=True)
class Pulling:
    distance: float = param(5.6, unit="µm", gt=0.0, doc="initial centre distance (two_cells)")
    start: float = param(10.0, unit="h", ge=0.0, doc="time the centres start moving apart")
    speed: float = param(0.5, unit="µm/h", doc="rate of change of the centre distance (negative: approach)")


@dataclass(frozen=True)
class Loading:
    max_strain: float = param(0.5, ge=0.0, lt=0.95, doc="final relative diameter change")
    steps: int = param(50, ge=1, le=1_000_000, doc="load steps from 0 to max_strain")
    duration: float = param(1.0, unit="h", gt=0.0, doc="time the loading takes")
    max_cuts: int = param(8, ge=0, le=30, doc="step halvings allowed before the run stops")


@dataclass(frozen=True)
class Constraints:
    fixed: tuple[str, ...] = param((), item_choices=NODE_SETS, doc="node sets held in place")
    fixed_xy: tuple[str, ...] = param((), item_choices=NODE_SETS,
                                      doc="node sets held laterally (x, y fixed, z free)")


@dataclass(frozen=True)
class Output:
    plot: bool = param(True, doc="write PNG plots")
    every: int = param(1, ge=0, doc="ParaView (XDMF + HDF5) surfaces every N steps; 0 = none")


@dataclass(frozen=True)
class Scene:
    scene: SceneInfo = field(default_factory=SceneInfo)
    cell: CellSpec = field(default_factory=CellSpec)
    material: Material = field(default_factory=Material)
    mesh: MeshSpec = field(default_factory=MeshSpec)
    growth: Growth = field(default_factory=Growth)
    drag: DragSpec = field(default_factory=DragSpec)
    plates: PlatesSpec = field(default_factory=PlatesSpec)
    contact: ContactSpec = field(default_factory=ContactSpec)
    adhesion: AdhesionSpec = field(default_factory=AdhesionSpec)
    pulling: Pulling = field(default_factory=Pulling)
    lattice: LatticeSpec = field(default_factory=LatticeSpec)
    balance: Balance = field(default_factory=Balance)
    lifecycle: Lifecycle = field(default_factory=Lifecycle)
    time: TimeSpec = field(default_factory=TimeSpec)
    cluster: ClusterSpec = field(default_factory=ClusterSpec)
    confinement: Confinement = field(default_factory=Confinement)
    checkpoint: CheckpointSpec = field(default_factory=CheckpointSpec)
    loading: Loading = field(default_factory=Loading)
    constraints: Constraints = field(default_factory=Constraints)
    output: Output = field(default_factory=Output)

    source: str = field(default="<defaults>", compare=False)

    @property
    def radius(self) -> float:
        return meshmod.sphere_radius(self.cell.volume)

    @property
    def interaction_reach(self) -> float:
        """µm: how far apart two surfaces may be and still need each other's neighbour
        lists: adhesion's range δ₀ (when adhesion is on) plus the contact skin."""
        return (self.adhesion.delta0 if self.adhesion.kappa > 0 else 0.0) + self.contact.skin

    def cell_mesh(self, semi_axes=None, centre=(0.0, 0.0, 0.0), rotation=None) -> meshmod.Mesh:
        """One cell's tet mesh as ``[mesh]`` says (surface level, layers, pole
        refinement): the scene's cell (``semi_axes`` None) or an ellipsoid of the given
        semi-axes (µm), rotated, then moved to ``centre``."""
        m = self.mesh
        return meshmod.ellipsoid_mesh(self.semi_axes() if semi_axes is None else semi_axes, m.surface_level,
                                      m.layers, centre=centre, rotation=rotation,
                                      pole_refinement=m.pole_refinement)

    def semi_axes(self) -> tuple[float, float, float]:
        a = self.cell.aspect
        s = (a[0] * a[1] * a[2]) ** (1.0 / 3.0)
        r = self.radius
        return (r * a[0] / s, r * a[1] / s, r * a[2] / s)

    def to_toml(self) -> str:
        """The effective scene as TOML (round-trips through :func:`load_scene`)."""
        lines = [f"# effective scene (from {self.source}); units: µm, kPa, nN, h"]
        for sec in _sections():
            obj = getattr(self, sec.name)
            lines.append(f"\n[{sec.name}]")
            for f in dataclasses.fields(obj):
                lines.append(f"{_toml_key(f.name)} = {_toml_value(getattr(obj, f.name))}")
        return "\n".join(lines) + "\n"


# key spelled in TOML -> field name (λ is a Python keyword)
_ALIASES = {"lambda": "lam"}
_REVERSE = {v: k for k, v in _ALIASES.items()}


def _toml_key(name: str) -> str:
    return _REVERSE.get(name, name)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def _sections():
    return [f for f in dataclasses.fields(Scene) if f.name != "source"]


def reference_markdown() -> str:
    """docs/scenes.md: every section and key with its default, unit, range and meaning."""
    out = ["# Scene reference", "",
           "Generated from `hpccell/scene.py` (`python -m hpccell.scene > docs/scenes.md`; a test keeps",
           "this page in step with the code). Units: µm, kPa (= nN/µm²), nN, hours.", ""]
    for sec in _sections():
        cls = sec.default_factory
        out += [f"## [{sec.name}]", "", "| key | default | unit | allowed | meaning |", "|---|---|---|---|---|"]
        for f in dataclasses.fields(cls):
            m = f.metadata
            allowed = []
            for op, sym in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")):
                if m.get(op) is not None:
                    allowed.append(f"{sym} {m[op]}")
            if m.get("choices"):
                allowed.append(" / ".join(m["choices"]))
            if m.get("item_choices"):
                allowed.append("items: " + " / ".join(m["item_choices"]))
            if m.get("length"):
                allowed.append(f"{m['length']} items")
            out.append(f"| `{_toml_key(f.name)}` | `{_toml_value(f.default)}` | {m.get('unit', '')} | "
                       f"{', '.join(allowed)} | {m.get('doc', '')} |")
        out.append("")
    out += ["A mesh whose estimated peak memory (`estimate_run_bytes`: about 60 kB per node, growing like",
            "n^(4/3) beyond 10^4 nodes with the direct solver's fill; 25 kB per node, linear, for clusters",
            "of cells of at most 1,500 DOFs, which the two-level solver takes) exceeds 80 % of this",
            "machine's memory is refused with the largest surface level that fits.", ""]
    return "\n".join(out)


def builtin_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("hpccell.scenes").iterdir() if p.name.endswith(".toml"))


def resolve(name_or_path: str) -> tuple[str, str]:
    """(label, TOML text) of a built-in scene name or a file path."""
    p = Path(name_or_path)
    looks_like_path = p.suffix == ".toml" or os.sep in name_or_path or p.exists()
    if not looks_like_path:
        if name_or_path in builtin_names():
            text = resources.files("hpccell.scenes").joinpath(name_or_path + ".toml").read_text(encoding="utf-8")
            return f"built-in scene '{name_or_path}'", text
        raise SceneError(name_or_path, None, "no such scene file and no built-in scene of that name "
                                             f"(built-ins: {', '.join(builtin_names())})")
    try:
        return str(p), p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SceneError(str(p), None, "file not found") from None
    except IsADirectoryError:
        raise SceneError(str(p), None, "is a directory, expected a TOML scene file") from None
    except PermissionError:
        raise SceneError(str(p), None, "file not readable (permission denied)") from None
    except UnicodeDecodeError as exc:
        raise SceneError(str(p), None, f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:
        raise SceneError(str(p), None, f"cannot read: {exc.strerror}") from None


def load_scene(name_or_path: str, overrides: list[str] = ()) -> Scene:
    """Parse, apply ``section.key=value`` overrides, validate; raise SceneError."""
    label, text = resolve(name_or_path)
    return load_scene_text(text, label, overrides)


def load_scene_text(text: str, label: str, overrides: list[str] = ()) -> Scene:
    """A scene from TOML text; as :func:`load_scene`."""
    data = _parse(text, label)
    _apply_overrides(data, overrides)
    return from_dict(data, label)


#: scene keys that hpccell had and no longer has, with the stored value a checkpoint's
#: scene may carry for each (ANY: whatever value, a setting of a formulation that no
#: stored scene can have run with now) and what became of it. A scene file or --set that
#: names one is refused; a checkpoint's stored scene (its version's every key) loads
#: without them where each holds its value (:func:`load_stored_scene`)
ANY = object()
_FROZEN = "a setting of the frozen contact formulation, which was removed (contact.formulation is \"smooth\")"
REMOVED_KEYS = {
    "contact.onset": (0.0, "the C² onset of the contact penalty was removed (the penalty is κ_p/2 A d²)"),
    "contact.quadrature": ("edges", "the contact's slave points are always the surface nodes and every edge "
                                    "midpoint (the quadrature \"nodes\" was removed)"),
    "contact.freeze_margin": (ANY, _FROZEN), "contact.set_tolerance": (ANY, _FROZEN),
    "contact.set_rtol": (ANY, _FROZEN), "contact.cycle_rtol": (ANY, _FROZEN),
}


def load_stored_scene(text: str, label: str, overrides: list[str] = ()) -> tuple[Scene, str | None]:
    """A scene that a checkpoint stored (TOML text) with ``overrides``, and a note naming
    the keys it held that were removed since (None when it held none): such a key loads
    when it holds the value that is now the only behaviour (REMOVED_KEYS), and refuses the
    scene otherwise (it was run with a behaviour this version does not have). The
    overrides are checked as a user's: one that names a removed key is refused."""
    data = _parse(text, label)
    dropped = []
    for name, (kept, why) in REMOVED_KEYS.items():
        sec, key = name.split(".")
        content = data.get(sec)
        if not isinstance(content, dict) or key not in content:
            continue
        value = content.pop(key)
        if kept is not ANY and value != kept:
            raise SceneError(label, name, f"removed from hpccell ({why}); this scene was run with "
                                          f"{_toml_value(value)}, which this version cannot continue "
                                          f"(only {_toml_value(kept)})")
        dropped.append(f"{name} = {_toml_value(value)}")
    _apply_overrides(data, overrides)
    scene = from_dict(data, label)
    note = None
    if dropped:
        note = (f"{label} names keys removed from hpccell since, ignored (they select nothing now): "
                f"{', '.join(dropped)}")
    return scene, note


def _parse(text: str, label: str) -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(label, None, f"invalid TOML: {exc}") from None


def _apply_overrides(data: dict, overrides) -> None:
    for item in overrides:
        sec, key, value = parse_override(item)
        data.setdefault(sec, {})
        if not isinstance(data[sec], dict):
            raise SceneError("--set", sec, "is not a section")
        data[sec][key] = value


#: what a restart may change (``hpccell run --restart ... --set``): the run's clock and
#: step control, its outputs, checkpoints and load balance, the solver's stops (the path
#: of a Newton solve to the same equilibrium, as a PETSc option) and the scene's words.
#: Every other value defines the cells that already exist (mesh, material, contact
#: scale, the life cycle's rates, ...) or the state they were solved in, and is refused
#: (docs/checkpoints.md#restart-policy). PETSc options are not scene values: they apply.
RESTART_CHANGEABLE = ("time.*", "output.*", "checkpoint.*", "balance.*", "contact.watch_stops",
                      "contact.watch_below", "contact.local_solves", "scene.name", "scene.description")


def restart_changes(stored: Scene, new: Scene) -> tuple[list[str], list[str]]:
    """The values in which ``new`` (the scene a restart asks for) differs from ``stored``
    (the checkpoint's), as "section.key: old -> new", split into (applied, refused) by
    RESTART_CHANGEABLE."""
    applied, refused = [], []
    for sec in _sections():
        a, b = getattr(stored, sec.name), getattr(new, sec.name)
        for f in dataclasses.fields(a):
            old, now = getattr(a, f.name), getattr(b, f.name)
            if old == now:
                continue
            key = f"{sec.name}.{_toml_key(f.name)}"
            line = f"{key}: {_toml_value(old)} -> {_toml_value(now)}"
            (applied if key in RESTART_CHANGEABLE or f"{sec.name}.*" in RESTART_CHANGEABLE else refused).append(line)
    return applied, refused


def parse_override(item: str) -> tuple[str, str, Any]:
    """'section.key=value' -> (section, key, value); value is TOML, bare words are strings."""
    if "=" not in item:
        raise SceneError("--set", item, "expected section.key=value")
    lhs, rhs = item.split("=", 1)
    if lhs.count(".") != 1 or not all(lhs.split(".")):
        raise SceneError("--set", lhs, "expected section.key=value (one dot)")
    sec, key = lhs.strip().split(".")
    rhs = rhs.strip()
    try:
        value = tomllib.loads(f"v = {rhs}")["v"]
    except tomllib.TOMLDecodeError:
        value = rhs  # a bare word such as smooth
    return sec, key, value


def from_dict(data: dict, label: str = "<dict>") -> Scene:
    sections = {f.name: f for f in _sections()}
    kwargs = {}
    for sec_name, content in data.items():
        if sec_name not in sections:
            raise SceneError(label, sec_name, f"unknown section (expected one of: {', '.join(sections)})")
        if not isinstance(content, dict):
            raise SceneError(label, sec_name, "expected a [section] table")
        cls = sections[sec_name].default_factory
        kwargs[sec_name] = _build_section(cls, content, label, sec_name)
    scene = Scene(**kwargs, source=label)
    _check_scene(scene, label)
    return scene


def _build_section(cls, content: dict, label: str, sec: str):
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values = {}
    for key, raw in content.items():
        name = _ALIASES.get(key, key)
        if f"{sec}.{key}" in REMOVED_KEYS:
            raise SceneError(label, f"{sec}.{key}", f"removed from hpccell ({REMOVED_KEYS[f'{sec}.{key}'][1]}); "
                                                    "delete it from the scene")
        if name not in fields or key in _REVERSE:
            known = ", ".join(_toml_key(n) for n in fields)
            raise SceneError(label, f"{sec}.{key}", f"unknown key (expected one of: {known})")
        values[name] = _coerce(raw, hints[name], fields[name].metadata, label, f"{sec}.{key}")
    return cls(**values)


def _type_name(tp) -> str:
    if get_origin(tp) is tuple:
        args = get_args(tp)
        inner = _type_name(args[0])
        return f"a list of {len(args)} {inner}s" if args[-1] is not Ellipsis else f"a list of {inner}s"
    return {float: "number", int: "integer", str: "string", bool: "boolean"}[tp]


def _coerce(raw, tp, meta, label, key):
    if get_origin(tp) is tuple:
        args = get_args(tp)
        if not isinstance(raw, list):
            raise SceneError(label, key, f"expected {_type_name(tp)}, got {type(raw).__name__} {raw!r}")
        item_tp = args[0]
        if meta.get("length") is not None and len(raw) != meta["length"]:
            raise SceneError(label, key, f"expected {_type_name(tp)}, got {len(raw)} items")
        items = tuple(_coerce_scalar(v, item_tp, meta, label, f"{key}[{i}]") for i, v in enumerate(raw))
        if meta.get("item_choices"):
            for i, v in enumerate(items):
                if v not in meta["item_choices"]:
                    raise SceneError(label, f"{key}[{i}]",
                                     f"expected one of {', '.join(meta['item_choices'])}, got {v!r}")
        return items
    return _coerce_scalar(raw, tp, meta, label, key)


def _coerce_scalar(raw, tp, meta, label, key):
    if tp is bool:
        if not isinstance(raw, bool):
            raise SceneError(label, key, f"expected true or false, got {raw!r}")
        return raw
    if tp is int:
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise SceneError(label, key, f"expected an integer, got {type(raw).__name__} {raw!r}")
        value = raw
    elif tp is float:
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            raise SceneError(label, key, f"expected a number, got {type(raw).__name__} {raw!r}")
        value = float(raw)
        if not math.isfinite(value):
            raise SceneError(label, key, f"expected a finite number, got {raw!r}")
    elif tp is str:
        if not isinstance(raw, str):
            raise SceneError(label, key, f"expected a string, got {type(raw).__name__} {raw!r}")
        value = raw
        if meta.get("choices") and value not in meta["choices"]:
            raise SceneError(label, key, f"expected one of {', '.join(meta['choices'])}, got {value!r}")
        return value
    else:  # pragma: no cover - schema error
        raise TypeError(tp)
    unit = f" {meta['unit']}" if meta.get("unit") else ""
    for op, bound, ok in (("gt", meta.get("gt"), lambda v, b: v > b), ("ge", meta.get("ge"), lambda v, b: v >= b),
                          ("lt", meta.get("lt"), lambda v, b: v < b), ("le", meta.get("le"), lambda v, b: v <= b)):
        if bound is not None and not ok(value, bound):
            sym = {"gt": ">", "ge": ">=", "lt": "<", "le": "<="}[op]
            raise SceneError(label, key, f"expected a value {sym} {bound}{unit}, got {raw!r}")
    return value


#: the largest cell (DOFs) for which a cluster's default linear solver is the two-level
#: cell-block preconditioner (hpccell.cellpc: dense cell blocks); finer cells keep the
#: direct solver
TWO_LEVEL_MAX_DOFS = 1500


def estimate_run_bytes(nodes: int, cells: int = 1) -> float:
    """Peak memory of a run of ``cells`` cells of ``nodes`` nodes each (bytes).

    Clusters of coarse cells (the two-level solver, at most TWO_LEVEL_MAX_DOFS per cell):
    measured peak RSS of ``scripts/bench_linear.py``'s lattices, 1,300 MB at 1,000 cells
    of 43 nodes, about 25 kB per node above a ~300 MB baseline, linear in the cell count.
    Otherwise the direct solver on the whole mesh, as follows.

    Measured peak RSS of the compression scene with MUMPS LU (``/usr/bin/time -f %M``):
    572 MB at 9,187 nodes (s=4, r=8) and 1,043 MB at 16,381 nodes (s=4, r=10, pole
    refinement 3), about 60 kB per node above a ~150 MB interpreter baseline; LU fill of a
    3-D mesh grows like n^(4/3), hence the cube-root factor beyond 10^4 nodes.
    """
    if cells > 1 and 3 * nodes <= TWO_LEVEL_MAX_DOFS:
        return 300e6 + 25e3 * nodes * cells
    nodes = nodes * cells
    return 150e6 + 60e3 * nodes * max(1.0, nodes / 1e4) ** (1.0 / 3.0)


def machine_memory_bytes() -> int:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover
        return 16 * 2**30


def _check_scene(scene: Scene, label: str) -> None:
    s, r = scene.mesh.surface_level, scene.mesh.layers
    if scene.confinement.pressure > 0 and scene.confinement.shell_radius > 0:
        raise SceneError(label, "confinement.pressure",
                         "expected either a rigid shell (confinement.shell_radius) or an external pressure "
                         f"(confinement.pressure), got both ({scene.confinement.shell_radius} µm and "
                         f"{scene.confinement.pressure} kPa)")
    if scene.adhesion.smoothing > 0.9 * scene.adhesion.delta0:
        raise SceneError(label, "adhesion.smoothing",
                         f"expected a width <= 0.9 adhesion.delta0 = {0.9 * scene.adhesion.delta0:g} µm "
                         f"(the bond core takes the first 0.1 δ₀), got {scene.adhesion.smoothing}")
    if scene.contact.local_solves and (scene.confinement.pressure > 0 or scene.confinement.shell_radius > 0):
        raise SceneError(label, "contact.local_solves",
                         "expected 0 with a confining shell (confinement.shell_radius or confinement.pressure: "
                         f"the local solves hold no shell term), got {scene.contact.local_solves}")
    if s > 12:
        raise SceneError(label, "mesh.surface_level", f"expected at most 12, got {s}")
    nodes, _ = meshmod.estimate_counts(s, r, scene.mesh.pole_refinement)
    n_cells = {"two_cells": 2, "lattice": scene.lattice.n ** 3}.get(scene.scene.kind, 1)
    need = estimate_run_bytes(nodes, n_cells)
    have = machine_memory_bytes()
    if need > 0.8 * have:
        top = max((lvl for lvl in range(0, 13)
                   if estimate_run_bytes(meshmod.estimate_counts(lvl, r, scene.mesh.pole_refinement)[0], n_cells)
                   <= 0.8 * have), default=0)
        raise SceneError(label, "mesh.surface_level",
                         f"a mesh of level {s} with {r} layers ({nodes:,} nodes) needs about "
                         f"{need / 2**30:.0f} GiB, more than this machine's {have / 2**30:.0f} GiB can hold; "
                         f"expected at most {top} with mesh.layers = {r}")


if __name__ == "__main__":  # pragma: no cover
    print(reference_markdown(), end="")
