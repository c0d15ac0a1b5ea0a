# Multi-GPU / multi-node DDP: `nrio-train trainer=ddp trainer.devices=4 trainer.num_nodes=2`.
# On SLURM (srun) or torchrun Lightning detects the cluster environment and every process runs the
# whole nrio-train command; on a single machine it launches the extra ranks itself. Only rank 0
# evaluates and writes metrics.json. windows.batch_size is per process (docs/training.md).
defaults:
  - cpu
  - _self_
accelerator: auto                  # GPUs where there are some (NCCL), else the CPU (gloo)
devices: auto
num_nodes: 1
deterministic: warn                # deterministic kernels where CUDA has them, a warning elsewhere
strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  process_group_backend: null      # Lightning's choice: nccl on CUDA, gloo on the CPU
  find_unused_parameters: true     # some variants leave parameters out of the loss
use_distributed_sampler: false     # the training sampler shards by rank itself (see ddp_cpu)
