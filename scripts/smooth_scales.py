"""Calibrates the smoothing of the int8 model (scripts/quantize_model.py --smooth): writes
models/dinov2-vits14-int8.smooth.json, the power-of-two exponents of every smoothed input
channel. Setup does not run this script; it applies the committed file, so the int8 model's
bytes (and sha256) do not depend on the machine's floating point.

SmoothQuant (Xiao et al. 2023, "SmoothQuant: Accurate and Efficient Post-Training
Quantization for Large Language Models"): for an input channel j of the dense layers that
read one activation X, s_j = max|X_j|^alpha / max_k |W_jk|^(1 - alpha), where max|X_j| is
measured on calibration tiles and the weight maximum runs over every layer that reads X;
s_j is rounded to a power of two. alpha is chosen from ALPHAS by the int8 model's mean
cosine error against the f32 vectors on held-out tiles of the same galleries (not on the
data the README's accuracy figures come from: Brighton and NAIP).

The file in the repository was made with (galleries built by `skyfix build` from
../shared/data, with a Python 3.11 venv holding scripts/quantize-requirements.txt and pillow):

    skyfix build --db xbd2009.sqlite --mosaic xbd_joplin/joplin-tornado_00000000_pre.tif@2009 \\
        --zoom 18 --tile-px 224 --scales 1 --spacing-m 20
    skyfix build --db xbd2011.sqlite --mosaic xbd_joplin/joplin-tornado_00000000_post.tif@2011 \\
        --zoom 18 --tile-px 224 --scales 1 --spacing-m 20
    skyfix build --db colorado.sqlite \\
        --mosaic colorado_hro/201404_13SED190110_201404_0x1500m_CL_1.tif@2014 --tile-px 256 --spacing-m 10
    python scripts/smooth_scales.py --held-out 96 xbd2009.sqlite xbd2011.sqlite colorado.sqlite

    python smooth_scales.py GALLERY.sqlite... [--calibrate 24] [--held-out 48] [--seed 1]
        [--model models/vit_s_focus.onnx] [-o models/dinov2-vits14-int8.smooth.json]
"""

import argparse
import io
import json
import os
import random
import sqlite3
import sys
import tempfile

import numpy as np
import onnx
import onnxruntime as ort
from PIL import Image

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from quantize_model import LAYERS, TENSORS, dense_weights, quantize, smoothed_inputs  # noqa: E402

ALPHAS = [0.4, 0.5, 0.6, 0.7, 0.8]
OUTPUT = TENSORS[0]
# The default manifest's pre-processing (models/dinov2-vits14.toml).
SIZE = 224
MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)
BATCH = 8


def tiles(db: str, n: int, seed: int) -> np.ndarray:
    """n tiles of the gallery `db` in random order (seeded), pre-processed, [n, 3, 224, 224]."""
    c = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    ids = [r[0] for r in c.execute("SELECT id FROM tiles ORDER BY id")]
    random.Random(seed).shuffle(ids)
    out = []
    for i in ids[:n]:
        (blob,) = c.execute("SELECT image FROM tiles WHERE id = ?", (i,)).fetchone()
        im = Image.open(io.BytesIO(blob)).convert("RGB").resize((SIZE, SIZE), Image.BILINEAR)
        out.append(((np.asarray(im, np.float32) / 255 - MEAN) / STD).transpose(2, 0, 1))
    return np.stack(out)


def session(path_or_bytes) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    return ort.InferenceSession(path_or_bytes, so, providers=["CPUExecutionProvider"])


def vectors(s: ort.InferenceSession, x: np.ndarray) -> np.ndarray:
    vs = []
    for i in range(0, len(x), BATCH):
        o = s.run([OUTPUT], {"input_image": x[i:i + BATCH]})[0]
        v = o[:, 1:].mean(1)
        vs.append(v / np.linalg.norm(v, axis=1, keepdims=True))
    return np.concatenate(vs)


