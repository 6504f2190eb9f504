# SPDX-License-Identifier: Apache-2.0
"""The MuJoCo rover: its MJCF (generated here), and its mesh for grass_node (trimesh).

A 4-wheeled skid-steer rover of about 50 kg: a box chassis with ground clearance and four
cylinder wheels (0.33 m across) on hinge joints, each driven by a velocity actuator. The
world is a flat plane z = 0 (map frame = MuJoCo world frame: x, y on the ground, z up).
The chassis body `base` is the vehicle frame (x forward, y left, z up) whose pose goes out as
Odometry; `rover_mesh` builds the same geoms, in that frame, as one triangle mesh.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from pathlib import Path
from typing import Any

import numpy as np

TIMESTEP_S = 0.002
"""MuJoCo step [s]: 500 Hz."""


@dataclass(frozen=True)
class RoverSpec:
    """Dimensions and masses of the rover [m, kg]; the defaults total 50 kg."""

    chassis: tuple[float, float, float] = (0.70, 0.42, 0.16)
    """Chassis box extents (length x, width y, height z) [m]."""
    chassis_mass: float = 42.0
    """[kg]"""
    clearance: float = 0.22
    """Height of the chassis underside above the ground, at rest [m]."""
    wheel_radius: float = 0.165
    """[m]: 0.33 m across."""
    wheel_width: float = 0.15
    """[m]"""
    wheel_mass: float = 2.0
    """Each of the four [kg]."""
    wheelbase: float = 0.42
    """Front to rear axle [m]."""
    track: float = 0.56
    """Left to right wheel centre [m]."""
    friction: float = 0.6
    """Sliding friction of wheel on ground (MuJoCo combines the two geoms' by max)."""
    wheel_kv: float = 20.0
    """Velocity actuator gain [N m / (rad/s)]."""
    wheel_torque: float = 60.0
    """Torque limit of each wheel motor [N m]."""

    @property
    def mass(self) -> float:
        """Total mass [kg]."""
        return self.chassis_mass + 4.0 * self.wheel_mass

    def wheels(self) -> dict[str, tuple[float, float]]:
        """Wheel name -> (x, y) of its centre in the vehicle frame [m]."""
        hx, hy = 0.5 * self.wheelbase, 0.5 * self.track
        return {'front_left': (hx, hy), 'front_right': (hx, -hy),
                'rear_left': (-hx, hy), 'rear_right': (-hx, -hy)}


WHEEL_PREFIX = 'wheel_'
"""Geom names of the wheels start with this (the contact filter uses it)."""
FLOOR = 'floor'
"""Geom name of the ground plane."""
CYLINDER_SECTIONS = 16
"""Sides of a wheel in the mesh: a 16-gon is within 2 % of the radius and, at precision
`exact`, costs grass_node about 3/4 of the step time of a 32-gon for the same tracks."""


def _f(*values: float) -> str:
    return ' '.join(f'{v:.6g}' for v in values)


def _wheel_xml(spec: RoverSpec, name: str, wx: float, wy: float) -> str:
    """A wheel body: hinge about the vehicle y, cylinder geom with its axis along y."""
    size = _f(spec.wheel_radius, 0.5 * spec.wheel_width)
    friction = _f(spec.friction, 0.005, 0.0001)
    return (f'      <body name="{name}" pos="{_f(wx, wy, 0.0)}">\n'
            f'        <joint name="{name}" type="hinge" axis="0 1 0" damping="0.05"/>\n'
            f'        <geom name="{WHEEL_PREFIX}{name}" type="cylinder" zaxis="0 1 0" '
            f'size="{size}" mass="{spec.wheel_mass:g}" friction="{friction}" '
            f'rgba="0.1 0.1 0.1 1"/>\n'
            f'      </body>')


def rover_mjcf(spec: RoverSpec | None = None, *, x: float = 0.0, y: float = 0.0,
               yaw: float = 0.0) -> str:
    """MJCF text of the rover on a plane, at (x, y) [m] heading `yaw` [rad] (map frame).

    The `base` body's origin is the chassis centre line at axle height, so its z at rest is
    the wheel radius; the chassis box sits `clearance` above the ground.
    """
    spec = spec or RoverSpec()
    lx, ly, lz = spec.chassis
    cz = spec.clearance + 0.5 * lz - spec.wheel_radius   # chassis centre above the axle
    wheels = [_wheel_xml(spec, name, wx, wy) for name, (wx, wy) in spec.wheels().items()]
    limit = _f(-spec.wheel_torque, spec.wheel_torque)
    motors = [f'    <velocity name="{name}" joint="{name}" kv="{spec.wheel_kv:g}" '
              f'forcelimited="true" forcerange="{limit}"/>' for name in spec.wheels()]
    quat = _f(math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw))
    friction = _f(spec.friction, 0.005, 0.0001)
    return f"""<mujoco model="grass_sim_rover">
  <option timestep="{TIMESTEP_S:g}" integrator="implicitfast"/>
  <worldbody>
    <geom name="{FLOOR}" type="plane" size="50 50 0.1" friction="{friction}"/>
    <body name="base" pos="{_f(x, y, spec.wheel_radius + 0.002)}" quat="{quat}">
      <freejoint name="base"/>
      <geom name="chassis" type="box" pos="{_f(0.0, 0.0, cz)}"
            size="{_f(0.5 * lx, 0.5 * ly, 0.5 * lz)}" mass="{spec.chassis_mass:g}"
            rgba="0.8 0.5 0.1 1"/>
{chr(10).join(wheels)}
    </body>
  </worldbody>
  <actuator>
{chr(10).join(motors)}
  </actuator>
</mujoco>
"""


def rover_mesh(model: Any, data: Any, body: str = 'base') -> Any:
    """The geoms of `body` and its children as one `trimesh.Trimesh` in `body`'s frame [m].

    Boxes, cylinders and spheres are built with trimesh's primitives at the geoms' poses
    after `mj_forward` (the wheels' spin does not matter: a cylinder is symmetric about
    its axis). The ground plane is not part of it.
    """
    import mujoco
    import trimesh

    mujoco.mj_forward(model, data)
    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
    to_body = np.eye(4)
    to_body[:3, :3] = data.xmat[root].reshape(3, 3).T
    to_body[:3, 3] = -to_body[:3, :3] @ data.xpos[root]
    parts = []
    for g in range(model.ngeom):
        b = int(model.geom_bodyid[g])
        if b != root and int(model.body_parentid[b]) != root:
            continue
        size, kind = model.geom_size[g], int(model.geom_type[g])
        if kind == mujoco.mjtGeom.mjGEOM_BOX:
            part = trimesh.creation.box(extents=2.0 * size)
        elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
            part = trimesh.creation.cylinder(radius=size[0], height=2.0 * size[1],
                                             sections=CYLINDER_SECTIONS)
        elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
            part = trimesh.creation.icosphere(subdivisions=2, radius=size[0])
        else:
            continue
        world = np.eye(4)
        world[:3, :3] = data.geom_xmat[g].reshape(3, 3)
        world[:3, 3] = data.geom_xpos[g]
        part.apply_transform(to_body @ world)
        parts.append(part)
    return trimesh.util.concatenate(parts)


def export_mesh(mesh: Any, path: str | Path) -> Path:
    """Write the mesh (STL, PLY or OBJ by the suffix) and return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(str(path))
    return path
