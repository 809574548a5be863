# Data volume at the 20-minute route's step count (issue 13, 2026-12-21): the default recipe's
# 3,740-3,750 steps on the fastest step, but drawn from the 40,000-sample seed-1 set (24,000 train
# images, 750 steps per epoch: 5 epochs, the rate x0.1 from epoch 3 and x0.01 from 4, the same 60 % /
# 80 % of the run as the default's 12 and 16 of 20) instead of the 10k set's 6,000 (20 epochs).
# The question: does GateNet's precision / recall at a fixed step budget grow with the images it
# sees once rather than again? Needs the oneDNN backend; run by:
#   GATEJAX_ONEDNN_ROOT=.venv python -m benchmarks.time_to_accuracy --data data/synth40k-s1 \
#     --candidates benchmarks/recipes/data40k.yaml --recipes data40k-onednn --eval-every 750
data40k-onednn: {learning_rate: 0.01, lr_boundaries: [3, 4], epochs: 5, kernels: fastconv, conv_backend: onednn,
                 patience: 1000}
