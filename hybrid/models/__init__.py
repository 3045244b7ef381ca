"""The object tier: ``HybridModel`` (fit, posterior, stream, sample, save, load), its file format, and the
scikit-learn compatible classifiers built on the pure core."""

from hybrid.models.estimators import StaticIntentClassifier, TemporalIntentClassifier
from hybrid.models.hybrid_model import HybridModel

__all__ = ["HybridModel", "StaticIntentClassifier", "TemporalIntentClassifier"]
