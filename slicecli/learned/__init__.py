"""Learned slice-pose models (torch; imported lazily, never by ``slicecli --help``).

* :mod:`slicecli.learned.model`      ``SliceNet`` (CCVPE-style) and its named configs
* :mod:`slicecli.learned.data`       training samples: slices, rotated/shifted tiles, targets
* :mod:`slicecli.learned.train`      losses, the training loop (``slicecli train slice``)
* :mod:`slicecli.learned.checkpoint` save / strict load (project checkpoints, plain and DDP state_dicts)
* :mod:`slicecli.learned.estimator`  ``LearnedSliceEstimator`` (``--estimator ccvpe``)
"""
