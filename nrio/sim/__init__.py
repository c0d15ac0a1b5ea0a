"""Scene simulator: UWB + IMU sequences for indoor, outdoor, tunnel and rover scenes
(docs/simulator.md).

- `trajectory`: smooth, dynamically feasible motions with exact derivatives;
- `imu`: IMU synthesis (specific force, angular rate, white noise, bias random walk);
- `uwb`: the two-way-ranging channel (pair bias, sigma(d), NLOS, multipath, losses) and its
  schedules (synchronous steps, round-robin exchanges);
- `layouts`: random anchor layouts, one per flight;
- `scenes`: anchors, tags, walls, obstacles, tunnel centreline, line-of-sight tests;
- `generate`: scene config -> sequences -> dataset directory, cached (`ensure_dataset`);
- `labels`: the simulator's extra files; `plot`: scene PNGs; `report`: ULS per condition.
"""
