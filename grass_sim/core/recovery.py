"""Grass that remembers: the constants of the slow model (lodging, re-erection, damage) as named
profiles (`RecoveryProfile`), every one a parameter with the source it is drawn from.

The model (`/work/shared/docs/recovery-model.md`; kernels in `grass_sim.kernels.recovery`) has
three time scales per blade:
  * elastic deflection (0.1-2 s): the paper's bending and spring-back (`kernels.deform`);
  * lodged angle theta (hours to days): set by a contact whose per-pass severity exceeds the yield,
    undone by gravitropic re-erection at the stem joints (pulvini);
  * damage D in [0, 1] (weeks): set per pass by severity, undone by regrowth only; a blade with
    D >= `break_damage` is broken and does not re-erect until it has regrown below it.

Per-step severity of a direct contact of vehicle v (dimensionless, 1 = the reference load):
    s = (p / pressure_ref_pa) * (1 + speed_gain * (u / speed_ref_mps)^2) * (1 + slip_gain |sin a|)
with p = m g / (hit blades of v this step * ground area per blade) the ground pressure [Pa], u the
contact speed [m/s] (|contact force|), a the angle between the contact point's velocity and the
vehicle's heading (slip / turning), speed_gain the wheeled or tracked one. A pass is a run of
contacts no more than `pass_gap_s` apart; its severity is its peak s. Past the yield
(excess e = s - yield_severity > 0), after the blade's n-th such pass:
    theta_1 = lodge_max * (1 - exp(-e / lodge_scale)),   D_1 = 1 - exp(-damage_rate * e),
    theta = min(lodge_max, plasticity * contact tilt, theta_1 * n^beta) (never less than before),
    D = min(1, D_1 * n^beta) (never less than before),  beta = ln(MPC) / ln(8),
so 8 equal passes give MPC times the impact of one (Kane et al. 2013's multipass coefficient,
read as the ratio of the impact after 8 passes to that after one), with
    MPC = clamp(1 + mpc_tracked * [tracked] * (m / mpc_mass_ref_kg)^mpc_mass_exp
                + mpc_turn * |sin a| * (m / mpc_mass_ref_kg)^0.5, mpc_min, mpc_max).
Below the yield a touch is elastic only: the blade springs back to its (unchanged) rest pose.

Re-erection after the last contact at t_c (closed form in t, so any time step gives the same):
    tau = t - t_c - onset_h - broken delay,  broken delay = regrowth_days * ln(D_c / break_damage)
          where D_c >= break_damage (else 0),
    theta(t) = max(0, theta_c - min(joints * joint_angle_deg / joint_duration_h * max(tau, 0),
                                    joints * joint_angle_deg)),
    D(t) = D_c * exp(-(t - t_c) / regrowth_days);  stiffness factor 1 - stiffness_loss * D(t).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import math
from typing import Any

from grass_sim.errors import ParameterError

__all__ = ['PROFILES', 'RecoveryProfile', 'profile_named', 'RUNNING_GEARS', 'vehicle_defaults']

RUNNING_GEARS = ('tracked', 'wheeled')
"""Accepted values of `VehicleSpec.running_gear`."""

BUILTIN_VEHICLES: dict[str, tuple[float, str]] = {
    'tank': (60_000.0, 'tracked'),      # M1A1-class main battle tank, ~57-63 t (Kane et al. 2013)
    'rover': (50.0, 'wheeled'),         # small field robot
    'tractor': (5_000.0, 'wheeled'),    # mid-size farm tractor
}
"""Default (mass [kg], running gear) of a built-in vehicle, by its `builtin:` name."""

DEFAULT_MASS_KG = 1_000.0
"""Mass of a vehicle loaded from a mesh file when none is given [kg] (a light car)."""


def vehicle_defaults(mesh: str) -> tuple[float, str]:
    """(mass [kg], running gear) for a vehicle of mesh source `mesh` with none given: the
    built-in vehicle's, else (`DEFAULT_MASS_KG`, 'wheeled')."""
    text = str(mesh).strip().lower()
    if text.startswith('builtin:'):
        return BUILTIN_VEHICLES.get(text[len('builtin:'):], (DEFAULT_MASS_KG, 'wheeled'))
    return DEFAULT_MASS_KG, 'wheeled'


