# The paper's loss: lambda_rel * L_rel^W + L_abs^N (+ an optional rotation term).
_target_: nrio.training.losses.CombinedLoss
lambda_rel: 1.0   # the paper: 1.0
rot_weight: 0.3   # weight of the chordal rotation error ||R - R_hat||^2_F / 2 (~ angle^2) in m^2 per rad^2
