"""Configuration of the synthetic city generator: one flat dataclass, size presets, difficulty presets.

A configuration is built as ``defaults <- size preset <- difficulty preset <- user overrides``;
any key that is not a field of :class:`SynthConfig` is an error (a typo must not silently fall
back to a default).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from slicecli.errors import SlicecliError

# 1.1: the same pixels on AVX2 and AVX-512 CPUs (1.0 drew other pixels on AVX-512: pano.py, the light step)
GENERATOR_VERSION = "slicecli-synth 1.1"


@dataclass
class SynthConfig:
    """All generator parameters. Units: metres (m), pixels (px), degrees (deg)."""

    preset: str = "small"
    difficulty: str = "medium"
    seed: int = 0
    # Cities: each gets its own seed and style. The first half are the cross-area "train" cities,
    # the rest the "test" cities (like VIGOR's NewYork+Seattle vs SanFrancisco+Chicago).
    cities: list = field(default_factory=lambda: ["SynthA", "SynthB"])
    origin_lat: float = 40.0  # world origin (north-west corner of city 0), deg
    origin_lon: float = -75.0
    city_lon_step: float = 0.5  # deg of longitude between the origins of successive cities
    world_size_m: float = 1000.0  # side of the square world, m
    # Aerial tiles (VIGOR: 640 px at ~0.11 m/px, i.e. ~70 m on a side).
    tile_size_px: int = 640
    meters_per_pixel: float = 0.11
    # Ground panoramas.
    pano_width: int = 1024
    pano_height: int = 512
    camera_height_m: float = 2.5
    panos_per_city: int = 300
    test_fraction: float = 0.5  # same-area split: share of panoramas in the test file
    render_radius_m: float = 220.0  # geometry farther than this from the camera is not drawn
    jpeg_quality: int = 90
    png_compression: int = 6
    # World layout.
    block_size_m: tuple = (60.0, 130.0)  # block side lengths, min/max
    road_width_m: tuple = (9.0, 20.0)
    sidewalk_m: tuple = (2.5, 4.5)
    road_angle_deg: float = 3.0  # max tilt of a grid road (the "perturbed" grid)
    building_height_m: tuple = (5.0, 60.0)
    park_fraction: float = 0.12
    parking_fraction: float = 0.12
    texture_noise: float = 0.06  # relative amplitude of the world-anchored ground/roof texture
    texture_cell_m: float = 0.25  # grain size of that texture (coarser compresses better)
    # Difficulty knobs.
    repetition: float = 0.35  # probability that a building block copies a template block
    n_templates: int = 3  # size of the pool of repeated block templates
    occlusion: float = 1.0  # scales street trees and parked cars (0 = none)
    cars_moved: float = 0.3  # share of parked cars moved/removed between aerial and ground capture
    light_change: float = 0.15  # ground capture brightness/gamma change (0 = same light)
    color_shift: float = 0.06  # ground capture per-channel gain change
    sun_change_deg: float = 60.0  # azimuth difference of the sun between the two captures
    shadow_strength: float = 0.45  # darkening of cast shadows (aerial and ground)
    season: str = "summer"  # vegetation on the ground capture: summer | autumn | winter

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


SIZE_PRESETS = {
    # ~0.5 km, small tiles (same ~70 m footprint as VIGOR), committed under sample_data/.
    "sample": dict(
        world_size_m=460.0,
        tile_size_px=256,
        meters_per_pixel=0.275,
        panos_per_city=24,
        cities=["SynthA", "SynthB"],
        jpeg_quality=85,
        texture_noise=0.03,  # coarse, faint grain: keeps the committed PNG tiles small
        texture_cell_m=1.0,
    ),
    "small": dict(world_size_m=1000.0, panos_per_city=300),
    # >= 2 km so that 1-km GPS gating removes most of the gallery.
    "city": dict(world_size_m=2200.0, panos_per_city=1500, cities=["SynthA", "SynthB", "SynthC", "SynthD"]),
}

DIFFICULTY_PRESETS = {
    "easy": dict(
        repetition=0.0, occlusion=0.4, cars_moved=0.0, light_change=0.0, color_shift=0.0,
        sun_change_deg=0.0, shadow_strength=0.3, season="summer",
    ),
    "medium": {},
    "hard": dict(
        repetition=0.7, n_templates=2, occlusion=1.8, cars_moved=0.8, light_change=0.35,
        color_shift=0.12, sun_change_deg=150.0, shadow_strength=0.6, season="autumn",
    ),
}

SEASONS = ("summer", "autumn", "winter")
_TUPLE_FIELDS = {f.name for f in dataclasses.fields(SynthConfig) if isinstance(f.default, tuple)}


def make_config(preset: str = "small", difficulty: str = "medium", overrides: dict | None = None,
                source=None) -> SynthConfig:
    """Merge defaults, the size preset, the difficulty preset and ``overrides`` (unknown keys: error).

    ``source`` names where ``overrides`` came from (a file), for error messages.
    """
    if preset not in SIZE_PRESETS:
        raise SlicecliError(f"unknown preset {preset!r} (choose from {', '.join(SIZE_PRESETS)})")
    if difficulty not in DIFFICULTY_PRESETS:
        raise SlicecliError(
            f"unknown difficulty {difficulty!r} (choose from {', '.join(DIFFICULTY_PRESETS)})")
    names = {f.name for f in dataclasses.fields(SynthConfig)}
    merged = {"preset": preset, "difficulty": difficulty}
    merged.update(SIZE_PRESETS[preset])
    merged.update(DIFFICULTY_PRESETS[difficulty])
    for k, v in (overrides or {}).items():
        if k not in names:
            raise SlicecliError(f"unknown synth parameter {k!r}", path=source)
        merged[k] = v
    for k in _TUPLE_FIELDS & merged.keys():
        v = merged[k]
        if not (isinstance(v, (list, tuple)) and len(v) == 2):
            raise SlicecliError(f"parameter {k!r} must be a [min, max] pair, got {v!r}", path=source)
        merged[k] = (float(v[0]), float(v[1]))
    conf = SynthConfig(**merged)
    _validate(conf, source)
    return conf


def load_overrides(path) -> dict:
    """Read a JSON object of parameter overrides."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SlicecliError("config file not found", path=path) from None
    except json.JSONDecodeError as exc:
        raise SlicecliError(f"invalid JSON: {exc.msg}", path=path, line=exc.lineno) from None
    if not isinstance(data, dict):
        raise SlicecliError("config file must hold a JSON object", path=path)
    return data


