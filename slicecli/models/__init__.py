"""The shipped models and recipes by name (:mod:`.catalog`: where their files are, and the name
-> path resolution every weights setting goes through) and their model cards' REFERENCE checks
(:mod:`.reference`, imported by whoever runs them: it needs the localization stages)."""

from slicecli.models.catalog import (BEST_ESTIMATOR, DEFAULT_WEIGHTS, FALLBACK_ESTIMATOR, MODELS, ShippedModel,
                                     bundle_root, default_estimator, estimator_weights, get_model, models_dir,
                                     recipe_path, recipes, resolve_weights, retrieval_encoder_for, sample_root)

__all__ = ["BEST_ESTIMATOR", "DEFAULT_WEIGHTS", "FALLBACK_ESTIMATOR", "MODELS", "ShippedModel", "bundle_root",
           "default_estimator", "estimator_weights", "get_model", "models_dir", "recipe_path", "recipes",
           "resolve_weights", "retrieval_encoder_for", "sample_root"]
