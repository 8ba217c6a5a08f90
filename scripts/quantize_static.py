"""ONNX Runtime *static* (QDQ) int8 quantization of DINOv2-S, calibrated on real gallery
tiles: makes the `dinov2-vits14-int8-static` model (models/dinov2-vits14-int8-static.toml),
whose quantized products OpenVINO runs in int8 (AMX / AVX-512 VNNI) and the rest in f32.

Two uses:
- **Calibration** (by hand, once; the result is committed): `--calib` galleries give the
  activation ranges, and `--write-ranges FILE` saves the scale and zero point chosen for
  every quantized activation (models/dinov2-vits14-int8-static.ranges.json).
- **Set-up** (scripts/setup.sh): `--ranges FILE` quantizes with those committed scales
  (ONNX Runtime's TensorQuantOverrides) and no calibration data, so the file's bytes do not
  depend on the machine's floating point and setup can check its sha256.

The model is first smoothed (`--smooth`, the int8 model's committed power-of-two SmoothQuant
scales, exact in f32; quantize_model.py), cut down (onnx.utils.Extractor) to the tensors
skyfix reads (TENSORS, which become the graph outputs), optionally run through
quant_pre_process, then quantized with quantize_static (QuantFormat.QDQ). Calibration tiles
come from skyfix gallery SQLite files (table `tiles`, column `image`): `--n` tiles spread
evenly over the galleries' ids (see calib_ids), pre-processed like skyfix does
(src/embed/mod.rs: Catmull-Rom resize to 224, /255, (x - mean) / std, NCHW float32, RGB).
Needs onnxruntime 1.22, onnx 1.18 (scripts/quantize-requirements.txt), and Pillow to
calibrate.

The shipped model was calibrated with (galleries of scripts/smooth_scales.py's docstring,
none of Brighton or NAIP, the sets that measure accuracy):

    python quantize_static.py models/vit_s_focus.onnx /tmp/q.onnx \
        --smooth models/dinov2-vits14-int8.smooth.json \
        --calib xbd2009.sqlite --calib xbd2011.sqlite --calib colorado.sqlite --n 64 \
        --method minmax --per-channel --no-output-q --const-matmul-only --no-preprocess \
        --write-ranges models/dinov2-vits14-int8-static.ranges.json

    python quantize_static.py SRC DST (--calib G1.sqlite [--calib G2.sqlite] | --ranges FILE)
        [--smooth FILE] [--write-ranges FILE] [--n 64]
        [--method minmax|entropy|percentile] [--percentile 99.999] [--per-channel]
        [--ops MatMul[,Conv,...]] [--const-matmul-only] [--activation-type QUInt8|QInt8]
        [--weight-type QInt8|QUInt8] [--act-symmetric] [--no-output-q] [--no-preprocess]
"""

import argparse
import io
import json
import os
import sqlite3
import sys
import tempfile

import numpy as np
import onnx
# The tensors skyfix reads and the final check are quantize_model.py's (this folder).
from quantize_model import TENSORS, keep_if_complete, load_exponents, smoothed_file

INPUT = "input_image"
SIZE = 224
MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def open_ro(path):
    return sqlite3.connect(f"file:{os.path.abspath(path)}?mode=ro", uri=True)


def all_ids(path):
    with open_ro(path) as c:
        return [r[0] for r in c.execute("SELECT id FROM tiles ORDER BY id")]


