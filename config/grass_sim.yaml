# Default parameters of the grass_sim node (`ros2 run grass_sim grass_node`), all at their
# defaults. Installed to share/grass_sim/config/ and loaded when no --params-file is given.
# Floats are written with a decimal point: rclpy rejects `1` for a double parameter.
# Structural parameters (field.*, vehicles, vehicles.*, map.*, frame_id, device,
# max_speed, max_yaw_rate, future_tolerance_s, viewpoint.topic, lod.*, record.path) are
# read-only; the others can change at run time
# (`ros2 param set`).
grass_sim:
  ros__parameters:
    use_sim_time: false

    # Field layout in the map frame [m].
    field.size: [2000.0, 2000.0]          # lazily resident: only the tiles in use are planted
    field.center: [0.0, 0.0]
    field.cell_size: 1.0
    field.patches_per_cell: 4
    field.blades_per_cell: 1024          # (patches_per_cell * k)^2
    field.segments: 4
    field.height_range: [0.12, 0.30]     # [m]
    field.width_range: [0.004, 0.008]    # [m]
    field.stiffness_range: [0.8, 1.2]
    field.lean_max: 0.15                 # [rad]
    field.seed: 7

    # Vehicles: one entry per name, with dotted per-vehicle keys.
    vehicles: ['tank']
    vehicles.tank.topic: tank/pose       # relative, so namespaces and remaps apply
    vehicles.tank.type: PoseStamped      # PoseStamped or Odometry
    vehicles.tank.mesh: builtin:tank     # or a mesh file (STL, OBJ, PLY, GLB)
    vehicles.tank.scale: [1.0, 1.0, 1.0]
    vehicles.tank.offset: [0.0, 0.0, 0.0]
    vehicles.tank.qos: sensor_data       # sensor_data or reliable
    vehicles.tank.mass_kg: -1.0          # [kg]; -1 = the built-in vehicle's (tank 60 t)
    vehicles.tank.running_gear: ''       # tracked or wheeled; empty = the built-in's

    # Solver (run time).
    precision: auto                      # auto (boxes down to precision_size), depth 0..8 or exact
    precision_size: 0.3                  # [m] largest edge of a box where auto stops
    propagation.attenuation: 0.5
    propagation.life_threshold: 0.5      # [m/s]
    propagation.max_generations: 8
    bending.gain: 0.012
    bending.weights: [1.0, 0.25, 0.5, 0.05]   # m, a, b, c
    bending.spring_tau: 0.25             # [s]
    bending.plasticity: 0.9

    # Slow model (grass_sim.core.recovery): lodging past a yield, re-erection, damage.
    grass.profile: temperate_meadow    # or sports_turf
    # grass.<constant>: -1 keeps the profile's value (see ros2 param describe).
    grass.pressure_ref_pa: -1.0
    grass.speed_ref_mps: -1.0
    grass.speed_gain_wheeled: -1.0
    grass.speed_gain_tracked: -1.0
    grass.slip_gain: -1.0
    grass.yield_severity: -1.0
    grass.lodge_max_deg: -1.0
    grass.lodge_scale: -1.0
    grass.damage_rate: -1.0
    grass.mpc_tracked: -1.0
    grass.mpc_mass_ref_kg: -1.0
    grass.mpc_mass_exp: -1.0
    grass.mpc_turn: -1.0
    grass.mpc_min: -1.0
    grass.mpc_max: -1.0
    grass.pass_gap_s: -1.0
    grass.onset_h: -1.0
    grass.joint_angle_deg: -1.0
    grass.joint_duration_h: -1.0
    grass.joints: -1
    grass.break_damage: -1.0
    grass.regrowth_days: -1.0
    grass.stiffness_loss: -1.0
    grass.update_interval_s: -1.0
    # Slow time (run time): simulated seconds per clock second while no vehicle drives;
    # 60 = an hour of recovery a minute. Under use_sim_time the elapsed time is sim time.
    recovery.time_scale: 1.0

    # Rates (run time) [Hz]; 0 turns the periodic output off. The map is also published
    # after every simulation step that changed it.
    sim_rate_hz: 50.0
    map_rate_hz: 2.0
    marker_rate_hz: 10.0

    map.resolution: 0.25                 # [m]
    map.max_cells: 4000000               # ~/trampling_map coarsens by powers of 2 beyond this
    map.local_size: 40.0                 # ~/local_trampling_map edge [m]
    map.local_vehicle: ''                # the local map follows it; empty = the first vehicle
    frame_id: map
    # Input bounds (read-only): faster given velocities and twists are rejected, a pose that
    # jumps farther than max_speed * elapsed stamp time + 1 m re-seeds the vehicle (teleport).
    max_speed: 50.0                      # [m/s]
    max_yaw_rate: 10.0                   # [rad/s]
    future_tolerance_s: 1.0              # [s] ahead of the node clock; later stamps dropped
    device: auto                         # auto, cpu, cuda or cuda:N

    # Viewpoint of the level of detail (run time).
    viewpoint.mode: vehicle              # vehicle, point or topic
    viewpoint.vehicle: ''                # empty = the first vehicle
    viewpoint.point: [0.0, 0.0, 0.0]     # [m]
    viewpoint.yaw: 0.0                   # [rad], point mode: centre of lod.fov
    viewpoint.topic: viewpoint           # geometry_msgs/PoseStamped, topic mode

    # Levels of detail (paper 2.2; read-only). Blades up to d1 = blade_far, thinned by eq. 3
    # and fading into billboards up to d2 = billboard_far; billboards fading into the ground
    # between d1' = ground_near and d2' = ground_far. With blades_near_vehicles the trampling
    # map is the same as with lod.enabled false; the markers follow the levels either way.
    lod.enabled: true
    lod.blade_far: 10.0                  # [m]
    lod.billboard_far: 15.0              # [m]
    lod.ground_near: 30.0                # [m]
    lod.ground_far: 40.0                 # [m]
    lod.fov: 6.283185307179586           # [rad], 2 pi = no culling
    lod.blades_near_vehicles: true
    lod.vehicle_radius: 6.0              # [m]
    markers.max_blades: 25000            # beyond: the nearest tiles keep their blades
    markers.refresh_s: 2.0               # full marker refresh period [s]; changed tiles between

    # Session recording to MCAP (rosbag2 layout); '' = off. record.path is read-only.
    record.path: ''
    record.markers: true
    record.marker_rate_hz: 2.0           # [Hz] of log time; 0 = every published array
