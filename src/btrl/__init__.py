"""btrl: world models for control from pixels with natural-video distractors."""

__version__ = "0.1.0"
