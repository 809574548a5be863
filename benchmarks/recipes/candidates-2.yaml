# Recipe candidates of the idle 20-minute time-to-accuracy comparison (issue 13), 10k synthetic
# set (6000/1000/3000), batch 32: 188 steps per epoch, about 0.29 s per step on the AMD EPYC
# 2-core machine, so 20 minutes hold about 20 epochs. All use gatejax.fastconv (same math as
# gatejax.model, faster), so the comparison is of recipes only.
authors-fastconv:  {kernels: fastconv, patience: 1000}
# the paper's rate with its drops moved to fit a 20-epoch budget (the issue's hint: 12 and 16)
paper-12-16:       {learning_rate: 0.01, lr_boundaries: [12, 16], epochs: 20, kernels: fastconv, patience: 1000}
# the same rate on a cosine schedule over the 20-epoch budget, with a short linear warm-up
cosine-20:         {learning_rate: 0.01, lr_schedule: cosine, warmup_steps: 100, lr_final_fraction: 0.01, epochs: 20,
                    kernels: fastconv, patience: 1000}