def calib_ids(path, m):
    """`m` ids spread evenly over the gallery's ids (the middles of m equal slices)."""
    ids = all_ids(path)
    m = min(m, len(ids))
    return [ids[(2 * i + 1) * len(ids) // (2 * m)] for i in range(m)]


def load_tiles(path, ids):
    """Pre-processed [len(ids), 3, 224, 224] float32, in the order of `ids`."""
    out = np.empty((len(ids), 3, SIZE, SIZE), dtype=np.float32)
    with open_ro(path) as c:
        for k, i in enumerate(ids):
            (blob,) = c.execute("SELECT image FROM tiles WHERE id = ?", (i,)).fetchone()
            out[k] = preprocess(blob)
    return out


def preprocess(blob):
    from PIL import Image

    img = Image.open(io.BytesIO(blob)).convert("RGB")
    if img.size != (SIZE, SIZE):
        # PIL's BICUBIC is Catmull-Rom (a = -0.5), the filter skyfix resizes with.
        img = img.resize((SIZE, SIZE), Image.BICUBIC)
    x = np.asarray(img, dtype=np.float32) / 255.0
    x = (x - MEAN) / STD
    return x.transpose(2, 0, 1)


def prune(src, dst):
    """`src` cut down to the nodes that feed TENSORS, which become its outputs."""
    m = onnx.shape_inference.infer_shapes(onnx.load(src))
    known = {v.name for v in list(m.graph.value_info) + list(m.graph.output)}
    # shape inference does not reach every tensor of this export; name the rest (float)
    for t in TENSORS:
        if t not in known:
            m.graph.value_info.append(onnx.helper.make_tensor_value_info(t, onnx.TensorProto.FLOAT, None))
    e = onnx.utils.Extractor(m)
    sub = e.extract_model([i.name for i in m.graph.input], TENSORS)
    onnx.save(sub, dst)


def histogram_per_batch():
    """ORT 1.22's histogram calibrators (entropy, percentile) keep every calibrated tensor of
    every batch in memory before building histograms (CalibMaxIntermediateOutputs only
    works for MinMax, and there drops data): feed them one batch at a time instead; their
    collector merges histograms across calls."""
    from onnxruntime.quantization import calibrate

    orig = calibrate.HistogramCalibrater.collect_data

    class One(calibrate.CalibrationDataReader):
        def __init__(self, b):
            self.b = b

        def get_next(self):
            b, self.b = self.b, None
            return b

    def collect_data(self, reader):
        while True:
            b = reader.get_next()
            if not b:
                break
            orig(self, One(b))

    calibrate.HistogramCalibrater.collect_data = collect_data


def main() -> int:
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    ap = argparse.ArgumentParser()
    ap.add_argument("src")
    ap.add_argument("dst")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--calib", action="append", help="gallery .sqlite")
    src.add_argument("--ranges", metavar="FILE", help="committed activation scales (--write-ranges)")
    ap.add_argument("--write-ranges", metavar="FILE", help="save the activation scales chosen")
    ap.add_argument("--smooth", metavar="FILE", help="smoothing exponents (scripts/smooth_scales.py)")
    ap.add_argument("--n", type=int, default=64, help="calibration tiles in all")
    ap.add_argument("--batch", type=int, default=8, help="calibration batch")
    ap.add_argument("--method", default="minmax", choices=["minmax", "entropy", "percentile"])
    ap.add_argument("--percentile", type=float, default=99.999)
    ap.add_argument("--per-channel", action="store_true")
    ap.add_argument("--ops", default="MatMul")
    ap.add_argument(
        "--const-matmul-only",
        action="store_true",
        help="leave MatMuls without a constant side (attention products) in f32",
    )
    ap.add_argument("--activation-type", default="QUInt8", choices=["QUInt8", "QInt8"])
    ap.add_argument("--weight-type", default="QInt8", choices=["QUInt8", "QInt8"])
    ap.add_argument("--act-symmetric", action="store_true")
    ap.add_argument(
        "--no-output-q",
        action="store_true",
        help="no Q/DQ on the outputs of the quantized op types (OpTypesToExcludeOutputQuantization)",
    )
    ap.add_argument("--no-preprocess", action="store_true", help="skip quant_pre_process")
    a = ap.parse_args()

    overrides = {}
    if a.ranges:
        # Every activation's scale is given: the calibration pass (still run by quantize_static)
        # decides nothing, so one fixed pseudo-random image feeds it.
        overrides = read_ranges(a.ranges, a.activation_type)
        data = np.random.default_rng(0).standard_normal((1, 3, SIZE, SIZE), dtype=np.float32)
        a.method = "minmax"
    else:
        per = [a.n // len(a.calib) + (k < a.n % len(a.calib)) for k in range(len(a.calib))]
        data = np.concatenate([load_tiles(g, calib_ids(g, m)) for g, m in zip(a.calib, per)])

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.i = 0

        def get_next(self):
            if self.i >= len(data):
                return None
            b = data[self.i : self.i + a.batch]
            self.i += a.batch
            return {INPUT: b}

        def rewind(self):
            self.i = 0

    with tempfile.TemporaryDirectory() as tmp:
        source = a.src
        if a.smooth:
            source = smoothed_file(a.src, load_exponents(a.smooth), tmp)
        pruned = os.path.join(tmp, "pruned.onnx")
        prune(source, pruned)
        model_in = pruned
        if not a.no_preprocess:
            model_in = os.path.join(tmp, "pre.onnx")
            quant_pre_process(pruned, model_in, skip_symbolic_shape=False)
        m = onnx.load(model_in)
        inits = {i.name for i in m.graph.initializer}
        consts = inits | {o for n in m.graph.node if n.op_type == "Constant" for o in n.output}
        exclude = []
        if a.const_matmul_only:
            exclude = [
                n.name
                for n in m.graph.node
                if n.op_type == "MatMul" and not any(i in consts for i in n.input)
            ]
        del m
        method = {
            "minmax": CalibrationMethod.MinMax,
            "entropy": CalibrationMethod.Entropy,
            "percentile": CalibrationMethod.Percentile,
        }[a.method]
        extra = {"ActivationSymmetric": a.act_symmetric, "WeightSymmetric": True}
        if overrides:
            extra["TensorQuantOverrides"] = overrides
        if a.no_output_q:
            extra["OpTypesToExcludeOutputQuantization"] = a.ops.split(",")
        if a.method != "minmax":
            histogram_per_batch()
        if a.method == "percentile":
            extra["CalibPercentile"] = a.percentile
        part = a.dst + ".part"
        quantize_static(
            model_in,
            part,
            Reader(),
            quant_format=QuantFormat.QDQ,
            op_types_to_quantize=a.ops.split(","),
            per_channel=a.per_channel,
            activation_type=getattr(QuantType, a.activation_type),
            weight_type=getattr(QuantType, a.weight_type),
            nodes_to_exclude=exclude,
            calibrate_method=method,
            extra_options=extra,
        )
        if overrides:
            # Every quantized activation has a committed scale, and every committed scale a
            # quantized activation (one without would have been calibrated on the dummy image).
            made = set(activation_ranges(part))
            for names, what in ((set(overrides) - made, "names tensors the model does not quantize"),
                                (made - set(overrides), "has no scale for quantized tensors")):
                if names:
                    os.remove(part)
                    print(f"quantize_static: {a.ranges} {what}: {', '.join(sorted(names)[:3])}",
                          file=sys.stderr)
                    return 1
        if a.write_ranges:
            write_ranges(part, a.write_ranges)
    return keep_if_complete(part, a.dst, "quantize_static")


def activation_ranges(path):
    """Activation tensor -> (scale, zero point) of every QuantizeLinear of a non-constant
    tensor in the QDQ model `path`."""
    from onnx import numpy_helper

    m = onnx.load(path)
    init = {i.name: numpy_helper.to_array(i) for i in m.graph.initializer}
    return {
        n.input[0]: (float(init[n.input[1]]), int(init[n.input[2]]))
        for n in m.graph.node
        if n.op_type == "QuantizeLinear" and n.input[0] not in init
    }


def write_ranges(model, path):
    """Saves `activation_ranges(model)` as JSON: {"scales": {tensor: [scale, zero point]}}
    (the float32 scales as exact doubles)."""
    r = sorted(activation_ranges(model).items())
    lines = [f"  {json.dumps(k)}: {json.dumps(list(v))}" for k, v in r]
    with open(path, "w") as f:
        f.write('{"scales": {\n' + ",\n".join(lines) + "\n}}\n")


def read_ranges(path, activation_type):
    """`write_ranges`'s file as ONNX Runtime TensorQuantOverrides."""
    zp = np.uint8 if activation_type == "QUInt8" else np.int8
    with open(path) as f:
        scales = json.load(f)["scales"]
    return {
        t: [{"scale": np.array(s, dtype=np.float32), "zero_point": np.array(z, dtype=zp)}]
        for t, (s, z) in scales.items()
    }


if __name__ == "__main__":
    sys.exit(main())
