"""The network rewritten for export: the same weights and outputs, fewer graph nodes.

At batch 1 the ONNX graph is a long chain of small operators, and onnxruntime pays a fixed cost
per node (dispatch, and a layout reorder around every convolution that meets a reshape).
:func:`lean_copy` returns a copy of a trained network in its export form, which each module of
the network defines beside its own forward (``prepare_export``), so that a change to a module
changes its export form in the same place:

- every BatchNorm folded into its convolution (timm's ``ConvNorm.fuse``), and the ImageNet
  standard deviation into each backbone's first convolution (the mean stays a subtraction: the
  convolution zero-pads the *normalised* image): ``model/backbone.py``;
- timm's cascaded group attention on the (B, C, N) map, each head's query/key/value projection
  one MatMul, the query scale folded into its depthwise convolution, each head's bias table a
  constant; the heads stay one after another, since each reads the previous head's output:
  ``model/group_attention.py``;
- the decoder's and the fusion's attention as plain matrix products on (B * N, C) tokens with
  the scale folded into the query weights (one Gemm a linear layer), the fusion gate folded
  into its output projection: ``model/decoder.py``, ``model/fusion.py``;
- the decoder's last block evaluated only for the prediction tokens when nothing downstream
  reads the others (learnable tokens and the per-step MLP future head):
  ``EfficientFuser.prepare_export``.

Only export uses it; training and eager inference run the network as built. Outputs equal the
original's to float rounding (tests/test_lean_export.py).
"""

from __future__ import annotations

import copy

from efficientfuser.model import EfficientFuser


def lean_copy(model: EfficientFuser) -> EfficientFuser:
    """A copy of ``model`` (eval mode) rewritten for export; ``model`` is left as it is."""
    lean = copy.deepcopy(model)
    lean.prepare_export()
    return lean
