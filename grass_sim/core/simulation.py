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

from dataclasses import dataclass, field
import logging
import time
from typing import Mapping, Sequence

import numpy as np
import warp as wp

from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehicleControl, VehiclePose
from grass_sim.core.inputs import InputLimits, VelocityEstimate
from grass_sim.core.lod import LodConfig, PatchLevels
from grass_sim.core.lod_stage import LodStage
from grass_sim.core.model import build_model, check_field_fits, GrassModel
from grass_sim.core.snapshot import make_snapshot, Snapshot, SnapshotValidity
from grass_sim.core.state import GrassState, new_state, reset_state
from grass_sim.core.trampling_map import MapSampler, TramplingMap
from grass_sim.errors import ParameterError
from grass_sim.solver.solver import SolverTrample, StepStats

log = logging.getLogger('grass_sim')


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
                 limits: InputLimits | None = None):
        """Build the model, allocate the state and load the kernels (not deferred to step 1).

        Args:
            field: Field layout; default `FieldConfig()` (32 m x 32 m, 1,048,576 blades).
            vehicles: Vehicles to load; default one `builtin:tank` called 'tank'.
            solver: Solver tuning; default `SolverConfig()`.
            device: 'auto', 'cpu' or 'cuda'.
            map_resolution: Trampling map cell edge [m]; default the patch edge.
            threads: CPU threads per launch (default: cores, at most 4).
            cull: False tests every blade every step (benchmark baseline only).
            lod: Levels of detail from a viewpoint (see `grass_sim.core.lod`); None (the default)
                simulates every patch as blades.
            limits: Input bounds (`grass_sim.core.inputs.InputLimits`; default 50 m/s): a given
                velocity faster than `max_speed` skips the vehicle for the step, a derived one
                (a pose jump) re-seeds it there.
        """
        field = field or FieldConfig()
        vehicles = [VehicleSpec()] if vehicles is None else list(vehicles)
        names = [v.name for v in vehicles]
        if len(set(names)) != len(names):
            raise ParameterError(f'vehicle names must be unique, got {names}')
        self.device = resolve_device(device)
        check_field_fits(field, self.device)        # before anything allocates for the field
        self._sampler = MapSampler(field, map_resolution)
        with wp.ScopedDevice(self.device):
            self.model: GrassModel = build_model(field, vehicles, self.device)
            self.solver = SolverTrample(self.model, solver or SolverConfig(), threads=threads,
                                        cull=cull)
            self._state: GrassState = new_state(self.model)
            self.lod: LodStage | None = None if lod is None else LodStage(self.model, lod)
        if limits is not None and not isinstance(limits, InputLimits):
            raise ParameterError('limits must be a grass_sim.core.inputs.InputLimits')
        self.limits = limits or InputLimits()
        """Input bounds (read at every step)."""
        self.repaired_patches = 0
        """Patches the state guard restored since construction (see `StepReport`)."""
        self._velocity = {n: VelocityEstimate() for n in names}
        self._poses: dict[str, VehiclePose] = {}
        self._map: TramplingMap | None = None
        self._map_version = 0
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
        """The field's configuration."""
        return self.model.config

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

    # -- stepping ------------------------------------------------------------------------------

    def _control(self, name: str, pose: VehiclePose, dt: float
                 ) -> tuple[VehicleControl, bool]:
        position = np.asarray(pose.position, dtype=np.float64)
        estimate, teleported = self._velocity[name].update(
            position, dt, self.limits.max_speed, bool(pose.reseed))
        if pose.reseed:
            velocity = np.zeros(3)
        else:
            velocity = estimate if pose.velocity is None else np.asarray(pose.velocity, float)
        return VehicleControl(self.model.vehicle_index(name), pose.rotation(), position,
                              velocity), teleported

    def step(self, poses: Mapping[str, VehiclePose], dt: float, *,
             wait: bool = True) -> StepReport:
        """Advance by dt [s] with the given vehicle poses (map frame); others sit out.

        A vehicle with a non-finite pose or velocity, a zero quaternion, or a given speed above
        `limits.max_speed`, is skipped for this step with a warning; the grass it would have
        touched is left as it was. A pose that jumps from the vehicle's last one faster than
        `max_speed` (or one marked `reseed`) re-seeds the vehicle there: no velocity is derived
        across the jump, and it pushes with zero force this step (`report.teleported`). After
        the step the state guard restores any non-finite blade of the patches it touched
        (`report.repaired_patches`, logged). With
        wait=False the step returns once its work is queued on a GPU (reading any output
        waits for it); `step_ms` is then the host's share only. On CPU the work is done either way.
        """
        if not (isinstance(dt, (int, float)) and np.isfinite(dt) and dt > 0):
            raise ParameterError(f'dt must be a finite number > 0 s, got {dt!r}')
        t0 = time.perf_counter()
        controls, skipped, teleported = [], [], []
        for name, pose in poses.items():
            if name not in self._velocity:
                skipped.append((name, 'unknown vehicle'))
                continue
            reason = pose.problem() or self.limits.speed_problem(pose.velocity)
            if reason is not None:
                skipped.append((name, reason))
                log.warning('vehicle %s skipped for this step: %s', name, reason)
                continue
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
            plan = None if self.lod is None else self.lod.plan(controls, self._state.unsettled)
            if plan is not None:
                self.lod.begin(plan, self.model, self._state, clearance)
            # What the solver takes from the plan: the patches it simulates as blades.
            self.solver.blade_level = None if plan is None else plan.blade_level
            stats: StepStats = self.solver.step(self._state, controls, float(dt))
            repaired = self.solver.repair(self._state).size
            if plan is not None:
                # The transfers read the flattened fractions; without levels they are summed
                # when an output reads them (`snapshot`), once however many steps went by.
                self.solver.refresh(self._state)
                self.lod.finish(plan, self.model, self._state, controls, self.solver.config,
                                float(dt))
            if wait:
                self.wait()
        self._steps += 1
        self._advance()
        if repaired:
            self.repaired_patches += repaired
            log.warning('state guard: %d patch(es) with non-finite blades restored after the '
                        'step at t = %.3f s', repaired, self._state.time)
        return StepReport((time.perf_counter() - t0) * 1e3, stats.active_blades,
                          stats.contact_blades, skipped, teleported, repaired)

    def wait(self) -> None:
        """Block until every queued step has finished (see `step(..., wait=False)`)."""
        wp.synchronize_device(self.device)

    @property
    def state(self) -> GrassState:
        """The grass state (time-varying arrays), as it is: reading it launches nothing, so its
        per-patch flattened fractions (`patch_flat`) are those of the last `snapshot()`; outputs
        read the snapshot."""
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
        self._state = state
        self._advance()

    def reset(self) -> None:
        """All grass back to rest, the map cleared, time 0, velocity estimates forgotten."""
        with wp.ScopedDevice(self.device):
            reset_state(self.model, self._state)
            if self.lod is not None:
                self.lod.reset()
        for name in self._velocity:
            self._velocity[name] = VelocityEstimate()
        self._poses.clear()
        self._steps = 0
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
        with wp.ScopedDevice(self.device):
            self.solver.refresh(self._state)      # the fractions of the patches that moved
            patch_flat = self._state.patch_flat.numpy().copy()
            levels = None if self.lod is None else self.lod.patch_levels()
        data = self._sampler.sample(patch_flat)
        if self._map is None or not np.array_equal(data, self._map.data):
            self._map_version += 1
            self._map = TramplingMap(data, self._sampler.origin, self._sampler.resolution,
                                     self._map_version)
        poses = {name: self._poses.get(name) for name in self.vehicle_names}
        self._snapshot = make_snapshot(
            self._version, self._steps, self._state.time, self._map, patch_flat, poses,
            None if self.lod is None else self.lod.config,
            None if self.lod is None else self.lod.viewpoint, levels, self._state.nodes,
            self._validity)
        return self._snapshot

    # -- level of detail -----------------------------------------------------------------------

    def set_viewpoint(self, x: float, y: float, yaw: float = 0.0) -> None:
        """Place the level-of-detail viewpoint (map frame x, y [m], heading yaw [rad]).

        An input: takes effect at the next step (and in the next `snapshot()`); ignored when
        the simulation has no `lod`.
        """
        if self.lod is not None and self.lod.set_viewpoint(x, y, yaw):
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

    def patch_flattened(self) -> np.ndarray:
        """Mean flattened fraction per patch, (patches_y, patches_x) float32 in [0, 1]."""
        px, py = self.model.layout.patches
        return self.snapshot().patch_flat.reshape(py, px)

    def trampling_map(self) -> TramplingMap:
        """The current trampling map (a new version whenever its content changed)."""
        return self.snapshot().trampling_map

    def blade_vertices(self) -> np.ndarray:
        """All blade vertices, (blade_count, segments + 1, 3) float32, map frame [m]."""
        return np.ascontiguousarray(self.snapshot().blade_nodes().transpose(1, 0, 2))

    def blade_segments(self, center_xy: Sequence[float], radius: float,
                       max_blades: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Blades whose roots lie within radius [m] of a map-frame point, nearest first.

        Returns:
            (points, flattened): (k, segments + 1, 3) float32 vertices in the map frame and
            (k,) float32 flattened fractions in [0, 1].
        """
        layout = self.model.layout
        c = np.asarray(center_xy, dtype=np.float64)[:2]
        x0, x1, y0, y1 = layout.patch_range(c - radius, c + radius)
        if x0 >= x1 or y0 >= y1:
            n = self.model.segments + 1
            return np.zeros((0, n, 3), np.float32), np.zeros(0, np.float32)
        px, _ = layout.patches
        patches = (np.arange(y0, y1)[:, None] * px + np.arange(x0, x1)[None, :]).ravel()
        bpp = layout.blades_per_patch
        ids = (patches[:, None] * bpp + np.arange(bpp)[None, :]).ravel()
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
        """(centres (P, 2) map frame [m], patch edge [m], flattened (P,), rest height (P,))."""
        if not hasattr(self, '_patch_heights'):
            bpp = self.model.layout.blades_per_patch
            tips = self.model.rest_tip_z.numpy().reshape(-1, bpp)
            self._patch_heights = tips.mean(axis=1).astype(np.float32)
            self._patch_centers = self.model.layout.patch_centers()
        return (self._patch_centers, self.model.config.patch_size,
                self.snapshot().patch_flat.astype(np.float32), self._patch_heights)

    def vehicle_triangles(self, name: str) -> np.ndarray:
        """The vehicle's triangles, (T, 3, 3) float32 in the vehicle frame [m]."""
        return self.model.vehicles[self.model.vehicle_index(name)].triangles

    def vehicle_pose(self, name: str) -> VehiclePose | None:
        """The last pose applied to this vehicle, or None."""
        return self._poses.get(name)
