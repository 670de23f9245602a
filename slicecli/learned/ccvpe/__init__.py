"""The CCVPE family: the project's CCVPE-style slice network (``--estimator ccvpe``).

* :mod:`~slicecli.learned.ccvpe.model`     ``CCVPENet``, ``CCVPEConf`` and its named configs, strict loading
* :mod:`~slicecli.learned.ccvpe.data`      network inputs and training samples (the rotated frame)
* :mod:`~slicecli.learned.ccvpe.train`     losses and the family on the training loop (``train slice``)
* :mod:`~slicecli.learned.ccvpe.estimator` ``CCVPEEstimator``
"""
