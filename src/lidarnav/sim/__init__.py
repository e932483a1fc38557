"""The offline LiDAR driving simulator: OSM towns, the 3D world, the HDL-64E ray caster, the car,
its sensors, routes and the lane paths along them, the expert driver and LiDAR faults. It writes
drives in the same layout a real car logs (lidarnav.data.drive); nothing downstream knows a drive
was simulated."""
