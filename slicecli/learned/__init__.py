"""Learned slice-pose models (torch; imported lazily, never by ``slicecli --help``).

Two model families, one name each across CLI, classes, modules and docs
(:mod:`slicecli.learned.families`):

* :mod:`slicecli.learned.ccvpe`    the project's CCVPE-style network ``CCVPENet`` (``--estimator
  ccvpe``, ``train slice --config tiny|tiny-pano|paper``)
* :mod:`slicecli.learned.sliceloc` the published Slice-Loc network ``SliceLocNet``
  (``--estimator slice-loc``, ``train slice --config slice-loc``)

and what they share:

* :mod:`slicecli.learned.backbones`  EfficientNet-B0 construction and feature taps
* :mod:`slicecli.learned.checkpoint` save / read / strict state-dict loads (plain and DDP), no model
* :mod:`slicecli.learned.records`    the training panoramas of a split
* :mod:`slicecli.learned.trainer`    the one training loop (resume, seeded epochs, progress, checkpoints, validation)
* :mod:`slicecli.learned.runtime`    device, threads, precision, ImageNet normalisation
"""
