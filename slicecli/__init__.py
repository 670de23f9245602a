"""slicecli: batch evaluation and retrieval re-ranking for cross-view localization (Slice-Loc).

Heavy libraries (torch, faiss, cv2, pandas) are imported lazily by the stages that need them,
so ``import slicecli`` and ``slicecli --help`` stay fast.
"""

__version__ = "0.1.0"
