"""Simulation: the one object that owns the device, the arrays and the compiled kernels.

    sim = Simulation(FieldConfig(), [VehicleSpec()], SolverConfig(), device='cpu')
    sim.step({'tank': VehiclePose.from_xy_yaw(-10.0, 0.0, 0.0, speed=5.0)}, dt=0.02)
    grid = sim.trampling_map()

Every entry point (CLI, node, replay, bench, tests) goes through `step`, so all run the same code.
One step flows forward: poses -> vehicle controls -> level-of-detail plan (`LodStage.plan`, from
the viewpoint, an input) -> switches (`LodStage.begin`) -> solver step -> state guard ->
flattened fractions -> billboards (`LodStage.finish`). Outputs read `snapshot()`, taken at most
once per step.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import partial
import logging
import math
import time
from typing import Mapping, Sequence

import numpy as np
import warp as wp

from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehicleControl, VehiclePose
from grass_sim.core.field import bytes_per_blade
from grass_sim.core.inputs import InputLimits, VelocityEstimate
from grass_sim.core.lod import LodConfig, PatchLevels
from grass_sim.core.lod_stage import LodStage
from grass_sim.core.model import build_model, check_field_fits, GrassModel
from grass_sim.core.residency import PatchGrid
from grass_sim.core.snapshot import make_snapshot, Snapshot, SnapshotValidity
from grass_sim.core.state import (
    GrassState,
    MAX_SIM_TIME_S,
    new_state,
    reset_patches,
    reset_state,
)
from grass_sim.core.tiles import TileBox, TileGrid, union
from grass_sim.core.time_steps import MAX_SUBSTEPS, StepClock, TIME_STEP
from grass_sim.core.trampling_map import (
    coarsening_factor,
    DEFAULT_MAX_CELLS,
    MapSampler,
    slow_maps_window,
    TrackAgeMap,
    TRAMPLED_FRACTION,
    TramplingMap,
)
from grass_sim.errors import ParameterError
from grass_sim.solver.solver import SolverTrample, StepStats

log = logging.getLogger('grass_sim')


class _MapCache:
    """The last map of each kind (global, local, window) with its own version counter: a map
    is rebuilt at most once per snapshot version, and its version increases only when its
    content, origin or resolution changed."""

    def __init__(self) -> None:
        self._maps: dict[str, tuple[int, TramplingMap]] = {}
        self._versions: dict[str, int] = {}

    def get(self, key: str, snap_version: int, build) -> TramplingMap:
        cached = self._maps.get(key)
        if cached is not None and cached[0] == snap_version:
            return cached[1]
        return build()

    def put(self, key: str, snap_version: int, data: np.ndarray, origin: tuple[float, float],
            resolution: float) -> TramplingMap:
        cached = self._maps.get(key)
        last = None if cached is None else cached[1]
        if last is not None and last.origin == origin and last.resolution == resolution \
                and np.array_equal(last.data, data):
            grid = last
        else:
            self._versions[key] = self._versions.get(key, 0) + 1
            data.setflags(write=False)
            grid = TramplingMap(data, origin, resolution, self._versions[key])
        self._maps[key] = (snap_version, grid)
        return grid


@dataclass
class StepReport:
    """What one `Simulation.step` did."""

    step_ms: float
    """Wall time of the step [ms] (kernels finished, unless stepped with wait=False)."""
    active_blades: int
    """Blades deformed or springing back."""
    contact_blades: int
    """Blades tested for collision."""
    skipped: list[tuple[str, str]] = field(default_factory=list)
    """Vehicles left out of the step, with the reason."""
    teleported: list[str] = field(default_factory=list)
    """Vehicles re-seeded this step (a `reseed` pose, or a jump from their last pose faster
    than `InputLimits.max_speed`): no velocity, no force this step."""
    repaired_patches: int = 0
    """Patches in which the state guard found non-finite blades after the step and restored
    them (`SolverTrample.repair`); 0 normally."""


def _non_negative(name: str, value) -> float:
    """`value` as a float if it is a number >= 0 (math.inf allowed), else a ParameterError."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value) \
            or value < 0:
        raise ParameterError(f'{name} must be a number >= 0 (seconds), got {value!r}')
    return float(value)


ALL_RESIDENT_BLADES = 4 * 1024 * 1024
"""Fields of at most this many blades are resident whole at build with residency 'auto'."""

RELEASE_EVERY = 50
"""Default `Simulation.release_every`: a check for settled tiles every 50 steps (1 s at
50 Hz), not every step."""

KEEP_S = 15.0
"""Default `Simulation.keep_s` [s of simulated time]: a settled tile stays resident this long
after it was last needed, so that a vehicle or viewpoint that comes back (a circle, a
turn, a window edge it moves along) finds it planted: releasing it at once and planting it
again took about 40-120 ms a tile on a 2-core CPU, in the step. At 5 m/s it keeps at most
the tiles of the last 75 m of path (about 11 MB a tile at the default density)."""

PLANT_AHEAD_S = (0.25, 0.5, 1.0)
"""Default `Simulation.plant_ahead_s` [s]: a step of a lazily resident field that plants
nothing for its vehicles plants at most one tile they (and a viewpoint near them) will need
if they keep their velocity for these times, the soonest first, so that new ground comes one
tile a step ahead of them instead of several in the step that reaches it (about 30-45 ms a
tile on a 2-core CPU). At 5 m/s a new row of 8 m tiles is needed every 80 steps at 50 Hz,
and 1 s ahead overshoots a turn by at most 5 m (less than a tile). It changes no result: a
tile planted early is at rest as it would be when planted later."""

AHEAD_EVERY_M = 0.25
"""Travel [m] (a patch) after which `Simulation._plant_ahead` looks ahead again once it found
everything ahead planted: the look-ahead cost about 0.1-0.2 ms of host time a step (three
shifted reach windows per vehicle), which made a device-resident step on a lazy 1 km field
1.44x the 32 m field's on an H200 host; a row of tiles is 8 m, so a look every patch misses
nothing."""

MAX_LAZY_SIZE = 10_000.0
"""Largest field edge [m] a lazily resident field may have (10 km x 10 km: 10^11 blades
nominal at the default density); a larger field is resident whole (and refused for memory)."""


LOCAL_ORIGIN_FROM = 2048.0
"""A field whose centre lies farther than this from the map origin along an axis [m] (UTM
coordinates) has its device frame centred on it along that axis (`local_origin_of`); a field
nearer keeps the map frame itself there (results as before, bit for bit)."""


def local_origin_of(field: FieldConfig) -> tuple[float, float]:
    """The map-frame (x, y) [m] of the device frame's origin for `field`, float64 on the host:
    per axis, the field's centre where it is farther than `LOCAL_ORIGIN_FROM` from the map
    origin, else 0. Device coordinates then stay within 2,048 m plus the field's half size of
    0 (float32 spacing under 0.5 mm even for a 10 km field), wherever the field is."""
    return tuple(float(c) if abs(c) > LOCAL_ORIGIN_FROM else 0.0 for c in field.center)


def resolve_residency(residency: str, field: FieldConfig, lod: object) -> str:
    """'all' or 'lazy' for a `Simulation`'s `residency` argument (see there); levels of
    detail (`lod`) work with either, so they no longer decide it."""
    if residency not in ('auto', 'all', 'lazy'):
        raise ParameterError(f"residency must be 'auto', 'all' or 'lazy', got {residency!r}")
    fits = max(c * field.cell_size for c in field.cells) <= MAX_LAZY_SIZE + 1e-6
    if residency == 'lazy' and not fits:
        raise ParameterError(f'a lazily resident field is at most {MAX_LAZY_SIZE:,.0f} m a '
                             f'side, got field.size {tuple(field.size)}')
    if residency == 'auto':
        return 'all' if field.blade_count <= ALL_RESIDENT_BLADES or not fits else 'lazy'
    return residency


