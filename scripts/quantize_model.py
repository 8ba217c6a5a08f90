"""Quantizes the shipped DINOv2-S (models/vit_s_focus.onnx) to int8 with ONNX Runtime's own
dynamic quantization: the weights of every MatMul become int8 (per output channel), its
activations are quantized per batch at run time. The patch-embedding Conv and the
attention products (activation x activation) stay f32: ONNX Runtime's CPU provider has no
int8-weight ConvInteger, and dynamic quantization only quantizes products with a constant
side.

With `--smooth FILE` (setup passes models/dinov2-vits14-int8.smooth.json) the model is first
smoothed (SmoothQuant, Xiao et al. 2023): a few input channels of the dense layers carry
activations 10-30x the others' (129.6 against a median of 4.1 after block 1's second
LayerNorm), and one scale per batch for the whole activation spends the 8 bits on them.
Each such input channel j is divided by s_j and the weight row j multiplied by s_j, which
leaves the f32 model's function as it was: the division goes into the LayerNorm before
the query/key/value and fc1 layers, and into the value projection before the attention
output layer (attention mixes tokens, never channels). The s_j are powers of two, from
scripts/smooth_scales.py (exponents in FILE), so the f32 rewrite is exact and the bytes do
not depend on the machine.

Run by scripts/setup.sh in a throw-away venv with pinned onnxruntime and onnx (see
scripts/quantize-requirements.txt); setup checks the output's sha256. Afterwards the
tensors skyfix reads (the manifests' `output`, and the blocks `skyfix adapt` reads) are
checked to still be produced by a node, so a quantizer that renamed them fails here, not
at embedding time.

    python quantize_model.py SRC DST [--smooth FILE] [--weight-type QUInt8|QInt8] [--per-tensor]
"""

import argparse
import json
import os
import sys
import tempfile

import numpy as np
import onnx
import onnxruntime as ort
from onnx import numpy_helper
from onnxruntime.quantization import QuantType, quantize_dynamic

# Tensors skyfix fetches from this model: the shipped manifests' output and the two blocks
# `skyfix adapt` reads (src/adapt: VLAD tokens and patch descriptors).
TENSORS = [
    "/backbone/layernorm/Add_1_output_0",
    "/backbone/encoder/layer.5/Add_1_output_0",
    "/backbone/encoder/layer.7/Add_1_output_0",
]


# The smoothed activations of block L, by the key of the smoothing file: the tensor that feeds
# the dense layers, and where its channels' division goes.
BLOCK = "/backbone/encoder/layer.{}/"
LAYERS = 12


def smoothed_inputs(layer: int) -> dict:
    """Key -> (activation tensor, LayerNorm parameter prefix or None) of one block."""
    p = BLOCK.format(layer)
    n = f"backbone.encoder.layer.{layer}."
    return {
        f"layer.{layer}.norm1": (p + "norm1/Add_1_output_0", n + "norm1."),
        f"layer.{layer}.norm2": (p + "norm2/Add_1_output_0", n + "norm2."),
        f"layer.{layer}.value": (p + "attention/attention/Reshape_3_output_0", None),
    }


def dense_weights(model: onnx.ModelProto) -> dict:
    """Activation tensor -> names of the constant weights of the MatMuls (dense layers) that
    read it."""
    init = {i.name for i in model.graph.initializer}
    out = {}
    for nd in model.graph.node:
        if nd.op_type == "MatMul" and nd.input[1] in init:
            out.setdefault(nd.input[0], []).append(nd.input[1])
    return out


