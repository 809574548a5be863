# The fastest train step (issue 14: oneDNN fused blocks, with the training scripts' kept heap)
# under the time-to-accuracy benchmark (issue 13), 10k synthetic set (6000/1000/3000), batch 32:
# 188 steps per epoch. The first is the default recipe (gatejax: 1e-2, x0.1 at epoch 12, x0.01
# at 16, 20 epochs) on that step: the same schedule, how long it now takes. The second uses the
# time the faster step frees in the same 20 minutes: twice the epochs (drops at 30 and 36), with
# photometric jitter against the overfitting the longer runs showed (train loss 6.5 vs val 13).
# Needs the oneDNN backend (GATEJAX_ONEDNN_ROOT or the onednn extra); run by:
#   GATEJAX_ONEDNN_ROOT=.venv python -m benchmarks.time_to_accuracy --data data/synth10k-s0 \
#     --candidates benchmarks/recipes/fast.yaml --recipes gatejax-onednn,long-jitter-onednn,long-onednn
gatejax-onednn:     {learning_rate: 0.01, lr_boundaries: [12, 16], epochs: 20, kernels: fastconv, conv_backend: onednn,
                     patience: 1000}
long-jitter-onednn: {learning_rate: 0.01, lr_boundaries: [30, 36], epochs: 40, kernels: fastconv, conv_backend: onednn,
                     patience: 1000, brightness: 0.2, contrast: 0.2, saturation: 0.2}
# the second's length without its jitter: which of the two changes helped
long-onednn:        {learning_rate: 0.01, lr_boundaries: [30, 36], epochs: 40, kernels: fastconv, conv_backend: onednn,
                     patience: 1000}