def activation_max(model_path: str, x: np.ndarray) -> dict:
    """Per-channel max |value| of every smoothed activation over the tiles x."""
    m = onnx.load(model_path)
    names = [t for layer in range(LAYERS) for t, _ in smoothed_inputs(layer).values()]
    for n in names:
        m.graph.output.append(onnx.helper.make_tensor_value_info(n, onnx.TensorProto.FLOAT, None))
    s = session(m.SerializeToString())
    mx = {}
    for i in range(0, len(x), BATCH):
        for n, o in zip(names, s.run(names, {"input_image": x[i:i + BATCH]})):
            a = np.abs(o).reshape(-1, o.shape[-1]).max(0)
            mx[n] = np.maximum(mx[n], a) if n in mx else a
    return mx


def weight_max(model: onnx.ModelProto) -> dict:
    """Per-input-channel max |weight| over the dense layers that read each smoothed tensor."""
    init = {i.name: i for i in model.graph.initializer}
    return {t: np.max([np.abs(onnx.numpy_helper.to_array(init[w])).max(1) for w in ws], axis=0)
            for t, ws in dense_weights(model).items()}


def exponents(xmax: dict, wmax: dict, alpha: float) -> dict:
    e = {}
    for layer in range(LAYERS):
        for key, (t, _) in smoothed_inputs(layer).items():
            x = np.maximum(xmax[t].astype(np.float64), 1e-5)
            w = np.maximum(wmax[t].astype(np.float64), 1e-5)
            e[key] = [int(v) for v in np.round(np.log2(x ** alpha / w ** (1 - alpha)))]
    return e


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("galleries", nargs="+")
    ap.add_argument("--calibrate", type=int, default=24, help="calibration tiles per gallery")
    ap.add_argument("--held-out", type=int, default=48, help="tiles per gallery that choose alpha")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--model", default="models/vit_s_focus.onnx")
    ap.add_argument("-o", "--out", default="models/dinov2-vits14-int8.smooth.json")
    a = ap.parse_args()

    cal, held = [], []
    for g in a.galleries:
        x = tiles(g, a.calibrate + a.held_out, a.seed)
        cal.append(x[:a.calibrate])
        held.append(x[a.calibrate:])
    cal, held = np.concatenate(cal), np.concatenate(held)
    with tempfile.TemporaryDirectory() as d:
        # The backbone only (the saliency head is not run by skyfix).
        f32 = os.path.join(d, "f32.onnx")
        onnx.utils.extract_model(a.model, f32, ["input_image"], [OUTPUT], check_model=False)
        xmax = activation_max(f32, cal)
        wmax = weight_max(onnx.load(f32))
        ref = vectors(session(f32), held)
        trials = []
        for alpha in [None] + ALPHAS:
            e = None if alpha is None else exponents(xmax, wmax, alpha)
            q = os.path.join(d, "int8.onnx")
            quantize(f32, q, e)
            cos = (vectors(session(q), held) * ref).sum(1)
            trials.append({"alpha": alpha, "mean_cos_error": float(1 - cos.mean()),
                           "min_cos": float(cos.min()), "exponents": e})
            print(f"alpha {alpha}: mean cosine error {1 - cos.mean():.3e}, min cosine {cos.min():.5f}",
                  file=sys.stderr)
    best = min((t for t in trials if t["alpha"] is not None), key=lambda t: t["mean_cos_error"])
    doc = {
        "method": "SmoothQuant, power-of-two scales (scripts/smooth_scales.py)",
        "alpha": best["alpha"],
        "calibration": {"galleries": [os.path.basename(g) for g in a.galleries],
                        "tiles_per_gallery": a.calibrate, "held_out_per_gallery": a.held_out,
                        "seed": a.seed, "onnxruntime": ort.__version__},
        "held_out": [{k: t[k] for k in ("alpha", "mean_cos_error", "min_cos")} for t in trials],
    }
    # The exponents last, one line per smoothed tensor.
    e = best["exponents"]
    text = json.dumps(doc, indent=1)[:-2] + ',\n "exponents": {\n' + ",\n".join(
        f"  {json.dumps(k)}: {json.dumps(v, separators=(',', ':'))}" for k, v in e.items()) + "\n }\n}\n"
    assert json.loads(text)["exponents"] == e
    part = a.out + ".part"
    with open(part, "w") as f:
        f.write(text)
    os.replace(part, a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