def smooth(model: onnx.ModelProto, exponents: dict) -> None:
    """Divides each smoothed activation channel j by 2^e_j and multiplies the rows j of the
    weights that read it by 2^e_j (`exponents`: key of `smoothed_inputs` -> list of e_j), in
    place. Raises ValueError when the graph is not the one the keys describe."""
    init = {i.name: i for i in model.graph.initializer}
    users = {}
    for nd in model.graph.node:
        for i in nd.input:
            users.setdefault(i, []).append(nd)
    dense = dense_weights(model)

    def array(name):
        if len(users.get(name, [])) != 1:
            raise ValueError(f"{name} is not read by exactly one node")
        return numpy_helper.to_array(init[name])

    def put(name, a):
        init[name].CopyFrom(numpy_helper.from_array(a.astype(np.float32), name))

    for layer in range(LAYERS):
        inputs = smoothed_inputs(layer)
        for key, (tensor, norm) in inputs.items():
            e = np.asarray(exponents[key], dtype=np.float64)
            s = np.exp2(e)
            if tensor not in dense:
                raise ValueError(f"no dense layer reads {tensor}")
            for w in dense[tensor]:
                a = array(w)
                if a.shape[0] != len(s):
                    raise ValueError(f"{w} has {a.shape[0]} input channels, {key} has {len(s)} scales")
                put(w, a * s[:, None].astype(a.dtype))
            if norm is not None:
                for t in (norm + "weight", norm + "bias"):
                    put(t, array(t) / s.astype(np.float32))
            else:
                # The attention output's channels are the value projection's.
                v = [nd for nd in users[inputs[f"layer.{layer}.norm1"][0]]
                     if nd.name.endswith("/attention/attention/value/MatMul")]
                if len(v) != 1:
                    raise ValueError(f"block {layer} has no single value projection")
                w, b = v[0].input[1], f"backbone.encoder.layer.{layer}.attention.attention.value.bias"
                put(w, array(w) / s[None, :].astype(np.float32))
                put(b, array(b) / s.astype(np.float32))


def load_exponents(path: str) -> dict:
    with open(path) as f:
        return json.load(f)["exponents"]


def quantize(src: str, dst: str, exponents=None, per_channel=True, weight_type="QUInt8") -> None:
    """Dynamic int8 quantization of every MatMul with a constant weight, after `smooth` when
    `exponents` are given."""
    with tempfile.TemporaryDirectory(dir=os.path.dirname(os.path.abspath(dst))) as d:
        if exponents is not None:
            src = smoothed_file(src, exponents, d)
        quantize_dynamic(src, dst, op_types_to_quantize=["MatMul"], per_channel=per_channel,
                         weight_type=getattr(QuantType, weight_type))


def smoothed_file(src: str, exponents: dict, folder: str) -> str:
    """`src` smoothed (`smooth`) and saved in `folder`; returns the new file's path. Raises
    ValueError when the rewrite changed the f32 model's output on a fixed image."""
    model = onnx.load(src)
    before = f32_output(model)
    smooth(model, exponents)
    after = f32_output(model)
    # The rewrite keeps the f32 function (the scales are powers of two: only the order of the
    # fused kernels' sums may differ).
    err = float(np.abs(after - before).max() / np.abs(before).max())
    if err > 1e-4:
        raise ValueError(f"smoothing changed the f32 model's output by {err:.2e} (relative)")
    path = os.path.join(folder, "smoothed.onnx")
    onnx.save(model, path)
    return path


def f32_output(model: onnx.ModelProto) -> np.ndarray:
    """The backbone's output (TENSORS[0]) for one fixed pseudo-random image."""
    m = onnx.ModelProto()
    m.CopyFrom(model)
    m.graph.output.append(onnx.helper.make_tensor_value_info(TENSORS[0], onnx.TensorProto.FLOAT, None))
    s = ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"])
    x = np.random.default_rng(0).standard_normal((1, 3, 224, 224), dtype=np.float32)
    return s.run([TENSORS[0]], {"input_image": x})[0]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("src")
    ap.add_argument("dst")
    ap.add_argument("--smooth", metavar="FILE", help="smoothing exponents (scripts/smooth_scales.py)")
    ap.add_argument("--weight-type", default="QUInt8", choices=["QUInt8", "QInt8"])
    ap.add_argument("--per-tensor", action="store_true", help="one scale per weight matrix")
    a = ap.parse_args()

    part = a.dst + ".part"
    quantize(a.src, part, load_exponents(a.smooth) if a.smooth else None,
             per_channel=not a.per_tensor, weight_type=a.weight_type)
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
