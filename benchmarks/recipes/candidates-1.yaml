# Recipe candidates of the first step-limited comparison (issue 13), 10k synthetic set, batch 32.
# 188 steps per epoch; the comparison stops every recipe at the same step count.
paper-fastconv:      {learning_rate: 0.01, kernels: fastconv}
cosine-1e-2:         {learning_rate: 0.01, lr_schedule: cosine, warmup_steps: 100, lr_final_fraction: 0.02, epochs: 7, kernels: fastconv}
cosine-1e-2-jitter:  {learning_rate: 0.01, lr_schedule: cosine, warmup_steps: 100, lr_final_fraction: 0.02, epochs: 7, kernels: fastconv,
                      brightness: 0.25, contrast: 0.25, saturation: 0.25}
