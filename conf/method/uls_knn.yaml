# ULS-kNN: ULS on ranges minus a per tag-anchor pair bias looked up by k-nearest neighbours in
# (x, y[, z], heading) at the previous estimate (online, causal). The map is fitted on the
# ground truth of the train split; pairs no neighbour measured fall back to the constant
# ULS-calib bias (bias_estimator below), pairs never seen in training to 0 with a warning.
#
# Hyper-parameters chosen on the indoor validation split only (fast[0.85:1] + slow[0.85:1],
# pooled xy RMSE; mid was not used), fitted on fast[0:0.85] + slow[0:0.85]; ULS-calib there: 0.0436 m.
#   stage 1, residual=range: k in {1,3,5,10,20,50,100,200} x heading_scale in
#     {0,0.1,0.25,0.5,1,2} m x weights in {uniform,distance} (96 runs): val grows better with
#     k up to the largest (200: 0.0372 m at heading_scale 0.1); k=1: 0.043-0.045 m.
#   stage 2, residual=range: k in {300,500,1000,2000} x heading_scale in {0,0.05,0.1,0.25} x
#     both weights (32 runs): best k=300 / 0.1 m / uniform, 0.0364 m; 2000: 0.0378 m.
#   stage 3: heading_scale in {0.5,1,2,4} at k in {300,500,1000} (0.0378-0.0394 m);
#     around the optimum k 250/400 x 0.05/0.15 (0.0364-0.0367 m: a flat plateau);
#     residual=squared at the 4 best settings (0.0408-0.0419 m: range is better).
#   chosen: k=300, heading_scale=0.1, weights=uniform, residual=range -> val 0.0364 m.
# The criterion was xy RMSE only. Heading pays for it: val rotation RMSE 8.6 deg at this
# setting vs 5.5 deg for ULS-calib; heading_scale=2 (k=300) gives 0.0382 m and 4.5 deg.
# A large k pays because neighbouring training steps (100 Hz) come from the same pass and
# share its errors: averaging has to reach across passes.
defaults:
  - uls_calib
  - _self_
_target_: nrio.baselines.knn.ULSKnn
name: uls_knn
residual: range         # range (||q-a|| - d) | squared; chosen on val (see above)
bias_estimator: mean    # the constant per-pair bias: start-up solve and fallback
k: 300                  # neighbours per query (training steps at 100 Hz)
heading_scale: 0.1      # metres per unit of (cos psi, sin psi): 1 rad of heading ~ 0.1 m
weights: uniform        # uniform | distance (inverse feature distance)
max_distance: null      # metres in feature space; farther neighbours ignored (null: none)
reinit_after: 1.0       # seconds without a valid estimate before restarting from ULS-calib
max_iters: 30           # per-step Levenberg-Marquardt, as nrio.lsq.uls.solve_poses
tol: 1.0e-8
step_tol: 1.0e-5