@dataclass(frozen=True)
class RecoveryProfile:
    """Species-dependent constants of the slow model; defaults: `temperate_meadow`.

    Times are in the units their names say (h, days, s); `grass_sim.kernels.recovery` takes
    them in seconds and radians (`RecoveryProfile.kernel_values`).
    """

    name: str = 'temperate_meadow'
    """Profile name (`grass.profile`)."""
    # -- severity (per step of contact) -------------------------------------------------------
    pressure_ref_pa: float = 100_000.0
    """Ground pressure of severity 1 [Pa]: the M1A1 tank's nominal ~100 kPa, the heaviest
    vehicle of Kane et al. 2013 (their impacts are the calibration's upper end)."""
    speed_ref_mps: float = 5.0
    """Contact speed of the speed term's reference [m/s] (Li, Ayers et al. drove their spirals
    at low and high speed, roughly 2-8 m/s)."""
    speed_gain_wheeled: float = 1.0
    """Speed term of a wheeled vehicle: severity x (1 + gain) at speed_ref (Li, Ayers et al.
    2003: speed raises a wheeled vehicle's impact sharply). Assumed magnitude."""
    speed_gain_tracked: float = 0.1
    """Speed term of a tracked vehicle (Li, Ayers et al.: speed changes a tracked vehicle's
    impact little). Assumed magnitude."""
    slip_gain: float = 2.0
    """Slip / turning term: severity x (1 + gain |sin a|), a the contact velocity's angle to the
    heading (Li, Ayers et al.: severity rises as the turning radius falls; Kane et al. 2013: the
    M1A1's MPC doubles from straight runs to sharp turns)."""
    yield_severity: float = 0.05
    """Severity below which a touch is elastic only (a light footstep, ~5 kPa, leaves meadow
    grass standing). Assumed; Cole 1995: resistance is species-dependent."""
    # -- lodging -------------------------------------------------------------------------------
    lodge_max_deg: float = 85.0
    """Largest lodged angle from the rest direction [deg] (grass pressed flat)."""
    lodge_scale: float = 0.2
    """Excess severity for 1 - 1/e of lodge_max in one pass. Assumed, set so that one pass
    lays meadow grass down where field studies see it: a tank (s ~ 0.9) flattens it (~84 deg;
    Kane et al.'s M1A1 impacts), a 1 t car's wheels (s ~ 0.5-1) lodge it 75-84 deg and a 70 kg
    walker (~23 kPa on one foot, s ~ 0.23) leaves a visible trail (~50 deg; Cole 1995's
    trampling passes reduce cover from the first). At 0.5 the car's tracks lodged a median
    57 deg and faded below 10 % flattened in their map cells."""
    # -- damage and multipass ------------------------------------------------------------------
    damage_rate: float = 0.1
    """D of one pass = 1 - exp(-rate * excess severity): one tank pass breaks ~9 % of blades;
    with the MPC's growth the cover after 1-500 passes follows Cole 1995's Y = A - B X + C X^2."""
    mpc_tracked: float = 1.0
    """MPC - 1 of a tracked vehicle of mpc_mass_ref_kg driving straight: Kane 2010/2013 found
    MPC 2 for the M1A1 on straight paths (1 for the lighter M113)."""
    mpc_mass_ref_kg: float = 60_000.0
    """Mass of the MPC's reference vehicle [kg] (the M1A1)."""
    mpc_mass_exp: float = 2.0
    """Exponent of the mass in the tracked MPC term: the 12 t M113 gets ~1.04 (Kane: 1.0)."""
    mpc_turn: float = 2.0
    """MPC added by a sharp turn (|sin a| = 1) at mpc_mass_ref_kg, x (m / ref)^0.5: M1A1 2 -> 4,
    M113 and HEMTT 1 -> ~2 (Kane 2010/2013)."""
    mpc_min: float = 0.98
    """Smallest multipass coefficient (Kane et al. 2013's range)."""
    mpc_max: float = 4.44
    """Largest multipass coefficient (Kane et al. 2013's range)."""
    pass_gap_s: float = 5.0
    """Contacts of one blade closer than this [s] belong to one pass (a vehicle's axles)."""
    # -- re-erection (gravitropism of the stem joints) -----------------------------------------
    onset_h: float = 0.75
    """Delay from the last contact to the start of re-erection [h]: oat pulvini start curving
    30-60 min after gravistimulation."""
    joint_angle_deg: float = 55.0
    """Bend one joint (pulvinus) can make [deg]: 50-60 degrees in oat."""
    joint_duration_h: float = 60.0
    """Time one joint takes for joint_angle_deg [h]: curvature continues about 60 h (oat)."""
    joints: int = 2
    """Joints bending at once per shoot: 2-3 (grass shoots); the rate and reach add up."""
    # -- damage and regrowth -------------------------------------------------------------------
    break_damage: float = 0.6
    """D at and above which a blade is broken: it stays down (no re-erection) until regrown
    below it. Assumed."""
    regrowth_days: float = 28.0
    """Time constant of regrowth [days]: D(t) = D_c exp(-t / this). Cole 1995 scores resistance
    at 2 weeks and tolerance at 1 year; Pescott & Stewart 2014: recovery depends on the recovery
    time and life form, not strongly on the trampling intensity."""
    stiffness_loss: float = 0.5
    """A blade of damage D is (1 - stiffness_loss D) as stiff. Assumed."""
    update_interval_s: float = 10.0
    """Vehicle steps bring the re-erection up to date at most this often [s] (numerical: the
    lodged angle moves ~2 degrees per hour, so the lag is < 0.01 degree)."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == 'name':
                if not isinstance(value, str) or not value:
                    raise ParameterError(f'grass.profile must be a name, got {value!r}')
                continue
            if f.name == 'joints':
                if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 8:
                    raise ParameterError(
                        f'grass.joints must be an integer in [1, 8], got {value!r}')
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value) or value < 0.0:
                raise ParameterError(f'grass.{f.name} must be a finite number >= 0, got {value!r}')
        for name in ('pressure_ref_pa', 'speed_ref_mps', 'lodge_scale', 'mpc_mass_ref_kg',
                     'joint_duration_h', 'regrowth_days', 'break_damage', 'mpc_min',
                     'update_interval_s'):
            if getattr(self, name) <= 0.0:
                raise ParameterError(f'grass.{name} must be > 0, got {getattr(self, name)!r}')
        if self.mpc_min > self.mpc_max:
            raise ParameterError(f'grass.mpc_min must be <= grass.mpc_max, got '
                                 f'{self.mpc_min!r} > {self.mpc_max!r}')
        if self.lodge_max_deg > 90.0:
            raise ParameterError(f'grass.lodge_max_deg must be <= 90, got {self.lodge_max_deg!r}')
        if self.break_damage > 1.0 or self.stiffness_loss > 1.0:
            raise ParameterError('grass.break_damage and grass.stiffness_loss must be <= 1')

    def replace(self, **changes: Any) -> 'RecoveryProfile':
        """A copy with some constants changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def kernel_values(self) -> dict[str, float]:
        """The constants in kernel units (s, rad), by `kernels.recovery.RecoveryParams` field."""
        return {
            'pressure_ref': self.pressure_ref_pa, 'speed_ref': self.speed_ref_mps,
            'speed_gain_wheeled': self.speed_gain_wheeled,
            'speed_gain_tracked': self.speed_gain_tracked, 'slip_gain': self.slip_gain,
            'yield_severity': self.yield_severity,
            'lodge_max': math.radians(self.lodge_max_deg), 'lodge_scale': self.lodge_scale,
            'damage_rate': self.damage_rate, 'mpc_tracked': self.mpc_tracked,
            'mpc_mass_ref': self.mpc_mass_ref_kg, 'mpc_mass_exp': self.mpc_mass_exp,
            'mpc_turn': self.mpc_turn, 'mpc_min': self.mpc_min, 'mpc_max': self.mpc_max,
            'pass_gap': self.pass_gap_s, 'onset': self.onset_h * 3600.0,
            'rise_rate': self.rise_rate, 'rise_max': self.rise_max,
            'break_damage': self.break_damage, 'regrowth': self.regrowth_days * 86400.0,
            'stiffness_loss': self.stiffness_loss}

    @property
    def rise_rate(self) -> float:
        """Re-erection rate of the whole shoot [rad/s] (joints bending at once)."""
        return self.joints * math.radians(self.joint_angle_deg) / (self.joint_duration_h * 3600.0)

    @property
    def rise_max(self) -> float:
        """Most re-erection after one contact [rad] (every joint's bend)."""
        return self.joints * math.radians(self.joint_angle_deg)

    def lodged_after(self, theta_c: float, hours: float, damage_c: float = 0.0) -> float:
        """Closed-form lodged angle [rad] `hours` after a contact left it at theta_c [rad] with
        damage damage_c (the kernels' formula, for the host and the tests' reading)."""
        delay = self.onset_h * 3600.0
        if damage_c >= self.break_damage:
            delay += self.regrowth_days * 86400.0 * math.log(damage_c / self.break_damage)
        tau = max(hours * 3600.0 - delay, 0.0)
        return max(0.0, theta_c - min(self.rise_rate * tau, self.rise_max))

    def mpc(self, mass_kg: float, tracked: bool, slip: float = 0.0) -> float:
        """Multipass coefficient of a vehicle (Kane et al. 2013), |sin slip angle| `slip`."""
        r = mass_kg / self.mpc_mass_ref_kg
        value = 1.0 + (self.mpc_tracked * r ** self.mpc_mass_exp if tracked else 0.0) \
            + self.mpc_turn * slip * math.sqrt(r)
        return min(self.mpc_max, max(self.mpc_min, value))


