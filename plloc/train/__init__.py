"""Distillation training of the UPAL network (plloc's embedded weights come from here).

* ``plloc.train.config``: ``TrainConfig``, the options of a run (a JSON file), checked strictly.
* ``plloc.train.pseudo_gt``: distance-field pseudo ground truth by homographic
  adaptation of the classical LSD (DeepLSD recipe), cached in an HDF5 file.
* ``plloc.train.data``: training samples (random homography crops, photometric noise).
* ``plloc.train.losses``: the loss terms (heatmap, distance field, descriptors, InfoNCE,
  keypoint reprojection).
* ``plloc.train.trainer``: ``Trainer`` and ``train``: teachers, steps, checkpoints, resume,
  held-out evaluation; ``export_weights`` writes a shippable fp16 checkpoint.
"""
