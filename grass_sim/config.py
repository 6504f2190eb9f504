"""Configuration of the field and the solver: plain dataclasses, validated on construction.

Every number has a unit in its docstring; every out-of-range value raises `ParameterError`
naming the parameter, so the CLI, the node and the tests report the same one-line reason.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
import functools
import math
from typing import Any

from grass_sim.core.recovery import RecoveryProfile, RUNNING_GEARS, vehicle_defaults
from grass_sim.errors import ParameterError
from grass_sim.tolerances import CELL_ROUNDING, GROUND_CLEARANCE

PRECISIONS = ('auto', '0', '1', '2', '3', '4', '5', '6', '7', '8', 'exact')
"""Collision precision: `auto` (boxes down to `precision_size`), an OBB-tree depth (0 = root
box only) or `exact` (triangles)."""

EXACT_DEPTH = 1 << 30
"""Internal depth used for `exact`: deeper than any tree, so the descent ends at the leaves."""

AUTO_DEPTH = -(1 << 30)
"""Internal value of `auto`: each segment descends the tree until the node's box is no larger
than `SolverConfig.precision_size` (or is a leaf); never a depth (`ObbTree.cut` refuses it)."""

PRECISION_SIZE = 0.3
"""Default `precision_size` [m]: the largest edge of a box where `auto` stops. The tallest blade
of the default field (`FieldConfig.height_range` max): a terminal box is no longer than a blade,
so it follows a track's or wheel's outline within a blade's length. Measured (BENCHMARKS.md,
"Precision by size"): on the tank the map against `exact` is as close from 0.2 to 0.6 m and
closer than precision 3; at 1 m it falls back to precision 3's."""


def _positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ParameterError(f'{name} must be a finite number > 0, got {value!r}')


def _range(name: str, pair: tuple[float, float]) -> None:
    lo, hi = pair
    _positive(f'{name}[0]', lo)
    _positive(f'{name}[1]', hi)
    if lo > hi:
        raise ParameterError(f'{name} must be (min, max) with min <= max, got {pair!r}')


def _real(value: Any) -> bool:
    """A finite int or float (not a bool: True is no length)."""
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value))


def _check_types(config: Any, prefix: str) -> None:
    """Refuse values of the wrong kind before the range checks compare them: a float field
    must hold a finite number, an int field an integer, a tuple field that many finite numbers.
    The annotations (strings, see `from __future__ import annotations`) say which is which."""
    for f in dataclasses.fields(config):
        value, kind = getattr(config, f.name), str(f.type)
        name = f'{prefix}{f.name}'
        if kind == 'float' and not _real(value):
            raise ParameterError(f'{name} must be a finite number, got {value!r}')
        if kind == 'int' and (isinstance(value, bool) or not isinstance(value, int)):
            raise ParameterError(f'{name} must be an integer, got {value!r}')
        if kind.startswith('tuple[float'):
            length = kind.count('float')
            if (not isinstance(value, (tuple, list)) or len(value) != length
                    or not all(_real(v) for v in value)):
                raise ParameterError(f'{name} must be {length} finite numbers, got {value!r}')


def parse_precision(value: Any) -> int:
    """Return the internal precision for a value ('auto', int 0..8 or 'exact'): AUTO_DEPTH,
    the tree depth or EXACT_DEPTH; raise ParameterError otherwise."""
    text = str(value).strip().lower()
    if isinstance(value, bool) or text not in PRECISIONS:
        raise ParameterError(f'precision must be "auto", 0..8 or "exact", got {value!r}')
    if text == 'auto':
        return AUTO_DEPTH
    return EXACT_DEPTH if text == 'exact' else int(text)


def precision_name(depth: int) -> str:
    """Inverse of `parse_precision`: 'auto', 'exact' or the depth as text."""
    if depth == AUTO_DEPTH:
        return 'auto'
    return 'exact' if depth >= EXACT_DEPTH else str(depth)


