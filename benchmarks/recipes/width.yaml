# Width study (issue 13): does a wider GateNet pass the 31k-parameter network's plateau
# (single-gate E_c ~0.14 at 3,740 steps on the 6,000 training images of the 10k set)?
# Same recipe as the default (gatejax: 1e-2, x0.1 at epoch 12, x0.01 at 16, 20 epochs,
# fastconv); only the filters of the six conv blocks change. Run by steps:
#   python -m benchmarks.time_to_accuracy --data data/synth10k-s0 --candidates benchmarks/recipes/width.yaml \
#     --recipes gatejax-31k,late-wide,wide-2x --max-steps 3740 --minutes 200
gatejax-31k: {learning_rate: 0.01, lr_boundaries: [12, 16], epochs: 20, kernels: fastconv, patience: 1000}
# 2-4x the channels from the third block on (40x30 and smaller maps: ~1.35x compute), 5.3x the parameters (165k)
late-wide:   {learning_rate: 0.01, lr_boundaries: [12, 16], epochs: 20, kernels: fastconv, patience: 1000,
              filters: [16, 32, 32, 64, 64, 64]}
# every block twice as wide (~3.5x compute, 3x the parameters: 95k)
wide-2x:     {learning_rate: 0.01, lr_boundaries: [12, 16], epochs: 20, kernels: fastconv, patience: 1000,
              filters: [32, 64, 32, 32, 32, 32]}
