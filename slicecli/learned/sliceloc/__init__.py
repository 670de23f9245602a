"""The Slice-Loc family: the published Slice-Loc network and its public pipeline (``--estimator slice-loc``).

* :mod:`~slicecli.learned.sliceloc.model`     ``SliceLocNet`` (the public ``CVM_Slice_Loc``), strict loading
* :mod:`~slicecli.learned.sliceloc.data`      the public inputs (slices, prepared tiles) and training targets
* :mod:`~slicecli.learned.sliceloc.train`     the public losses and the family on the training loop
  (``train slice --config slice-loc``)
* :mod:`~slicecli.learned.sliceloc.estimator` ``SliceLocEstimator``
"""
