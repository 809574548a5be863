"""Two-stream ego-motion network (Cocoma-Ortega and Martinez-Carranza, "Towards fast
ego-motion estimation using a two-stream network"): the relative translation between
the last two frames of a stack of 6 grey frames and a stack of their Canny edges.

* :mod:`~gatejax.egomotion.sequences` -- racing flights through figure-eight and oval
  tracks in the rendered hall, their body poses, Eq. 1 (relative translation targets) and
  Eq. 2 (integration), the grey / Canny stacks and the four patches of each input;
* :mod:`~gatejax.egomotion.model` -- the network (two inception branches, fusion, three
  inception modules, MLP 1024, output 3);
* :mod:`~gatejax.egomotion.samples` -- the training stacks of one or several sequences and
  their batches (shuffled stacks, or windows of consecutive stacks);
* :mod:`~gatejax.egomotion.train` -- config, state, Eq. 3 (the loss), the segment drift and
  the jitted steps;
* :mod:`~gatejax.egomotion.metrics` -- t_rel (relative translation error over segments)
  and the RMSE of the integrated trajectory;
* :mod:`~gatejax.egomotion.driver` -- the training loop (checkpoints, resume, TensorBoard)
  and the timed frame-by-frame evaluation (an edge module);
* :mod:`~gatejax.egomotion.anchors` -- monocular VO (features, essential matrix,
  recoverPose, the scale from the truth) and PnP on gate corners, on the same frames;
* :mod:`~gatejax.egomotion.fusion` -- the network's motion as the process model of a
  filter over PnP's poses;
* :mod:`~gatejax.egomotion.sweep` -- the paper's ablation (grey only, the Canny grid) as a
  sweep of step-limited runs (an edge module); :mod:`~gatejax.egomotion.report` -- the
  paper's numbers and the tables beside them.

Frames on disk and the TUM pose file: :mod:`gatejax.data.tum`.
"""
