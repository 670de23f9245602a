"""Re-ranking the retrieved candidates of each query (issue 21): the evidence (``features``),
the calibrated posterior (``model``) and the selection rules (``select``)."""

from slicecli.rerank.features import MODEL_FEATURES, RADIUS_M, candidate_features
from slicecli.rerank.model import RerankModel, fit
from slicecli.rerank.select import MODES, RERANK_COLUMNS, RERANK_MODES, rerank, select

__all__ = ["MODEL_FEATURES", "MODES", "RADIUS_M", "RERANK_COLUMNS", "RERANK_MODES", "RerankModel", "candidate_features",
           "fit", "rerank", "select"]
