"""The EfficientFuser network: backbones, cross-attention fusion, decoder, heads."""

from efficientfuser.model.efficientfuser import INPUT_NAMES, OUTPUT_NAMES, EfficientFuser, build_model, example_inputs

__all__ = ["EfficientFuser", "build_model", "example_inputs", "INPUT_NAMES", "OUTPUT_NAMES"]
