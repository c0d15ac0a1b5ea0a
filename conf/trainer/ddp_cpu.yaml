# Two processes on the CPU through Lightning's DDP (gloo): `nrio-train trainer=ddp_cpu`.
# windows.batch_size is per process: the global batch is batch_size x devices (docs/training.md).
# Lightning launches the second process by re-running the same nrio-train command line (with
# the same Hydra run directory); only rank 0 evaluates and writes metrics.json.
defaults:
  - cpu
  - _self_
devices: 2
num_nodes: 1
strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  process_group_backend: gloo
  start_method: popen              # a subprocess per extra rank (as torchrun/SLURM would)
  find_unused_parameters: true     # some variants leave parameters out of the loss
# The training sampler shards by rank itself (datamodules.windows.EpochShuffleSampler, resumable
# mid-epoch); validation runs on every rank over the whole val split, so val/ape_xy_rmse (the
# monitored metric) is the same on all ranks.
use_distributed_sampler: false
