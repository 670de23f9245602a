"""Synthetic city generator: a procedural 2.5-D world rendered to aerial tiles, ground panoramas
and depth, written in the real VIGOR layout (SPEC 5.1).

Entry point: :func:`~slicecli.synth.generate.main` (``slicecli synth``). Stages, one module each:
:mod:`~slicecli.synth.config` (parameters and presets), :mod:`~slicecli.synth.world` (the vector
world), :mod:`~slicecli.synth.raster` (top-down tiles), :mod:`~slicecli.synth.pano` (panoramas and
depth), :mod:`~slicecli.synth.writer` (files).
"""

from __future__ import annotations

from slicecli.synth.config import DIFFICULTY_PRESETS, SIZE_PRESETS, SynthConfig, make_config
from slicecli.synth.generate import main

__all__ = ["main", "make_config", "SynthConfig", "SIZE_PRESETS", "DIFFICULTY_PRESETS"]
