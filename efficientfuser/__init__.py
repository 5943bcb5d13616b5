"""EfficientFuser: a compact end-to-end driving network."""

__version__ = "0.1.0"
