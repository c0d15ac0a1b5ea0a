# The paper's loss: lambda_rel * L_rel^W + L_abs^N (+ an optional rotation term).
_target_: nrio.training.losses.CombinedLoss
lambda_rel: 1.0   # the paper: 1.0
rot_weight: 0.0   # weight of the chordal rotation error in N (m^2 per unit)