def resolve_device(device: str | None) -> str:
    """'auto' or None picks CUDA when present, else CPU; 'cuda' fails clearly without a GPU."""
    wp.init()
    text = (device or 'auto').strip().lower()
    if text == 'auto':
        return 'cuda:0' if wp.get_cuda_device_count() > 0 else 'cpu'
    if text.startswith('cuda'):
        if wp.get_cuda_device_count() == 0:
            raise ParameterError('device "cuda" requested but Warp finds no CUDA device')
        return 'cuda:0' if text == 'cuda' else text
    if text == 'cpu':
        return 'cpu'
    raise ParameterError(f'device must be auto, cpu or cuda, got {device!r}')


class Simulation:
    """A field, its vehicles, the solver and the state, on one Warp device."""

    def __init__(self, field: FieldConfig | None = None,
                 vehicles: Sequence[VehicleSpec] | None = None,
                 solver: SolverConfig | None = None, *, device: str | None = 'auto',
                 map_resolution: float | None = None, threads: int | None = None,
                 cull: bool = True, lod: LodConfig | None = None,
                 limits: InputLimits | None = None, map_max_cells: int = DEFAULT_MAX_CELLS,
                 residency: str = 'auto'):
        """Build the model, allocate the state and load the kernels (not deferred to step 1).

        Args:
            field: Field layout; default `FieldConfig()` (2 km x 2 km, lazily resident with
                residency 'auto', as is any field beyond 4 Mi blades).
            vehicles: Vehicles to load; default one `builtin:tank` called 'tank'.
            solver: Solver tuning; default `SolverConfig()`.
            device: 'auto', 'cpu' or 'cuda'.
            map_resolution: Trampling map cell edge [m]; default the patch edge.
            threads: CPU threads per launch (default: cores, at most 4).
            cull: False tests every blade every step (benchmark baseline only).
            lod: Levels of detail from a viewpoint (see `grass_sim.core.lod`); None (the default)
                simulates every patch as blades. With the device-resident step (CUDA) the
                levels run on the device too (`grass_sim.core.lod_device`).
            limits: Input bounds (`grass_sim.core.inputs.InputLimits`; default 50 m/s): a given
                velocity faster than `max_speed` skips the vehicle for the step, a derived one
                (a pose jump) re-seeds it there.
            map_max_cells: Most cells of the global trampling map (`trampling_map()`); a
                bigger trampled area is published coarser (see `trampling_map`).
            residency: Which tiles' blades are in storage (`grass_sim.core.residency`):
                'all' plants the whole field now; 'lazy' plants a tile when a vehicle's reach
                first needs it (memory and cost follow the vehicles: any field size); 'auto'
                (the default) is 'all' for fields of at most `ALL_RESIDENT_BLADES` blades
                and beyond `MAX_LAZY_SIZE` (10 km) a side, else 'lazy'. Levels of detail
                work either way (`grass_sim.core.lod_stage`: on a lazily resident field the
                tiles their blade level needs become resident too). Results are the same
                either way, patch by patch.
        """
        field = field or FieldConfig()
        vehicles = [VehicleSpec()] if vehicles is None else list(vehicles)
        names = [v.name for v in vehicles]
        if len(set(names)) != len(names):
            raise ParameterError(f'vehicle names must be unique, got {names}')
        self.device = resolve_device(device)
        self._map_field = field
        self.local_origin: tuple[float, float] = local_origin_of(field)
        """Map-frame (x, y) [m] of the device frame's origin (`local_origin_of`): the device
        arrays (blade roots, vehicle poses in the control arrays, the model's field) hold
        map-frame positions minus this, subtracted in float64 on the host before anything
        becomes float32, and outputs in the map frame add it back in float64 (maps, markers).
        (0, 0) for a field within 2,048 m of the map origin."""
        ox, oy = self.local_origin
        local_field = field if (ox, oy) == (0.0, 0.0) else field.replace(
            center=(field.center[0] - ox, field.center[1] - oy))
        residency = resolve_residency(residency, field, lod)
        self.residency = residency
        """'all' (every tile planted at build) or 'lazy' (tiles planted when first needed)."""
        if residency == 'all':
            check_field_fits(field, self.device)    # before anything allocates for the field
        self._sampler = MapSampler(field, map_resolution)
        if isinstance(map_max_cells, bool) or not isinstance(map_max_cells, int) \
                or map_max_cells < 1:
            raise ParameterError(f'map.max_cells must be an integer >= 1, got {map_max_cells!r}')
        self.map_max_cells = map_max_cells
        """Most cells of the global trampling map."""
        self.tiles = TileGrid(field)
        """The field's tiles (`grass_sim.core.tiles`): the global map grows by them."""
        with wp.ScopedDevice(self.device):
            self.model: GrassModel = build_model(local_field, vehicles, self.device,
                                                 residency)
            self.solver = SolverTrample(self.model, solver or SolverConfig(), threads=threads,
                                        cull=cull)
            self._state: GrassState = new_state(self.model)
            self.lod: LodStage | None = None if lod is None else LodStage(
                self.model, lod, lazy=residency == 'lazy')
        if limits is not None and not isinstance(limits, InputLimits):
            raise ParameterError('limits must be a grass_sim.core.inputs.InputLimits')
        self.limits = limits or InputLimits()
        """Input bounds (read at every step)."""
        self.repaired_patches = 0
        """Patches the state guard restored since construction (see `StepReport`)."""
        self.release_every = RELEASE_EVERY
        self.keep_s = KEEP_S
        self.time_step = TIME_STEP
        self.real_time = False
        self._clock = StepClock()
        self._fixed_ms = 0.0        # wall time of one fixed step, the latest call's [ms]
        self.plant_ahead_s = PLANT_AHEAD_S
        self._looked_ahead_from: dict[int, np.ndarray] = {}   # where it last found all planted
        self._velocity = {n: VelocityEstimate() for n in names}
        self._poses: dict[str, VehiclePose] = {}
        self._last_controls: list[VehicleControl] = []     # of the last substep
        self._map: TramplingMap | None = None
        self._map_version = 0
        self._trampled: TileBox | None = None
        self._maps = _MapCache()
        self._global_last: tuple | None = None     # (window, factor, resident flat)
        self._resident_flat = np.zeros(0, np.float32)   # of the last snapshot, per patch
        self._released: set[tuple[int, int]] = set()    # tiles released since the global map
        self._drawn: set[int] = set()       # tiles the last drawing needed (`require_patches`)
        # The keep-alive of `release_settled`: simulated seconds stepped since construction
        # (never reset, so a reset keeps what it kept) and, per resident tile, that clock
        # when it was last needed.
        self._clock_s = 0.0
        self._needed_at: dict[int, float] = {}
        self._global_data: np.ndarray | None = None    # of the last global map built
        self._steps = 0
        self._version = 0
        self._validity = SnapshotValidity()
        self._snapshot: Snapshot | None = None

    # -- properties ----------------------------------------------------------------------------

    @property
    def vehicle_names(self) -> list[str]:
        """Names of the vehicles, in model order."""
        return [v.name for v in self.model.vehicles]

    @property
    def field(self) -> FieldConfig:
        """The field's configuration, in the map frame (`model.config` is the same field in
        the device frame, centred `local_origin` less)."""
        return self._map_field

    def to_local(self, xy: Sequence[float]) -> np.ndarray:
        """Map-frame (x, y[, z]) [m] in the device frame (`local_origin` subtracted), float64."""
        out = np.array(xy, dtype=np.float64)
        out[:2] -= self.local_origin
        return out

    @property
    def solver_config(self) -> SolverConfig:
        """The solver's current tuning."""
        return self.solver.config

    @property
    def time(self) -> float:
        """Simulated time since the start or the last reset [s]."""
        return self._state.time

    def set_solver_config(self, config: SolverConfig) -> None:
        """Change precision or constants; takes effect at the next step."""
        if not isinstance(config, SolverConfig):
            raise ParameterError('set_solver_config needs a SolverConfig')
        self.solver.config = config

    # -- stepping settings (checked: a bad value is a one-line ParameterError) ------------------

    @property
    def release_every(self) -> int:
        """Steps between two checks for settled tiles to release (`release_settled`; lazy
        residency only); 0 never."""
        return self._release_every

    @release_every.setter
    def release_every(self, steps: int) -> None:
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
            raise ParameterError(f'release_every must be an integer >= 0 (steps), got {steps!r}')
        self._release_every = steps

    @property
    def keep_s(self) -> float:
        """Simulated time [s] a settled tile stays resident after it was last needed (planted,
        in a vehicle's reach or the blade level's windows, or drawn) before `release_settled`
        may release it (`KEEP_S`); 0 releases it at the first check, math.inf never. Which
        tiles are resident changes no result: a released tile is at rest and is planted again
        as it was."""
        return self._keep_s

    @keep_s.setter
    def keep_s(self, seconds: float) -> None:
        self._keep_s = _non_negative('keep_s', seconds)

    @property
    def real_time(self) -> bool:
        """A real-time caller (the node, whose dt jitters about its rate): each call runs the
        number of steps of about `time_step` nearest to its time due, equal ones ending at the
        call's end (a dt of 0.0199 s is one step, not none, and the next call's 0.0201 s one,
        not two), and at most as many as dt of wall time holds at the last call's cost a step
        (one that falls behind gets longer steps, not ever more of them). False (offline: the
        replay, tests): the exact grid, every step due."""
        return self._real_time

    @real_time.setter
    def real_time(self, on: bool) -> None:
        if not isinstance(on, bool):
            raise ParameterError(f'real_time must be True or False, got {on!r}')
        self._real_time = on

    @property
    def plant_ahead_s(self) -> tuple[float, ...]:
        """Look-ahead times [s] of the planting ahead of the vehicles (`PLANT_AHEAD_S`); ()
        plants only what a step needs."""
        return self._plant_ahead_s

    @plant_ahead_s.setter
    def plant_ahead_s(self, seconds: Sequence[float]) -> None:
        if isinstance(seconds, (str, bytes)) or not isinstance(seconds, Sequence):
            raise ParameterError(f'plant_ahead_s must be a sequence of seconds >= 0, got '
                                 f'{seconds!r}')
        values = tuple(_non_negative('plant_ahead_s', s) for s in seconds)
        if not all(math.isfinite(v) for v in values):
            raise ParameterError(f'plant_ahead_s must be finite seconds, got {seconds!r}')
        self._plant_ahead_s = values

    @property
    def time_step(self) -> float | None:
        """The solver's fixed step [s] (`grass_sim.core.time_steps`; `TIME_STEP`, 0.02 s, by
        default): every `step` runs the fixed steps its dt completes, so results do not
        depend on the rate the poses come at. None: one step of each call's dt (the map then
        depends on dt: the contact is met once a step)."""
        return self._time_step

    @time_step.setter
    def time_step(self, seconds: float | None) -> None:
        if seconds is not None:
            value = _non_negative('time_step', seconds)
            if not 0.0 < value < math.inf:
                raise ParameterError(f'time_step must be a finite number > 0 s (or None: the '
                                     f'caller\'s dt), got {seconds!r}')
            seconds = value
        self._time_step = seconds

    # -- stepping ------------------------------------------------------------------------------

    def _control(self, name: str, pose: VehiclePose, dt: float
                 ) -> tuple[VehicleControl, bool]:
        position = self.to_local(pose.position)       # float64: the device frame
        estimate, turning, teleported = self._velocity[name].update(
            position, dt, self.limits.max_speed, bool(pose.reseed), pose.orientation,
            self.limits.max_yaw_rate)
        if pose.reseed:
            velocity, angular = np.zeros(3), np.zeros(3)
        else:
            # Each velocity the pose does not give is derived from the successive poses.
            velocity = estimate if pose.velocity is None else np.asarray(pose.velocity, float)
            angular = turning if pose.angular_velocity is None else np.asarray(
                pose.angular_velocity, float)
        return VehicleControl(self.model.vehicle_index(name), pose.rotation(), position,
                              velocity, angular), teleported

    def step(self, poses: Mapping[str, VehiclePose], dt: float, *,
             wait: bool = True) -> StepReport:
        """Advance by dt [s] with the given vehicle poses (map frame); others sit out.

        A vehicle with a non-finite pose, velocity or angular velocity, a zero quaternion, a
        given speed above `limits.max_speed` or a given angular rate above
        `limits.max_yaw_rate`, is skipped for this step with a warning; the grass it would
        have touched is left as it was. Velocities a pose does not give are derived from the
        vehicle's successive poses (`core.inputs.VelocityEstimate`). A pose that jumps from the
        vehicle's last one faster than `max_speed` or turns faster than `max_yaw_rate` (or one
        marked `reseed`) re-seeds the vehicle there: no velocity is derived across the jump,
        and it pushes with zero force this step (`report.teleported`). After
        the step the state guard restores any non-finite blade of the patches it touched
        (`report.repaired_patches`, logged). With
        wait=False the step returns once its work is queued on a GPU (reading any output
        waits for it); `step_ms` is then the host's share only, and the guard's check of the
        step is read by the next step or before anything reads the state or an output
        (`snapshot`, `state`, `wait`), which report and log what it restored. On CPU the work
        is done either way.

        The solver steps on a grid of `time_step` (0.02 s; `grass_sim.core.time_steps`):
        a call runs the fixed steps its dt completes (none while less than one is due: the
        state then lags the newest pose by less than a step; a longer dt runs several, at most
        `MAX_SUBSTEPS`, fewer with `real_time`), each moving vehicle's pose interpolated at
        each step's end between the poses given around it, so the map does not depend on the
        rate the poses come at (`test_dt_independence`). Where no vehicle moves the time due
        is one step (hours of recovery stay one step). At dt = time_step each call is one
        step of the given poses, as it has always been. The report sums the steps (most
        blades of any step); the state's contact buffers (`GrassState.num`, ...) are the last
        step's.

        Raises:
            ParameterError: dt is not a finite number > 0, or the step would take the
                simulated time past `MAX_SIM_TIME_S` (1e12 s).
        """
        if not (isinstance(dt, (int, float)) and np.isfinite(dt) and dt > 0):
            raise ParameterError(f'dt must be a finite number > 0 s, got {dt!r}')
        self._check_time_left(float(dt), 'step dt')
        t0 = time.perf_counter()
        valid, skipped = self._valid_poses(poses)
        plan = self._clock.plan(valid, float(dt), self.time_step, self.limits,
                                most=self._most_steps(float(dt)), nearest=self.real_time)
        teleported: list[str] = []
        active = contact = repaired = 0
        for at, length in plan:
            a, c, jumped, r = self._substep(at, length, wait)
            active, contact, repaired = max(active, a), max(contact, c), repaired + r
            teleported += [name for name in jumped if name not in teleported]
        if plan:
            self._fixed_ms = (time.perf_counter() - t0) * 1e3 / len(plan)
        self._steps += 1
        self._clock_s += float(dt)
        if self.residency == 'lazy' and self.release_every \
                and self._steps % self.release_every == 0:
            self.release_settled(self._last_controls)
        if plan:
            self._advance()
        self._note_repaired(repaired)
        return StepReport((time.perf_counter() - t0) * 1e3, active, contact, skipped,
                          teleported, repaired)

    def _valid_poses(self, poses: Mapping[str, VehiclePose]
                     ) -> tuple[dict[str, VehiclePose], list[tuple[str, str]]]:
        """The poses a step can use, and (name, reason) for each vehicle skipped (warned)."""
        valid: dict[str, VehiclePose] = {}
        skipped: list[tuple[str, str]] = []
        for name, pose in poses.items():
            if name not in self._velocity:
                skipped.append((name, 'unknown vehicle'))
                continue
            reason = (pose.problem() or self.limits.speed_problem(pose.velocity)
                      or self.limits.rate_problem(pose.angular_velocity))
            if reason is not None:
                skipped.append((name, reason))
                log.warning('vehicle %s skipped for this step: %s', name, reason)
                continue
            valid[name] = pose
        return valid, skipped

    def _most_steps(self, dt: float) -> int:
        """Most fixed steps a call of dt [s] may run: `MAX_SUBSTEPS`; with `real_time` as many
        as dt of wall time holds at the last call's cost a step (at least 1)."""
        if not self.real_time or self._fixed_ms <= 0.0:
            return MAX_SUBSTEPS
        return max(1, min(MAX_SUBSTEPS, int(dt * 1e3 / self._fixed_ms)))

    def _substep(self, poses: dict[str, VehiclePose], dt: float, wait: bool
                 ) -> tuple[int, int, list[str], int]:
        """One fixed step of dt [s] (`time_step`, see `step`) with validated poses: (active blades,
        contact blades, vehicles re-seeded, patches repaired)."""
        controls, teleported = [], []
        for name, pose in poses.items():
            self._poses[name] = pose
            control, jumped = self._control(name, pose, dt)
            controls.append(control)
            if jumped:
                teleported.append(name)
        used = {self.model.vehicles[c.index].name for c in controls}
        for name, estimate in self._velocity.items():
            if name not in used:       # time passes for a vehicle that sits out a step too
                estimate.elapsed += dt
        clearance = self.solver.config.ground_clearance
        with wp.ScopedDevice(self.device):
            if self.residency == 'lazy':
                self._plant_reach(controls)
            # Levels of detail on the device for the device-resident step (no host round
            # trip in the common step, `grass_sim.core.lod_device`), else on the host.
            on_device = self.lod is not None and self.solver.takes_resident
            plan = None if self.lod is None or on_device \
                else self.lod.plan(controls, self._state.unsettled)
            if plan is not None:
                self.lod.begin(plan, self.model, self._state, clearance)
            # What the solver takes from the plan: the patches it simulates as blades.
            self.solver.blade_level = self.lod.begin_resident(
                controls, self.model, self._state, clearance) if on_device else \
                None if plan is None else self.lod.to_resident(plan.blade_level)
            stats: StepStats = self.solver.step(self._state, controls, float(dt))
            repaired = self.solver.repair(self._state, defer=not wait).size
            if on_device:
                self.solver.refresh(self._state)
                self.lod.finish_resident(self.model, self._state, controls,
                                         self.solver.config, float(dt),
                                         self.solver.step_scalars)
            if plan is not None:
                # The transfers read the flattened fractions; without levels they are summed
                # when an output reads them (`snapshot`), once however many steps went by.
                self.solver.refresh(self._state)
                self.lod.finish(plan, self.model, self._state, controls, self.solver.config,
                                float(dt))
            if wait:
                self.wait()
        self._last_controls = controls
        return stats.active_blades, stats.contact_blades, teleported, repaired

    def _needed_windows(self, controls: Sequence[VehicleControl]
                        ) -> list[tuple[int, int, int, int]]:
        """Grid patch windows whose tiles must be resident this step: every vehicle's reach
        and, with levels of detail, what their blade level may need (`LodStage.blade_windows`:
        around the viewpoint and the vehicles)."""
        windows = self.solver.reach_windows(list(controls))
        if self.lod is not None:
            windows += self.lod.blade_windows(controls)
        return windows

    def _window_tiles(self, window: tuple[int, int, int, int]) -> list[int]:
        """Flat tile indices of the tiles holding a patch of a grid patch window."""
        x0, x1, y0, y1 = window
        k, tiles_x = self.model.pool.ppt, self.model.pool.tiles_x
        return [ty * tiles_x + tx for ty in range(y0 // k, (y1 - 1) // k + 1)
                for tx in range(x0 // k, (x1 - 1) // k + 1)]

    def _plant_reach(self, controls: list[VehicleControl]) -> None:
        """Make the tiles every vehicle can reach this step (and the blade level needs)
        resident (`make_resident`); they count as needed now (the keep-alive of
        `release_settled`)."""
        pool = self.model.pool
        tiles: list[tuple[int, int]] = []
        windows = self._needed_windows(controls)
        for window in windows:
            tiles += [t for t in pool.tiles_in(*window) if t not in tiles]
        if tiles:
            self.make_resident(tiles)
        else:
            self._plant_ahead(controls)
        now = self._clock_s
        for window in windows:
            self._needed_at.update(dict.fromkeys(self._window_tiles(window), now))

    def _plant_ahead(self, controls: Sequence[VehicleControl]) -> None:
        """Plant the first tile not resident of what the moving vehicles of `controls` would
        need (`_needed_windows`) after each of `plant_ahead_s` at their velocity, the viewpoint
        moving with a vehicle within `lod.billboard_far` of it (it follows one), if any."""
        moving = [c for c in controls if not c.stands_still()]
        looked = self._looked_ahead_from
        if moving and len(looked) == len(moving) and all(
                float(np.abs(c.position[:2] - looked.get(c.index, np.inf)).max())
                < AHEAD_EVERY_M for c in moving):
            return              # everything ahead was planted a patch of travel ago
        self._looked_ahead_from = {c.index: c.position[:2].copy() for c in moving}
        pool = self.model.pool
        for ahead in self.plant_ahead_s if moving else ():
            shifted = [dataclasses.replace(c, position=c.position + c.velocity * ahead)
                       for c in moving]
            windows = self.solver.reach_windows(shifted)
            if self.lod is not None:
                windows += self._viewpoint_ahead(moving, ahead)
                if self.lod.config.blades_near_vehicles:
                    r = self.lod.config.vehicle_radius
                    windows += [self.model.layout.patch_range(c.position[:2] - r,
                                                              c.position[:2] + r)
                                for c in shifted]
            for window in windows:
                todo = pool.tiles_in(*window)
                if todo:
                    self.make_resident(todo[:1])
                    self._looked_ahead_from = {}        # more may wait: look again next step
                    return

    def _viewpoint_ahead(self, moving: Sequence[VehicleControl], ahead: float
                         ) -> list[tuple[int, int, int, int]]:
        """The blade level's window around the viewpoint (`LodStage.blade_windows`) moved on
        by `ahead` [s] of the velocity of the first vehicle of `moving` within
        `lod.billboard_far` of it (none: no window)."""
        x, y = self.lod.viewpoint[:2]
        r = self.lod.config.billboard_far
        for c in moving:
            if math.hypot(c.position[0] - x, c.position[1] - y) <= r:
                cx, cy = x + c.velocity[0] * ahead, y + c.velocity[1] * ahead
                w = self.model.layout.patch_range(np.array([cx - r, cy - r]),
                                                  np.array([cx + r, cy + r]))
                return [w] if w[0] < w[1] and w[2] < w[3] else []
        return []

    def make_resident(self, tiles: Sequence[tuple[int, int]]) -> int:
        """Plant the listed tiles (tx, ty) (`grass_sim.core.tiles`) that are not resident, at
        rest, into storage (the state's and solver's arrays grow with the model's); a step
        does this itself for the tiles its vehicles can reach. Returns the tiles planted.

        Raises:
            FieldTooLargeError: The resident tiles would need more memory than the device
                has (the message names the bytes).
        """
        with wp.ScopedDevice(self.device):
            slots, old = self.model.make_resident(list(tiles))
            if not slots:
                return 0
            if self.model.patch_count != old:
                self.solver.grow(self._state, old)
            for slot in slots:
                reset_patches(self.model, self._state, slot.base, slot.base + slot.count)
                self._needed_at[slot.tile] = self._clock_s
            if self.lod is not None:
                self.lod.planted(self.model, self._state, slots)
        self._advance()         # a snapshot's levels not yet read would see the new tiles
        return len(slots)

    def plant_viewpoint(self) -> int:
        """Plant now the tiles the blade level needs around the viewpoint
        (`LodStage.blade_windows` with no vehicle: what the next step would plant), lazy
        residency with levels of detail only; the node does this before it is ready, so that
        its first steps do not (as a field resident whole is planted at build). Changes no
        result. Returns the tiles planted."""
        if self.residency != 'lazy' or self.lod is None:
            return 0
        pool = self.model.pool
        tiles: list[tuple[int, int]] = []
        for window in self.lod.blade_windows([]):
            tiles += [t for t in pool.tiles_in(*window) if t not in tiles]
        with wp.ScopedDevice(self.device):
            planted = self.make_resident(tiles) if tiles else 0
        if planted:
            self._advance()
        return planted

    def require_patches(self, patches: np.ndarray) -> bool:
        """Make the tiles of the listed flat grid patches (py * patches_x + px) resident, as
        drawing them needs their blades (`grass_sim.ros.markers`); True if any was planted
        (the snapshot is then taken anew)."""
        if self.residency == 'all' or len(patches) == 0:
            return False
        px = self.model.layout.patches[0]
        p = np.asarray(patches, dtype=np.int64)
        k = self.model.pool.ppt
        tiles = np.unique(np.stack([(p % px) // k, (p // px) // k], axis=1), axis=0)
        # Kept out of `release_settled` while drawn (else released and planted again in turn).
        self._drawn = {int(y) * self.model.pool.tiles_x + int(x) for x, y in tiles}
        self._needed_at.update((t, self._clock_s) for t in self._drawn)
        todo = [(int(x), int(y)) for x, y in tiles if not self.model.pool.is_resident(x, y)]
        if not todo:
            return False
        self.make_resident(todo)
        self._advance()
        return True

    def release_settled(self, controls: Sequence[VehicleControl] = ()) -> int:
        """Give the tiles whose blades are all as planted again back to the procedural pool
        (lazy residency; `SolverTrample.settled_patches`: at rest upright, with the recovery
        model re-erected and regrown, no billboard springing back), but for those a vehicle of
        `controls` can reach now, those the blade level needs (`LodStage.blade_windows`) and
        those the last drawing needed (`require_patches`), and those needed (so) less than
        `keep_s` of simulated time ago (keep-alive: a tile left behind near the viewpoint is
        not released and planted again as the viewpoint comes back). Their storage is reused
        by the next tiles planted; planted again, they are at rest as they were. A recovered
        blade's pass count (its multipass memory) goes with it, as for a tile never touched.
        A step calls this every `release_every` steps. Returns the tiles released."""
        if self.residency != 'lazy':
            return 0
        pool = self.model.pool
        keep = set(self._drawn)
        for window in self._needed_windows(controls):
            keep.update(self._window_tiles(window))
        now = self._clock_s
        self._needed_at.update((t, now) for t in keep if pool.tile_base[t] >= 0)
        recent = {t for t, at in self._needed_at.items() if now - at < self.keep_s}
        # Only blocks that may go are tested: a trampled tile recovers for hours, and testing
        # every resident blade (about 35 ms for the demo's tiles on a CPU) every
        # `release_every` steps cost more than the step itself.
        busy = self._state.unsettled | (self._state.recovering.numpy() != 0)
        blocks = [s for s in pool.slots if s.tile >= 0 and s.tile not in keep
                  and s.tile not in recent and not busy[s.base:s.base + s.count].any()]
        if not blocks:
            return 0
        with wp.ScopedDevice(self.device):
            settled = self.solver.settled_patches(self._state,
                                                  [(s.base, s.count) for s in blocks])
        if self.lod is not None:
            settled = settled & ~self.lod.unsettled_resident()[:settled.size]
        free = [s.tile for s in blocks if settled[s.base:s.base + s.count].all()]
        if not free:
            return 0
        self._released.update(pool.tile_xy(t) for t in free)
        for t in free:
            self._needed_at.pop(t, None)
        gone = [s for s in pool.slots if s.tile in set(free)]
        with wp.ScopedDevice(self.device):
            self.model.release(free)
            if self.lod is not None:
                self.lod.released(gone)
            self.solver.forget_patches(self._state)
        self._advance()
        return len(free)

    @property
    def resident_tiles(self) -> int:
        """Tiles whose blades are in storage now (`grass_sim.core.residency`)."""
        return self.model.pool.resident_tiles

    @property
    def resident_bytes(self) -> int:
        """Bytes of blade arrays in storage on the device (model and state, the pool's
        capacity: `field.bytes_per_blade` each)."""
        return self.model.blade_count * bytes_per_blade(self.model.segments)

    def wait(self) -> None:
        """Block until every queued step has finished (see `step(..., wait=False)`), and
        restore what the state guard of the last such step found (it was not waited for)."""
        wp.synchronize_device(self.device)
        self._flush_guard()

    def _flush_guard(self) -> None:
        """Finish the state guard a step with wait=False left to run on (`flush_guard`):
        outputs and readers of the state never see a non-finite blade it would restore
        (nothing to do, and no device call, when no check is pending)."""
        self._note_repaired(self.solver.flush_guard(self._state).size)

    def _note_repaired(self, repaired: int) -> None:
        if repaired:
            self.repaired_patches += repaired
            log.warning('state guard: %d patch(es) with non-finite blades restored after the '
                        'step at t = %.3f s', repaired, self._state.time)

    @property
    def state(self) -> GrassState:
        """The grass state (time-varying arrays), as it is: reading it launches nothing, so its
        per-patch flattened fractions (`patch_flat`) are those of the last `snapshot()`; outputs
        read the snapshot."""
        self._flush_guard()
        return self._state

    @state.setter
    def state(self, state: GrassState) -> None:
        """Replace the grass state (e.g. one restored from a copy); the solver keeps nothing
        of the old one for it (what it keeps of a state lives on that state).

        Raises:
            ParameterError: `state` is not a GrassState of this field on this device (the
                current state is kept).
        """
        if not isinstance(state, GrassState) or state.nodes.shape != self._state.nodes.shape \
                or str(state.nodes.device) != str(self._state.nodes.device):
            raise ParameterError(
                f'state must be a GrassState of this field ({self.model.blade_count:,} blades '
                f'on {self.device}), got {type(state).__name__}')
        self._flush_guard()     # a pending find belongs to the state being replaced
        self._state = state
        self._clock.reset()     # its steps start on the new state's clock
        self._advance()

    def advance(self, seconds: float) -> StepReport:
        """Let `seconds` [s] of simulated time pass with no vehicle on the grass: the elastic
        deflection decays, the lodged blades re-erect and the damage regrows (closed form in
        time, `grass_sim.core.recovery`), so one advance(72 * 3600) gives what 72 of an hour
        or 4,320 vehicle-free steps of 60 s give. Only the patches still springing back or
        recovering are visited; upright untouched grass costs nothing.

        Raises:
            ParameterError: seconds is not a finite number >= 0, or it would take the
                simulated time past `MAX_SIM_TIME_S` (1e12 s).
        """
        if isinstance(seconds, bool) or not (isinstance(seconds, (int, float))
                                             and np.isfinite(seconds) and seconds >= 0):
            raise ParameterError(f'advance needs a finite number of seconds >= 0, got '
                                 f'{seconds!r}')
        self._check_time_left(float(seconds), 'advance')
        if seconds == 0:
            return StepReport(0.0, 0, 0)
        with wp.ScopedDevice(self.device):
            self.solver.recover(self._state, self._state.time + float(seconds), force=True)
        report = self.step({}, float(seconds))
        self.release_settled()
        return report

    def time_left(self) -> float:
        """Simulated time [s] still allowed before `MAX_SIM_TIME_S` (`step` and `advance`
        refuse to pass it: the slow model's clock is kept fine only that far,
        `core.state.MAX_SIM_TIME_S`)."""
        return max(0.0, MAX_SIM_TIME_S - self._state.time)

    def _check_time_left(self, seconds: float, what: str) -> None:
        """ParameterError (one line) where `seconds` [s] more would pass MAX_SIM_TIME_S."""
        if not self._state.time + seconds <= MAX_SIM_TIME_S:
            raise ParameterError(
                f'{what} of {seconds:g} s would take the simulated time from '
                f'{self._state.time:g} s past the maximum of {MAX_SIM_TIME_S:g} s')

    def _slow_per_patch(self) -> tuple[object, object]:
        """(mean damage D in [0, 1], hours since the last contact or NaN never) per patch in
        grid order, read from the resident patches (`SolverTrample.slow_maps`)."""
        with wp.ScopedDevice(self.device):
            damage, age = self.solver.slow_maps(self._state)
        age = np.where(age >= 0.0, age, np.nan).astype(np.float32)
        if self.residency == 'all':
            pool = self.model.pool
            return pool.to_grid(damage, 0.0), pool.to_grid(age, np.nan)
        return PatchGrid(self.model.pool, damage, 0.0), PatchGrid(self.model.pool, age, np.nan)

    def _slow_cells(self, bounds: Sequence[float] | None, what: str
                    ) -> tuple[int, int, int, int]:
        if bounds is None:
            self._whole_field(what)
            return 0, 0, self._sampler.width, self._sampler.height
        col0, row0, w, h = self._cells_of(bounds)
        if w * h > self.map_max_cells:
            raise ParameterError(
                f'a {w} x {h} cell window exceeds map.max_cells = {self.map_max_cells:,}')
        return col0, row0, w, h

    def damage_map(self, bounds: Sequence[float] | None = None) -> TramplingMap:
        """Damage on the trampling map's grid: mean D of a cell's blades now, 0..100 (percent
        broken), -1 no grass (`grass_sim.core.recovery`).

        Args:
            bounds: None: the whole field (refused for a lazily resident field of more than
                `map_max_cells` cells); (x0, y0, x1, y1) [m]: the cells covering that
                map-frame rectangle, as `trampling_map(bounds)`.
        """
        col0, row0, w, h = self._slow_cells(bounds, 'damage_map')
        damage, _ = self._slow_per_patch()
        return TramplingMap(self._sampler.sample_window(damage, col0, row0, w, h),
                            self._sampler.cell_origin(col0, row0), self._sampler.resolution,
                            self._version)

    def track_age_map(self, bounds: Sequence[float] | None = None) -> TrackAgeMap:
        """Hours since the last direct contact of any blade of each cell (the freshest one in
        a cell of several patches), -1 never touched or no grass; trampling map grid.
        `bounds` as for `damage_map`."""
        col0, row0, w, h = self._slow_cells(bounds, 'track_age_map')
        _, age = self._slow_per_patch()
        grid, inside = self._sampler.reduce_window(age, col0, row0, w, h, 'min')
        data = np.full(grid.shape, -1.0, dtype=np.float32)
        data[inside] = grid[inside]
        return TrackAgeMap(data, self._sampler.cell_origin(col0, row0),
                           self._sampler.resolution)

    def slow_maps(self, like: TramplingMap | None = None
                  ) -> tuple[TramplingMap, TramplingMap]:
        """What `/grass_sim/damage_map` and `/grass_sim/track_age_map` carry: the damage
        (0..100 percent, -1 no grass) and the track age (whole hours 0..100, -1 never touched
        or no grass) on the grid of the map `like` (default the global map,
        `trampling_map()`; or a window or the local map), coarse cells the MAX damage and the
        MIN age of their cells. Equal to `trampling_map.slow_maps_on(like, damage_map(),
        track_age_map())`, but read from `like`'s window alone."""
        like = self.trampling_map() if like is None else like
        damage, age = self._slow_per_patch()
        return slow_maps_window(self._sampler, damage, age, like)

    def reset(self) -> None:
        """All grass back to rest, the map cleared, time 0, velocity estimates forgotten; the
        slow state too (no lodging, no damage, never touched)."""
        self._flush_guard()     # a pending find belongs to the grass before the reset
        with wp.ScopedDevice(self.device):
            reset_state(self.model, self._state)
            if self.lod is not None:
                self.lod.reset()
        for name in self._velocity:
            self._velocity[name] = VelocityEstimate()
        self._poses.clear()
        self._looked_ahead_from = {}
        self._clock.reset()
        self._last_controls = []
        self._steps = 0
        self._trampled = None
        self._advance()

    # -- the snapshot --------------------------------------------------------------------------

    def _advance(self) -> None:
        """A new version: the last snapshot is no longer current."""
        self._version += 1
        self._validity.current = False
        self._validity = SnapshotValidity()
        self._snapshot = None

    def snapshot(self) -> Snapshot:
        """What the outputs read, as of now (`grass_sim.core.snapshot.Snapshot`).

        Taken at most once per step: until the next step, reset, state replacement or
        viewpoint move, every call returns the same object (no second copy or launch).
        """
        if self._snapshot is not None:
            return self._snapshot
        self._flush_guard()
        with wp.ScopedDevice(self.device):
            self.solver.refresh(self._state)      # the fractions of the patches that moved
            flat = self._state.patch_flat.numpy().copy()
        levels = None if self.lod is None else self._snapshot_levels
        self._resident_flat = flat
        self._note_trampled(flat)
        if self.residency == 'all':
            patch_flat = self.model.pool.to_grid(flat, 0.0)
            field_map = self._field_map(patch_flat)
        else:
            patch_flat = PatchGrid(self.model.pool, flat, 0.0)
            if self._field_fits():
                field_map = partial(self._field_map, patch_flat)
            else:           # a field too big for one map: the global map's window
                field_map = partial(self._snapshot_global, self._version, patch_flat,
                                    self._trampled)
        poses = {name: self._poses.get(name) for name in self.vehicle_names}
        self._snapshot = make_snapshot(
            self._version, self._steps, self._state.time, field_map, patch_flat, poses,
            None if self.lod is None else self.lod.config,
            None if self.lod is None else self._map_viewpoint(), levels, self._state.nodes,
            self._validity)
        return self._snapshot

    def _snapshot_levels(self) -> PatchLevels:
        """The current snapshot's levels (`LodStage.patch_levels`), gathered when first read
        (`Snapshot.levels`): the step itself needs only the levels, not the window's slopes
        and blade-level mask, and on a big field that gather cost about as much as computing
        the levels every step."""
        with wp.ScopedDevice(self.device):
            return self.lod.patch_levels()

    def _map_viewpoint(self) -> tuple[float, float, float]:
        """The level-of-detail viewpoint in the map frame."""
        x, y, yaw = self.lod.viewpoint
        return (x + self.local_origin[0], y + self.local_origin[1], yaw)

    def _field_fits(self) -> bool:
        """Whether the whole field's map has at most `map_max_cells` cells."""
        return self._sampler.width * self._sampler.height <= self.map_max_cells

    def _whole_field(self, what: str) -> None:
        """Refuse a whole-field output of a lazily resident field bigger than `map_max_cells`
        cells (it would allocate arrays the size of the nominal field)."""
        if self.residency == 'lazy' and not self._field_fits():
            raise ParameterError(
                f'{what} of the whole field ({self._sampler.width:,} x '
                f'{self._sampler.height:,} cells) exceeds map.max_cells = '
                f'{self.map_max_cells:,}: pass a window (bounds) of it')

    def _snapshot_global(self, version: int, patch_flat, box: TileBox | None
                         ) -> TramplingMap:
        """The snapshot's map of a field too big for one map: the global map
        (`trampling_map()`) as of that snapshot (rebuilt from its own values when the
        simulation moved on since)."""
        if self._snapshot is not None and self._snapshot.version == version:
            return self.trampling_map()
        box, window, factor = self._global_window(box)
        data = self._sampler.sample_coarse(patch_flat, window, factor)
        data.setflags(write=False)
        return TramplingMap(data, self._sampler.cell_origin(window[0], window[1]),
                            self._sampler.resolution * factor, version)

    def _field_map(self, patch_flat) -> TramplingMap:
        """The whole field's map (the snapshot's `trampling_map`), a new version only when its
        content changed."""
        data = self._sampler.sample(patch_flat)
        if self._map is None or not np.array_equal(data, self._map.data):
            self._map_version += 1
            self._map = TramplingMap(data, self._sampler.origin, self._sampler.resolution,
                                     self._map_version)
        return self._map

    # -- level of detail -----------------------------------------------------------------------

    def set_viewpoint(self, x: float, y: float, yaw: float = 0.0) -> None:
        """Place the level-of-detail viewpoint (map frame x, y [m], heading yaw [rad]).

        An input: takes effect at the next step (and in the next `snapshot()`); ignored when
        the simulation has no `lod`.
        """
        if self.lod is None:
            return
        for name, v in (('x', x), ('y', y)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                raise ParameterError(f'viewpoint {name} must be a finite number, got {v!r}')
        lx, ly = self.to_local((x, y))
        if self.lod.set_viewpoint(float(lx), float(ly), yaw):
            self._advance()

    def patch_levels(self) -> PatchLevels | None:
        """Per-patch levels for drawing, or None without `lod`.

        Returns a `grass_sim.core.lod.PatchLevels`: (patches_y, patches_x) arrays `level` (int8,
        0 blades, 1 billboard, 2 ground), `blade_alpha`, `billboard_alpha`, `ground_alpha`
        (float32 vertex alphas of eqs. 2, 1/5 and 4), `blade_count` (int32 K of eq. 3: draw the
        patch's blades `lod.draw_order[:K]`), `slope` ((py, px, 3) float32 billboard slope in
        units of the patch's mean rest height, map frame; top edge at centre + height * slope,
        heights from `patch_state`), `simulated` (bool, blade level in the last step),
        `distance` [m], and `cell_visible` ((cells_y, cells_x) bool, False where the field of
        view culls the cell; `visible` expands it per patch). Alphas and K are 0 in culled cells.
        """
        return self.snapshot().levels

    # -- outputs -------------------------------------------------------------------------------

    def patch_flattened(self, window: Sequence[int] | None = None) -> np.ndarray:
        """Mean flattened fraction per patch, float32 in [0, 1], row index = y.

        Args:
            window: (x0, x1, y0, y1): the grid patches [x0, x1) x [y0, y1) (patch (0, 0) at
                the field's lower-left corner, `FieldLayout`), clipped to the field, giving a
                (y1 - y0, x1 - x0) array (patches not resident are at rest: 0). None: the
                whole (patches_y, patches_x) grid, refused for a lazily resident field of more
                than `map_max_cells` patches.
        """
        px, py = self.model.layout.patches
        flat = self.snapshot().patch_flat
        if window is None:
            self._whole_field('patch_flattened')
            return np.asarray(flat).reshape(py, px)
        try:
            x0, x1, y0, y1 = (int(v) for v in window)
        except (TypeError, ValueError):
            raise ParameterError(f'window must be (x0, x1, y0, y1) patch indices, got '
                                 f'{window!r}') from None
        x0, x1 = min(max(x0, 0), px), min(max(x1, 0), px)
        y0, y1 = min(max(y0, 0), py), min(max(y1, 0), py)
        x1, y1 = max(x0, x1), max(y0, y1)
        if isinstance(flat, PatchGrid):
            return flat.window(y0, y1, x0, x1)
        return flat.reshape(py, px)[y0:y1, x0:x1]

    def _note_trampled(self, flat: np.ndarray) -> None:
        """Grow the trampled tile window by the tiles of patches flattened now (`flat`: per
        resident patch)."""
        hit = flat >= TRAMPLED_FRACTION          # NaN compares False: not trampled
        if hit.any():
            self._trampled = union(self._trampled, self.model.pool.tile_box(hit))

    @property
    def trampled_tiles(self) -> TileBox | None:
        """Tile window [tx0, tx1) x [ty0, ty1) of everything trampled since the start or the
        last reset (a patch counts once its mean flattened fraction reached
        `TRAMPLED_FRACTION`); None before anything was. It never shrinks until a reset, also
        when the grass recovers, so the global map keeps its extent."""
        self.snapshot()
        return self._trampled

    def trampling_map(self, bounds: str | Sequence[float] | None = None) -> TramplingMap:
        """The trampling map as of now, in the map frame.

        Args:
            bounds: What it covers:

                * None (the default; what `/grass_sim/trampling_map` publishes): the global
                  map, the bounding box of the tiles (`grass_sim.core.tiles`) trampled since
                  the start or the last reset (`trampled_tiles`), cut at the field's edge.
                  Before anything is trampled it is the one tile holding the field's centre
                  (upright grass, 0), so consumers always get a valid map. When the box holds
                  more than `map_max_cells` cells at the map resolution, the map coarsens by
                  the smallest power of 2, f, that fits (`resolution` = f * map resolution);
                  a coarse cell is the MAX of its f x f cells (a trampled spot is never
                  averaged away; -1 only where all are -1). Its version increases whenever
                  its content, origin or resolution changes.
                * 'field': the whole field at the map resolution, uncapped (small fields,
                  tests; the snapshot's `trampling_map`); refused for a lazily resident field
                  of more than `map_max_cells` cells.
                * (x0, y0, x1, y1): the cells of the map grid (cell (0, 0) at the field's
                  lower-left corner) covering that map-frame rectangle [m], at the map
                  resolution, -1 outside the field; refused beyond `map_max_cells` cells.
        """
        snap = self.snapshot()
        if isinstance(bounds, str) and bounds == 'field':
            self._whole_field("trampling_map('field')")
            return snap.trampling_map
        if bounds is None:
            return self._maps.get('global', snap.version, self._global_map)
        return self._window_map(self._cells_of(bounds), 'window')

    def _cells_of(self, bounds: Sequence[float]) -> tuple[int, int, int, int]:
        """(col0, row0, width, height) of the map grid cells covering map-frame bounds
        (x0, y0, x1, y1) [m]."""
        try:
            x0, y0, x1, y1 = (float(v) for v in bounds)
        except (TypeError, ValueError):
            raise ParameterError(f"bounds must be None, 'field' or (x0, y0, x1, y1) [m], "
                                 f'got {bounds!r}') from None
        if not all(np.isfinite((x0, y0, x1, y1))) or x1 <= x0 or y1 <= y0:
            raise ParameterError(f'bounds must be finite with x1 > x0 and y1 > y0 [m], '
                                 f'got {bounds!r}')
        return self._sampler.window_of(x0, y0, x1, y1)

    def local_trampling_map(self, center: Sequence[float], size: float) -> TramplingMap:
        """A size x size [m] window of the map around a map-frame point, at the map resolution
        (what `/grass_sim/local_trampling_map` publishes, centred on a vehicle).

        The window is n = max(1, round(size / resolution)) cells a side, on the cells of the
        global map's grid, its centre within half a cell of `center` on each axis; cells
        outside the field are -1 (unknown). Its version increases whenever its content or
        origin changes.

        Raises:
            ParameterError: `center` is not a finite (x, y), `size` not > 0, or the window
                would hold more than `map_max_cells` cells.
        """
        try:
            cx, cy = (float(v) for v in list(center)[:2])
        except (TypeError, ValueError):
            raise ParameterError(f'center must be a map-frame (x, y) [m], got {center!r}') \
                from None
        if not (np.isfinite(cx) and np.isfinite(cy)):
            raise ParameterError(f'center must be finite, got {center!r}')
        if isinstance(size, bool) or not isinstance(size, (int, float)) \
                or not np.isfinite(size) or size <= 0:
            raise ParameterError(f'map.local_size must be a finite number > 0 m, got {size!r}')
        res = self._sampler.resolution
        n = max(1, int(round(min(size / res, 1e9))))       # the ratio may overflow
        ox, oy = self._sampler.origin
        col0 = int(round((cx - ox) / res - 0.5 * n))
        row0 = int(round((cy - oy) / res - 0.5 * n))
        self.snapshot()
        return self._window_map((col0, row0, n, n), 'local')

    def _window_map(self, window: tuple[int, int, int, int], key: str) -> TramplingMap:
        col0, row0, w, h = window
        if w * h > self.map_max_cells:
            raise ParameterError(
                f'a {w} x {h} cell window exceeds map.max_cells = {self.map_max_cells:,}')
        snap = self.snapshot()
        data = self._sampler.sample_window(snap.patch_flat, col0, row0, w, h)
        return self._maps.put(key, snap.version, data, self._sampler.cell_origin(col0, row0),
                              self._sampler.resolution)

    def _global_window(self, box: TileBox | None
                       ) -> tuple[TileBox, tuple[int, int, int, int], int]:
        """(tile box, map grid window, coarsening factor) of the global map of the trampled
        tiles `box` (None: the tile holding the field's centre)."""
        if box is None:
            tx, ty = self.tiles.tile_of(*self.field.center)
            box = (tx, tx + 1, ty, ty + 1)
        window = self._sampler.window_of(*self.tiles.bounds(box))
        return box, window, coarsening_factor(window[2], window[3], self.map_max_cells)

    def _global_map(self) -> TramplingMap:
        snap = self.snapshot()
        box, window, factor = self._global_window(self._trampled)
        data = self._global_update(snap.patch_flat, box, window, factor)
        return self._maps.put('global', snap.version, data,
                              self._sampler.cell_origin(window[0], window[1]),
                              self._sampler.resolution * factor)

    def _global_update(self, patch_flat, box: TileBox,
                       window: tuple[int, int, int, int], factor: int) -> np.ndarray:
        """The global map's cells: rebuilt whole when its window or factor changed, else only
        the coarse cells over the tiles whose patches changed since the last build (compared
        per resident patch), so the cost follows the vehicles, not the trampled area."""
        last = self._global_last
        flat = self._resident_flat
        self._global_last = (window, factor, flat)
        released, self._released = self._released, set()
        if last is None or last[0] != window or last[1] != factor:
            data = self._sampler.sample_coarse(patch_flat, window, factor)
            self._global_data = data
            return data
        old = np.zeros_like(flat)
        n = min(old.size, last[2].size)
        old[:n] = last[2][:n]
        moved = ~((flat == old) | (np.isnan(flat) & np.isnan(old)))
        tiles = {(int(tx), int(ty)) for tx, ty in self.model.pool.tiles_of(moved)} | released
        if not tiles:
            return self._global_data
        data = self._global_data.copy()
        col0, row0, width, height = window
        ch, cw = data.shape
        for tx, ty in sorted(tiles):
            if not (box[0] <= tx < box[1] and box[2] <= ty < box[3]):
                continue                  # below the trampled threshold, outside the map
            c, r, w, h = self._sampler.window_of(
                *self.tiles.bounds((int(tx), int(tx) + 1, int(ty), int(ty) + 1)))
            cc0, cr0 = max(0, (c - col0) // factor), max(0, (r - row0) // factor)
            cc1 = min(cw, -(-(c - col0 + w) // factor))
            cr1 = min(ch, -(-(r - row0 + h) // factor))
            if cc0 >= cc1 or cr0 >= cr1:
                continue
            sub = (col0 + cc0 * factor, row0 + cr0 * factor,
                   min((cc1 - cc0) * factor, width - cc0 * factor),
                   min((cr1 - cr0) * factor, height - cr0 * factor))
            data[cr0:cr1, cc0:cc1] = self._sampler.sample_coarse(patch_flat, sub, factor)
        self._global_data = data
        return data

    def blade_vertices(self) -> np.ndarray:
        """All stored blades' vertices, (model.blade_count, segments + 1, 3) float32 [m] in
        the device frame (the map frame less `local_origin`), in storage order
        (`grass_sim.core.residency`; roots `model.host_root`): the resident tiles' blades."""
        return np.ascontiguousarray(self.snapshot().blade_nodes().transpose(1, 0, 2))

    def blade_segments(self, center_xy: Sequence[float], radius: float,
                       max_blades: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Blades whose roots lie within radius [m] of a map-frame point, nearest first (their
        tiles are made resident first with lazy residency: `require_patches`).

        Returns:
            (points, flattened): (k, segments + 1, 3) float32 vertices in the device frame
            (the map frame less `local_origin`, the map frame itself for a field within 2 km
            of the map origin) and (k,) float32 flattened fractions in [0, 1].
        """
        layout = self.model.layout
        c = self.to_local(np.asarray(center_xy, dtype=np.float64)[:2])
        x0, x1, y0, y1 = layout.patch_range(c - radius, c + radius)
        if x0 >= x1 or y0 >= y1:
            n = self.model.segments + 1
            return np.zeros((0, n, 3), np.float32), np.zeros(0, np.float32)
        if self.residency == 'lazy':
            px = layout.patches[0]
            k = self.model.pool.ppt
            tx = np.arange(x0 // k, (x1 - 1) // k + 1) * k      # a patch of every tile
            ty = np.arange(y0 // k, (y1 - 1) // k + 1) * k
            self.require_patches((ty[:, None] * px + tx[None, :]).ravel())
        patches = self.model.pool.window(x0, x1, y0, y1).ravel()
        ids = self.model.pool.blades_of(patches[patches >= 0])
        d2 = ((self.model.host_root[ids, :2] - c) ** 2).sum(axis=1)
        keep = d2 <= radius * radius
        ids, d2 = ids[keep], d2[keep]
        order = np.argsort(d2, kind='stable')
        if max_blades is not None:
            order = order[:max_blades]
        ids = np.sort(ids[order])
        nodes = self.snapshot().blade_nodes(ids)
        rest_tip = self.model.rest_tip_z.numpy()[ids]
        flat = np.clip(1.0 - nodes[-1, :, 2] / np.maximum(rest_tip, 1e-6), 0.0, 1.0)
        return np.ascontiguousarray(nodes.transpose(1, 0, 2)), flat.astype(np.float32)

    def patch_state(self) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
        """(centres (P, 2) map frame [m], patch edge [m], flattened (P,), rest height (P,));
        centres float32, float64 when `local_origin` is not (0, 0)."""
        if not hasattr(self, '_patch_heights'):
            bpp = self.model.layout.blades_per_patch
            tips = self.model.rest_tip_z.numpy().reshape(-1, bpp)
            self._patch_heights = self.model.pool.to_grid(tips.mean(axis=1).astype(np.float32))
            centers = self.model.layout.patch_centers()
            if self.local_origin != (0.0, 0.0):
                centers = centers.astype(np.float64) + np.asarray(self.local_origin)
            self._patch_centers = centers
        return (self._patch_centers, self.model.config.patch_size,
                self.snapshot().patch_flat.astype(np.float32), self._patch_heights)

    def vehicle_triangles(self, name: str) -> np.ndarray:
        """The vehicle's triangles, (T, 3, 3) float32 in the vehicle frame [m]."""
        return self.model.vehicles[self.model.vehicle_index(name)].triangles

    def vehicle_pose(self, name: str) -> VehiclePose | None:
        """The last pose applied to this vehicle, or None."""
        return self._poses.get(name)
