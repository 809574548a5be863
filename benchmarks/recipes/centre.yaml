# The centre-error wall (issue 13): single-gate E_c is 0.13-0.14 in every recipe, width and data
# volume measured, and the train split's E_c is nearly as high as validation's (0.21 vs 0.25 per
# gate cell over all labels, long-onednn at 7,480 steps): the network does not fit the centres.
# Screening at 10 epochs (1,870 steps, drops at 6 / 8) on the fastest step: which lever moves it?
#   GATEJAX_ONEDNN_ROOT=.venv python -m benchmarks.time_to_accuracy --data data/synth10k-s0 \
#     --candidates benchmarks/recipes/centre.yaml --recipes c-base,c-coord25,c-320 --workdir runs/centre
c-base:    {learning_rate: 0.01, lr_boundaries: [6, 8], epochs: 10, kernels: fastconv, conv_backend: onednn, patience: 1000}
# the centre's loss weight x5 (the distance term is 15x the coordinate term at the end of every run)
c-coord25: {learning_rate: 0.01, lr_boundaries: [6, 8], epochs: 10, kernels: fastconv, conv_backend: onednn, patience: 1000,
            lambda_coord: 25}
# the same images upsampled 2x (nearest, labels moved exactly): the last feature map is 7x10 instead
# of 3x5 with no new information, 4x the compute: is it the pooling geometry?
c-320:     {learning_rate: 0.01, lr_boundaries: [6, 8], epochs: 10, kernels: fastconv, conv_backend: onednn, patience: 1000,
            image_size: [320, 240]}
# the same finer last map at the native size: the last pooling left out (skip_pools 1: the head
# reads 7x10x16 features, 84k parameters, 67k of them in the head; the convs' compute nearly unchanged)
c-skip1:   {learning_rate: 0.01, lr_boundaries: [6, 8], epochs: 10, kernels: fastconv, conv_backend: onednn, patience: 1000,
            skip_pools: 1}
# two poolings left out (15x20x16 features, 305k parameters, 288k in the head)
c-skip2:   {learning_rate: 0.01, lr_boundaries: [6, 8], epochs: 10, kernels: fastconv, conv_backend: onednn, patience: 1000,
            skip_pools: 2}
# no coupled L2 (the authors' 2e-4 on every kernel and bias, the head's included)
c-wd0:     {learning_rate: 0.01, lr_boundaries: [6, 8], epochs: 10, kernels: fastconv, conv_backend: onednn, patience: 1000,
            weight_decay: 0.0}
# the distance's weight / 5 (its term is ~15x the centre's: the shared features serve it first)
c-dist1:   {learning_rate: 0.01, lr_boundaries: [6, 8], epochs: 10, kernels: fastconv, conv_backend: onednn, patience: 1000,
            lambda_dist: 1.0}
# the centre's weight x20
c-coord100: {learning_rate: 0.01, lr_boundaries: [6, 8], epochs: 10, kernels: fastconv, conv_backend: onednn, patience: 1000,
             lambda_coord: 100}
# the two loss-weight levers together at the default recipe's full length (20 epochs, drops at
# 12 / 16), against fast.yaml's gatejax-onednn (0.160 / 0.447 / 0.348 at 3,740 steps)
g-coord25-dist1: {learning_rate: 0.01, lr_boundaries: [12, 16], epochs: 20, kernels: fastconv, conv_backend: onednn,
                  patience: 1000, lambda_coord: 25, lambda_dist: 1.0}
