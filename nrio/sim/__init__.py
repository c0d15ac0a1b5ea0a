"""Scene simulator: UWB + IMU sequences for indoor, outdoor and tunnel scenes (docs/simulator.md).

- `trajectory`: smooth, dynamically feasible motions with exact derivatives;
- `imu`: IMU synthesis (specific force, angular rate, white noise, bias random walk);
- `uwb`: the two-way-ranging channel (pair bias, sigma(d), NLOS, multipath, losses);
- `scenes`: anchors, tags, walls, obstacles, tunnel centreline, line-of-sight tests;
- `generate`: scene config -> sequences -> dataset directory, cached (`ensure_dataset`);
- `labels`: the simulator's extra files; `plot`: scene PNGs; `report`: ULS per condition.
"""
