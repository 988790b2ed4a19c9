"""Distillation training of the UPAL network (plloc's embedded weights come from here).

* ``plloc.train.pseudo_gt``: distance-field pseudo ground truth by homographic
  adaptation of the classical LSD (DeepLSD recipe), cached in an HDF5 file.
* ``plloc.train.data``: training samples (random homography crops, photometric noise).
* ``plloc.train.trainer``: ``TrainConfig`` and ``train``: teachers, losses, checkpoints,
  held-out evaluation; ``export_weights`` writes a shippable fp16 checkpoint.
"""