def _validate(c: SynthConfig, source) -> None:
    def bad(msg):
        raise SlicecliError(msg, path=source)

    if c.season not in SEASONS:
        bad(f"season must be one of {', '.join(SEASONS)}, got {c.season!r}")
    if not c.cities or len(set(c.cities)) != len(c.cities):
        bad("cities must be a non-empty list of distinct names")
    for name in c.cities:
        if not isinstance(name, str) or not name.isidentifier():
            bad(f"city name {name!r} must be a plain identifier")
    if c.tile_size_px < 32 or c.tile_size_px % 2:
        bad("tile_size_px must be an even number >= 32")
    if c.pano_width < 64 or c.pano_height * 2 != c.pano_width:
        bad("pano_width must be twice pano_height (equirectangular), at least 64")
    tile_m = c.tile_size_px * c.meters_per_pixel
    if c.world_size_m < 2.5 * tile_m:
        bad(f"world_size_m must be at least 2.5 tile spans ({2.5 * tile_m:.0f} m)")
    if not (0.0 < c.test_fraction < 1.0):
        bad("test_fraction must be in (0, 1)")
    for k in ("repetition", "cars_moved", "park_fraction", "parking_fraction"):
        if not (0.0 <= getattr(c, k) <= 1.0):
            bad(f"{k} must be in [0, 1]")
    if c.occlusion < 0 or c.n_templates < 1 or c.panos_per_city < 1:
        bad("occlusion must be >= 0, n_templates and panos_per_city >= 1")
    if c.camera_height_m <= 0.2:
        bad("camera_height_m must be > 0.2")
