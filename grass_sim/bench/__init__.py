"""`grass-sim bench`: the scenario registry (`registry`) and the scenarios of the core
(`default`), the levels of detail (`lod`) and the replay (`replay`); the node's scenarios are
in `grass_sim.ros.bench` and `grass_sim.ros.bench_load`."""
