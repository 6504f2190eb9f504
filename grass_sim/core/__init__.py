"""The simulator core, without ROS: configuration of the field, its model and state, vehicle
controls and the input rules, culling, levels of detail, the trampling map and `Simulation`,
which owns them and the solver."""
