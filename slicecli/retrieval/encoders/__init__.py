"""Image encoders for retrieval: a registry by name, one interface.

Every encoder has ``name``, ``dim``, ``fingerprint()`` (model + settings; an index built with
another fingerprint is refused) and

* ``encode_queries(paths, ids=None) -> (N, D) float32``, rows L2-normalised;
* ``encode_tiles(paths, ids=None) -> (M, D) float32``.

``ids`` default to the ids slicecli uses everywhere: a panorama's ``query_id`` is its panoid
(the part of ``<panoid>,<lat>,<lon>,.jpg`` before the first comma), a tile's ``ref_id`` is its file
name ``satellite_<lat>_<lon>.png``.

Encoders:

* ``polar`` -- training-free, see :class:`PolarEncoder`.
* ``precomputed`` -- embeddings from files (any external model), see :class:`PrecomputedEncoder`.
* ``sample4geo`` -- timm ``convnext_base`` with a public Sample4Geo checkpoint (SPEC 5.5),
  see :class:`Sample4GeoEncoder` (needs the optional extra ``learned``: torch and timm).
* ``learned`` -- a checkpoint of ``slicecli train retrieval`` (:mod:`slicecli.retrieval.net`),
  see :class:`LearnedEncoder` (needs torch only).

Build one with :func:`make_encoder`. Modules: :mod:`.base` (interface, ids), :mod:`.registry`,
one module per encoder (:mod:`.polar`, :mod:`.precomputed`, :mod:`.sample4geo`, :mod:`.learned`).
"""

from slicecli.retrieval.encoders.base import Encoder, EncoderContext, l2_normalise, query_id_of, tile_id_of
from slicecli.retrieval.encoders.learned import LearnedEncoder, LearnedSettings
from slicecli.retrieval.encoders.polar import PolarEncoder, PolarSettings
from slicecli.retrieval.encoders.precomputed import PrecomputedEncoder
from slicecli.retrieval.encoders.registry import ENCODERS, make_encoder
from slicecli.retrieval.encoders.sample4geo import (Sample4GeoEncoder, Sample4GeoSettings, diff_state_dict, key_report,
                                                    load_strict, unwrap_state_dict)

__all__ = ["ENCODERS", "make_encoder", "Encoder", "EncoderContext", "query_id_of", "tile_id_of", "l2_normalise",
           "PolarEncoder", "PolarSettings", "PrecomputedEncoder", "Sample4GeoEncoder", "Sample4GeoSettings",
           "LearnedEncoder", "LearnedSettings", "diff_state_dict", "key_report", "load_strict", "unwrap_state_dict"]
