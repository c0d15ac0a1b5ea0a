# ULS: per-frame least squares (the paper's Ceres baseline), nrio/lsq/core.py.
_target_: nrio.baselines.uls.ULS
name: uls
residual: squared    # squared (the paper's ||q-a||^2 - d^2) | range (||q-a|| - d)
robust: null         # null | huber | cauchy
robust_scale: 0.1    # in the residual's units (m^2 for squared, m for range)
max_dop: 100.0       # frames with a larger dilution of precision are flagged degenerate
max_residual: 1.0    # m; frames whose RMS range residual is larger are flagged inconsistent
side: null           # coplanar anchors: -1 body below / +1 above their plane; null: the data's body_side
dtype: float64
