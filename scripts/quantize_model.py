"""Quantizes the shipped DINOv2-S (models/vit_s_focus.onnx) to int8 with ONNX Runtime's own
dynamic quantization: the weights of every MatMul become int8 (per output channel), its
activations are quantized per batch at run time. The patch-embedding Conv and the
attention products (activation x activation) stay f32: ONNX Runtime's CPU provider has no
int8-weight ConvInteger, and dynamic quantization only quantizes products with a constant
side.

Run by scripts/setup.sh in a throw-away venv with pinned onnxruntime and onnx (see
scripts/quantize-requirements.txt); setup checks the output's sha256. Afterwards the
tensors skyfix reads (the manifests' `output`, and the blocks `skyfix adapt` reads) are
checked to still be produced by a node, so a quantizer that renamed them fails here, not
at embedding time.

    python quantize_model.py SRC DST [--weight-type QUInt8|QInt8] [--per-tensor]
"""

import argparse
import os
import sys

import onnx
from onnxruntime.quantization import QuantType, quantize_dynamic

# Tensors skyfix fetches from this model: the shipped manifests' output and the two blocks
# `skyfix adapt` reads (src/adapt: VLAD tokens and patch descriptors).
TENSORS = [
    "/backbone/layernorm/Add_1_output_0",
    "/backbone/encoder/layer.5/Add_1_output_0",
    "/backbone/encoder/layer.7/Add_1_output_0",
]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("src")
    ap.add_argument("dst")
    ap.add_argument("--weight-type", default="QUInt8", choices=["QUInt8", "QInt8"])
    ap.add_argument("--per-tensor", action="store_true", help="one scale per weight matrix")
    a = ap.parse_args()

    part = a.dst + ".part"
    quantize_dynamic(
        a.src,
        part,
        op_types_to_quantize=["MatMul"],
        per_channel=not a.per_tensor,
        weight_type=getattr(QuantType, a.weight_type),
    )
    return keep_if_complete(part, a.dst, "quantize_model")


def keep_if_complete(part: str, dst: str, prog: str) -> int:
    """Renames the quantized `part` to `dst` when it still produces every tensor skyfix
    reads (TENSORS); otherwise removes it and says which are missing (exit status 1)."""
    model = onnx.load(part)
    produced = {o for n in model.graph.node for o in n.output}
    missing = [t for t in TENSORS if t not in produced]
    if missing:
        os.remove(part)
        print(f"{prog}: {dst} would lack tensor(s) {', '.join(missing)}", file=sys.stderr)
        return 1
    os.replace(part, dst)
    return 0


if __name__ == "__main__":
    sys.exit(main())
