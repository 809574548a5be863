# Fine-tuning the shipped model for 3 epochs (84 steps) at 1e-3: one of the default-sweep designs
# measured for issue 13, item 6 (README, "The default sweep"):
#   python -m experiments.sweep --config experiments/sweeps/finetune-shipped.yaml
samples: 1500
seeds: [0, 1]
recipe: authors
base: {init_from: gatenet-3x4-synth40k, epochs: 3, patience: 3, learning_rate: 0.001, lr_boundaries: [5, 8],
       kernels: fastconv}
vary: {lambda_dist: [1.0, 5.0, 20.0], lambda_ori: [1.0, 5.0, 20.0], grid: [2x3, 3x4, 6x8]}