SPORTS_TURF = RecoveryProfile(
    name='sports_turf',
    yield_severity=0.15,        # dense, wear-tolerant turf (ryegrass / smooth-stalked meadow
    lodge_max_deg=70.0,         # grass) resists more and, short and dense, never lies quite flat
    lodge_scale=0.8,
    damage_rate=0.05,           # Cole 1995: tufted grasses are the most resistant life form
    onset_h=0.5,
    joint_angle_deg=50.0,
    regrowth_days=14.0,         # mown, fertilised turf regrows fast (Pescott & Stewart 2014:
    stiffness_loss=0.4)         # recovery depends on life form and time)
"""Lower, denser, more resistant turf. Plant it with `field.height_range` about (0.03, 0.08) m
and `field.blades_per_cell` about 4096 (the profile holds only the slow model's constants)."""

PROFILES: dict[str, RecoveryProfile] = {
    'temperate_meadow': RecoveryProfile(),
    'sports_turf': SPORTS_TURF,
}
"""The named profiles (`grass.profile`)."""

PROFILE_FIELDS = tuple(f.name for f in dataclasses.fields(RecoveryProfile) if f.name != 'name')
"""Constants that `grass.<name>` parameters override."""


def profile_named(name: str) -> RecoveryProfile:
    """The profile called `name`; ParameterError naming the choices otherwise."""
    try:
        return PROFILES[name]
    except (KeyError, TypeError):
        raise ParameterError(f'grass.profile must be one of {", ".join(PROFILES)}; '
                             f'got {name!r}') from None
