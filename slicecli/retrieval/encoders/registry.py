"""The encoder registry: ``--encoder NAME`` -> an encoder (:func:`make_encoder`)."""

from __future__ import annotations

from slicecli.config import check_keys
from slicecli.errors import SlicecliError
from slicecli.models.catalog import resolve_weights
from slicecli.retrieval.encoders.base import Encoder, EncoderContext
from slicecli.retrieval.encoders.learned import LearnedEncoder, LearnedSettings
from slicecli.retrieval.encoders.polar import PolarEncoder, PolarSettings
from slicecli.retrieval.encoders.precomputed import PrecomputedEncoder
from slicecli.retrieval.encoders.sample4geo import Sample4GeoEncoder, Sample4GeoSettings

ENCODERS = ("polar", "precomputed", "sample4geo", "learned")


def make_encoder(name: str, *, weights=None, context: EncoderContext | None = None, options: dict | None = None,
                 progress: bool = True) -> Encoder:
    """Encoder ``name`` (one of :data:`ENCODERS`). ``options``: encoder settings (polar:
    :class:`PolarSettings`, sample4geo: :class:`Sample4GeoSettings`, learned:
    :class:`LearnedSettings` fields). ``weights`` of sample4geo / learned: a checkpoint path or a
    shipped model's name (``retrieval_polar_tiny``; ``slicecli models``)."""
    options = dict(options or {})
    if name in ("sample4geo", "learned"):  # a shipped model's name works as its checkpoint's path
        weights = resolve_weights(weights)
    if name == "polar":
        if weights is not None:
            raise SlicecliError("encoder 'polar' is training-free and takes no --weights")
        enc = PolarEncoder(context, PolarSettings.from_dict(options))
    elif name == "precomputed":
        if options:
            raise SlicecliError(f"encoder 'precomputed' takes no settings (got {', '.join(sorted(options))})")
        enc = PrecomputedEncoder(weights)
    elif name == "sample4geo":
        enc = Sample4GeoEncoder(weights, **check_keys(Sample4GeoSettings, options, "sample4geo"))
    elif name == "learned":
        enc = LearnedEncoder(weights, **check_keys(LearnedSettings, options, "learned-encoder"))
    else:
        raise SlicecliError(f"unknown encoder {name!r}; choose one of {', '.join(ENCODERS)}")
    enc.progress = progress
    return enc
