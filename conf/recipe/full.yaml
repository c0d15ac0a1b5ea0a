# @package _global_
# recipe=full (the default): the project's best design for the experiment, the same for every
# variant (UG, ULSG, IR-UG, IR-ULSG): what conf/experiment/<name>.yaml sets under model,
# range_bias, prior_uls, module and callbacks, and under `ir` the features that need an IMU
# (the IR variants alone read them). Why each was chosen: docs/results/log/README.md.
recipe: full