@dataclass(frozen=True)
class FieldConfig:
    """Static layout of the grass field in the `map` frame (metres, z up, ground at z = 0)."""

    size: tuple[float, float] = (2000.0, 2000.0)
    """Field extent along x and y [m]; the default 2 km x 2 km (4.1 x 10^9 blades nominal)
    is large enough that a robot does not drive off it: `Simulation`'s residency 'auto'
    makes it lazily resident (only the tiles a vehicle or the drawing needs are planted, so
    memory and cost follow the vehicles). Fields up to 10 km x 10 km work; a field of at
    most 4 Mi blades (e.g. 32 m x 32 m, the benchmarks' default scene) is resident whole."""
    center: tuple[float, float] = (0.0, 0.0)
    """Field centre in the map frame [m]."""
    cell_size: float = 1.0
    """Edge of a square cell, the unit of culling [m]."""
    patches_per_cell: int = 4
    """Patches along each cell edge (4 gives 4 x 4 patches of 0.25 m)."""
    blades_per_cell: int = 1024
    """Blades per cell; must be (patches_per_cell * k)^2 so that patches hold k x k blades."""
    segments: int = 4
    """Skeleton segments per blade (n in the paper)."""
    height_range: tuple[float, float] = (0.12, 0.30)
    """Blade rest height, uniform in [min, max] [m]."""
    width_range: tuple[float, float] = (0.004, 0.008)
    """Blade width, uniform in [min, max] [m] (drawing only)."""
    stiffness_range: tuple[float, float] = (0.8, 1.2)
    """Relative blade stiffness, uniform in [min, max] (1 = nominal); divides the bend offset."""
    lean_max: float = 0.15
    """Largest random rest lean of a blade from vertical [rad]."""
    seed: int = 7
    """Random seed for planting: same seed, same field."""

    def __post_init__(self) -> None:
        _check_types(self, 'field.')
        _positive('field.size[0]', self.size[0])
        _positive('field.size[1]', self.size[1])
        for i, c in enumerate(self.center):
            if not math.isfinite(c):
                raise ParameterError(f'field.center[{i}] must be finite, got {c!r}')
        _positive('field.cell_size', self.cell_size)
        if not isinstance(self.patches_per_cell, int) or self.patches_per_cell < 1:
            raise ParameterError(
                f'field.patches_per_cell must be an integer >= 1, got {self.patches_per_cell!r}')
        if not isinstance(self.blades_per_cell, int) or self.blades_per_cell < 1:
            raise ParameterError(
                f'field.blades_per_cell must be an integer >= 1, got {self.blades_per_cell!r}')
        side = math.isqrt(self.blades_per_cell)
        if side * side != self.blades_per_cell or side % self.patches_per_cell:
            raise ParameterError(
                'field.blades_per_cell must be a square (patches_per_cell * k)^2, e.g. 1024 '
                f'for 4 patches per cell edge; got {self.blades_per_cell}')
        if not isinstance(self.segments, int) or not 1 <= self.segments <= 16:
            raise ParameterError(
                f'field.segments must be an integer in [1, 16], got {self.segments!r}')
        _range('field.height_range', self.height_range)
        _range('field.width_range', self.width_range)
        _range('field.stiffness_range', self.stiffness_range)
        if not (0.0 <= self.lean_max < math.pi / 2):
            raise ParameterError(f'field.lean_max must be in [0, pi/2) rad, got {self.lean_max!r}')
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ParameterError(f'field.seed must be an integer >= 0, got {self.seed!r}')

    @functools.cached_property
    def cells(self) -> tuple[int, int]:
        """Number of cells along x and y (the size is rounded up to whole cells)."""
        return (max(1, math.ceil(self.size[0] / self.cell_size - CELL_ROUNDING)),
                max(1, math.ceil(self.size[1] / self.cell_size - CELL_ROUNDING)))

    @functools.cached_property
    def blades_per_cell_side(self) -> int:
        """Blades along a cell edge (32 for 1024 blades per cell)."""
        return math.isqrt(self.blades_per_cell)

    @functools.cached_property
    def blades_per_patch_side(self) -> int:
        """Blades along a patch edge (8 by default)."""
        return self.blades_per_cell_side // self.patches_per_cell

    @functools.cached_property
    def patch_size(self) -> float:
        """Edge of a square patch [m]."""
        return self.cell_size / self.patches_per_cell

    @functools.cached_property
    def blade_count(self) -> int:
        """Blades in the whole field."""
        cx, cy = self.cells
        return cx * cy * self.blades_per_cell

    @functools.cached_property
    def origin(self) -> tuple[float, float]:
        """Map-frame position of the field's lower-left corner [m]."""
        cx, cy = self.cells
        return (self.center[0] - 0.5 * cx * self.cell_size,
                self.center[1] - 0.5 * cy * self.cell_size)

    def replace(self, **changes: Any) -> 'FieldConfig':
        """Return a copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class SolverConfig:
    """Tuning of collision, propagation and bending; all may change between steps."""

    precision: int = AUTO_DEPTH
    """`AUTO_DEPTH` (the default: boxes down to `precision_size`), the OBB-tree depth of the
    collision test (0 = root box), or `EXACT_DEPTH` for triangles (see `parse_precision`)."""
    precision_size: float = PRECISION_SIZE
    """At `auto` precision a segment's descent ends at the first box it meets whose largest
    edge is at most this long [m] (or at a leaf); ignored at the other precisions."""
    attenuation: float = 0.5
    """att of the propagation: a child receives att times its parent's force component."""
    life_threshold: float = 0.5
    """L of the propagation: a blade whose force magnitude is <= L is dead [m/s]."""
    max_generations: int = 8
    """Most generations the force spreads from the directly hit blades."""
    bend_gain: float = 0.012
    """Scale from force (speed times normal) [m/s] to the base offset of eq. 10 [m] per step."""
    weight_m: float = 1.0
    """m of eq. 11-12: the cubic weight P(s) = m s^3 / 6 + a s^2 + b s + c."""
    weight_a: float = 0.25
    """a of eq. 11-12."""
    weight_b: float = 0.5
    """b of eq. 11-12."""
    weight_c: float = 0.05
    """c of eq. 11-12."""
    spring_tau: float = 0.25
    """Time constant of the elastic spring-back toward the lodged rest pose [s]."""
    plasticity: float = 0.9
    """Fraction of a contact's tilt that a blade keeps as lodging once the vehicle has gone."""
    eqn_min: float = 0.25
    """An equivalent normal shorter than this is replaced by the hit box face's normal."""
    ground_clearance: float = GROUND_CLEARANCE
    """Lowest height a blade vertex may take [m] (the pressed mat of grass)."""
    recovery: RecoveryProfile = field(default_factory=RecoveryProfile)
    """Constants of the slow model: yield, lodging, re-erection, damage (`grass.profile`,
    `grass.<constant>`; `grass_sim.core.recovery`). `plasticity` caps the lodged angle at that
    share of the contact tilt."""

    def __post_init__(self) -> None:
        _check_types(self, '')
        if self.precision not in (AUTO_DEPTH, EXACT_DEPTH) and not (
                isinstance(self.precision, int) and 0 <= self.precision <= 8):
            raise ParameterError(
                f'precision must be "auto", 0..8 or "exact", got {self.precision!r}')
        if not (0.0 < self.precision_size <= 100.0):
            raise ParameterError(
                f'precision_size must be in (0, 100] m, got {self.precision_size!r}')
        if not (0.0 <= self.attenuation <= 1.0):
            raise ParameterError(f'attenuation (att) must be in [0, 1], got {self.attenuation!r}')
        if not (math.isfinite(self.life_threshold) and self.life_threshold >= 0.0):
            raise ParameterError(
                f'life_threshold (L) must be a finite number >= 0, got {self.life_threshold!r}')
        if not isinstance(self.max_generations, int) or not 0 <= self.max_generations <= 64:
            raise ParameterError(
                f'max_generations must be an integer in [0, 64], got {self.max_generations!r}')
        _positive('bend_gain', self.bend_gain)
        for name in ('weight_m', 'weight_a', 'weight_b', 'weight_c'):
            if not math.isfinite(getattr(self, name)):
                raise ParameterError(f'{name} must be finite, got {getattr(self, name)!r}')
        _positive('spring_tau', self.spring_tau)
        if not (0.0 <= self.plasticity <= 1.0):
            raise ParameterError(f'plasticity must be in [0, 1], got {self.plasticity!r}')
        if not (0.0 <= self.eqn_min <= 1.0):
            raise ParameterError(f'eqn_min must be in [0, 1], got {self.eqn_min!r}')
        if not (0.0 <= self.ground_clearance < 0.05):
            raise ParameterError(
                f'ground_clearance must be in [0, 0.05) m, got {self.ground_clearance!r}')
        if not isinstance(self.recovery, RecoveryProfile):
            raise ParameterError('recovery must be a grass_sim.core.recovery.RecoveryProfile')

    def replace(self, **changes: Any) -> 'SolverConfig':
        """Return a copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class VehicleSpec:
    """A vehicle to load: its mesh source and placement in its own frame."""

    name: str = 'tank'
    """Vehicle name (the node's vehicle list entry)."""
    mesh: str = 'builtin:tank'
    """Mesh path (STL, OBJ, PLY, GLB, ...) or `builtin:tank`."""
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Scale applied to the mesh vertices, per axis."""
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Translation applied after scaling, in the vehicle frame [m]."""
    leaf_size: int = 4
    """Most triangles in an OBB-tree leaf."""
    extra: dict = field(default_factory=dict, compare=False)
    """Adapter data (topic, message type, ...) that the core ignores."""
    mass_kg: float | None = None
    """Vehicle mass [kg] (the ground pressure of the slow model); None: the built-in vehicle's
    (`core.recovery.BUILTIN_VEHICLES`: tank 60 t), else 1 t."""
    running_gear: str | None = None
    """`tracked` or `wheeled` (speed raises a wheeled vehicle's impact far more); None: the
    built-in vehicle's, else wheeled."""

    def __post_init__(self) -> None:
        if self.mass_kg is not None and not (_real(self.mass_kg) and self.mass_kg > 0):
            raise ParameterError(f'vehicle {self.name}: mass_kg must be a finite number > 0 kg, '
                                 f'got {self.mass_kg!r}')
        if self.running_gear is not None and self.running_gear not in RUNNING_GEARS:
            raise ParameterError(f'vehicle {self.name}: running_gear must be tracked or wheeled,'
                                 f' got {self.running_gear!r}')

    @property
    def resolved_mass_kg(self) -> float:
        """The mass [kg], given or the default for the mesh."""
        return float(self.mass_kg) if self.mass_kg is not None else vehicle_defaults(self.mesh)[0]

    @property
    def tracked(self) -> bool:
        """Whether the running gear, given or the mesh's default, is tracked."""
        gear = self.running_gear or vehicle_defaults(self.mesh)[1]
        return gear == 'tracked'
