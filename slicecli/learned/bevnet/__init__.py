"""The bev-net family: learned matching features for bev's search (``--estimator bev-net``,
``train slice --config bev-net``).

* :mod:`~slicecli.learned.bevnet.model`     ``BevNet``, ``BevNetConf``, the differentiable scores
* :mod:`~slicecli.learned.bevnet.data`      the precomputed BEVs and tiles, the targets in closed form
* :mod:`~slicecli.learned.bevnet.train`     the family on the training loop
* :mod:`~slicecli.learned.bevnet.estimator` ``BevNetEstimator``
"""
