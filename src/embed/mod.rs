//! Embeddings: a model manifest, an ONNX Runtime session, pre-processing and pooling.
//!
//! Pre-processing: the image is resized (Catmull-Rom) to `input_size` square, scaled to 0..1,
//! normalised per channel `(v - mean) / std` and laid out NCHW. The model output is pooled
//! ([`Pooling`]) to one vector and L2-normalised, so cosine similarity is a dot product.

pub mod gallery;
pub mod identity;
pub mod manifest;
pub mod onnx;

use std::path::Path;
use std::sync::OnceLock;

use image::RgbImage;
use ort::session::Session;
use ort::value::Tensor;
use sha2::{Digest, Sha256};

use crate::error::{Error, Result};
pub use manifest::{ChannelOrder, Manifest, Pooling};

static ORT_INIT: OnceLock<std::result::Result<(), String>> = OnceLock::new();

/// Loads the ONNX Runtime shared library once per process.
pub fn init_runtime() -> Result<()> {
    let lib = manifest::ort_library();
    ORT_INIT
        .get_or_init(|| {
            if !lib.is_file() {
                return Err(
                    "ONNX Runtime library not found (run scripts/setup.sh, or set ORT_DYLIB_PATH)"
                        .to_string(),
                );
            }
            ort::init_from(lib.display().to_string())
                .with_name("skyfix")
                .commit()
                .map(|_| ())
                .map_err(|e| format!("cannot load ONNX Runtime: {e}"))
        })
        .clone()
        .map_err(|why| Error::Model { path: lib, why })
}

/// sha256 of a file, hex.
pub fn file_sha256(path: &Path) -> std::io::Result<String> {
    let mut f = std::fs::File::open(path)?;
    let mut h = Sha256::new();
    std::io::copy(&mut f, &mut h)?;
    Ok(format!("{:x}", h.finalize()))
}

/// A loaded model, ready to embed images.
pub struct Embedder {
    session: Session,
    pub manifest: Manifest,
    input: String,
    /// sha256 of the ONNX file as on disk.
    pub file_sha256: String,
}

fn model_err(m: &Manifest, why: impl ToString) -> Error {
    Error::Model {
        path: m.model.clone(),
        why: why.to_string(),
    }
}

impl Embedder {
    /// Loads the manifest's model with `threads` intra-op threads (0 = all cores).
    pub fn new(manifest: Manifest, threads: usize) -> Result<Embedder> {
        init_runtime()?;
        let bytes = crate::input::read(&manifest.model, crate::input::ONNX)?;
        let file_sha256 = format!("{:x}", Sha256::digest(&bytes));
        let (outputs, produced) = onnx::tensor_names(&bytes)
            .ok_or_else(|| model_err(&manifest, "is not an ONNX model"))?;
        let bytes = if outputs.contains(&manifest.output) {
            bytes
        } else if produced.contains(&manifest.output) {
            onnx::with_output(&bytes, &manifest.output)
                .ok_or_else(|| model_err(&manifest, "is not an ONNX model"))?
        } else {
            return Err(model_err(
                &manifest,
                format!(
                    "has no tensor named '{}' (outputs: {})",
                    manifest.output,
                    outputs.join(", ")
                ),
            ));
        };
        let threads = if threads == 0 {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        } else {
            threads
        };
        let session = Session::builder()
            .and_then(|b| b.with_intra_threads(threads))
            .and_then(|b| b.commit_from_memory(&bytes))
            .map_err(|e| model_err(&manifest, format!("ONNX Runtime refused it: {e}")))?;
        let input = match &manifest.input {
            Some(i) => {
                if !session.inputs.iter().any(|x| &x.name == i) {
                    return Err(model_err(&manifest, format!("has no input named '{i}'")));
                }
                i.clone()
            }
            None => session
                .inputs
                .first()
                .map(|i| i.name.clone())
                .ok_or_else(|| model_err(&manifest, "has no inputs"))?,
        };
        Ok(Embedder {
            session,
            manifest,
            input,
            file_sha256,
        })
    }

    /// Name of the input the model is fed.
    pub fn input_name(&self) -> &str {
        &self.input
    }

    /// Name of the model's first input (what a manifest without `input` feeds).
    pub fn first_input(&self) -> &str {
        self.session.inputs.first().map_or("", |i| i.name.as_str())
    }

    /// Writes one image's normalised NCHW pixels into `out` (`3 * size * size` floats).
    pub fn preprocess_into(&self, img: &RgbImage, out: &mut [f32]) {
        preprocess_into(&self.manifest, img, out)
    }

    /// Runs the model on `n` pre-processed images laid out back to back.
    pub fn run(&mut self, pixels: Vec<f32>, n: usize) -> Result<Vec<Vec<f32>>> {
        let s = self.manifest.input_size as i64;
        let tensor = Tensor::from_array(([n as i64, 3, s, s], pixels))
            .map_err(|e| model_err(&self.manifest, e))?;
        let outputs = self
            .session
            .run(ort::inputs![self.input.as_str() => tensor])
            .map_err(|e| model_err(&self.manifest, format!("inference failed: {e}")))?;
        let out = &outputs[self.manifest.output.as_str()];
        let (shape, data) = out
            .try_extract_tensor::<f32>()
            .map_err(|e| model_err(&self.manifest, format!("output is not f32: {e}")))?;
        let dims: Vec<i64> = shape.iter().copied().collect();
        pool(&self.manifest, &dims, data, n).map_err(|why| model_err(&self.manifest, why))
    }

    /// Embeds images (any size; each is resized to the model's input).
    pub fn embed_images(&mut self, imgs: &[&RgbImage]) -> Result<Vec<Vec<f32>>> {
        if imgs.is_empty() {
            return Ok(Vec::new());
        }
        let per = 3 * (self.manifest.input_size as usize).pow(2);
        let mut pixels = vec![0f32; per * imgs.len()];
        use rayon::prelude::*;
        pixels
            .par_chunks_mut(per)
            .zip(imgs.par_iter())
            .for_each(|(out, img)| preprocess_into(&self.manifest, img, out));
        self.run(pixels, imgs.len())
    }
}

/// Resize + normalise + NCHW, see the module docs.
pub fn preprocess_into(m: &Manifest, img: &RgbImage, out: &mut [f32]) {
    let s = m.input_size;
    let resized;
    let img = if img.width() == s && img.height() == s {
        img
    } else {
        resized = image::imageops::resize(img, s, s, image::imageops::FilterType::CatmullRom);
        &resized
    };
    let plane = (s * s) as usize;
    let order = match m.channel_order {
        ChannelOrder::Rgb => [0, 1, 2],
        ChannelOrder::Bgr => [2, 1, 0],
    };
    let scale: [f32; 3] = std::array::from_fn(|c| 1.0 / (255.0 * m.std[c]));
    let shift: [f32; 3] = std::array::from_fn(|c| m.mean[c] / m.std[c]);
    for (i, px) in img.pixels().enumerate() {
        for (c, &src) in order.iter().enumerate() {
            out[c * plane + i] = px.0[src] as f32 * scale[c] - shift[c];
        }
    }
}

/// Pools a raw output to `n` L2-normalised vectors of the manifest's `dim`.
pub fn pool(
    m: &Manifest,
    dims: &[i64],
    data: &[f32],
    n: usize,
) -> std::result::Result<Vec<Vec<f32>>, String> {
    let d = m.dim;
    let mut out = Vec::with_capacity(n);
    match (m.pooling, dims) {
        (Pooling::None, [b, dd]) if *b as usize == n && *dd as usize == d => {
            for i in 0..n {
                out.push(data[i * d..(i + 1) * d].to_vec());
            }
        }
        (Pooling::Cls | Pooling::Mean | Pooling::Gem, [b, t, dd])
            if *b as usize == n && *dd as usize == d && *t >= 2 =>
        {
            let t = *t as usize;
            for i in 0..n {
                let seq = &data[i * t * d..(i + 1) * t * d];
                let v: Vec<f32> = match m.pooling {
                    Pooling::Cls => seq[..d].to_vec(),
                    Pooling::Mean => (0..d)
                        .map(|k| (1..t).map(|j| seq[j * d + k]).sum::<f32>() / (t - 1) as f32)
                        .collect(),
                    _ => (0..d)
                        .map(|k| {
                            let s: f32 = (1..t).map(|j| seq[j * d + k].max(1e-6).powi(3)).sum();
                            (s / (t - 1) as f32).cbrt()
                        })
                        .collect(),
                };
                out.push(v);
            }
        }
        _ => {
            return Err(format!(
                "output shape {dims:?} does not fit pooling {:?} with dim {d}",
                m.pooling
            ))
        }
    }
    for v in &mut out {
        if !normalise(v) {
            return Err("model produced a zero or non-finite vector".into());
        }
    }
    Ok(out)
}

/// L2-normalises in place; false if the vector is zero or not finite.
pub fn normalise(v: &mut [f32]) -> bool {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if !n.is_finite() || n == 0.0 {
        return false;
    }
    v.iter_mut().for_each(|x| *x /= n);
    true
}

/// The embedder for queries against a gallery: the model the gallery was embedded with
/// (`model_id` picks one when it holds several), loaded from its recorded manifest or from
/// `manifest` when given. A model that differs from the gallery's in anything that changes
/// vectors (see [`identity`]) is refused, naming the field.
pub fn query_embedder(
    store: &crate::store::Store,
    model_id: Option<&str>,
    manifest: Option<&Path>,
) -> Result<(crate::store::ModelRow, Embedder)> {
    let given = match manifest {
        Some(p) => Some(Manifest::from_arg(Some(p))?),
        None => None,
    };
    let row = store.query_model(model_id.or(given.as_ref().map(|m| m.id.as_str())))?;
    let m = match given {
        Some(m) => m,
        None => Manifest::parse(&row.manifest, Path::new("/"), &store.path)?,
    };
    if m.dim != row.dim {
        return Err(model_err(
            &m,
            format!(
                "has dim {}, the gallery's model {} has dim {}",
                m.dim, row.id, row.dim
            ),
        ));
    }
    let e = Embedder::new(m, 0)?;
    let why = match identity::difference(store, &row, &e)? {
        None => return Ok((row, e)),
        Some([f, have, want]) if f == "file sha256" => {
            format!("is not the file the gallery was embedded with (sha256 {want} vs {have})")
        }
        Some([f, have, want]) => format!(
            "has {f} {want}, the gallery's model {} was embedded with {f} {have}: queries need the gallery's exact model",
            row.id
        ),
    };
    Err(model_err(&e.manifest, why))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn manifest(pooling: Pooling, dim: usize) -> Manifest {
        Manifest {
            id: "t".into(),
            model: "m.onnx".into(),
            input: None,
            input_size: 2,
            channel_order: ChannelOrder::Rgb,
            mean: [0.5, 0.5, 0.5],
            std: [0.25, 0.5, 1.0],
            output: "o".into(),
            pooling,
            dim,
        }
    }

    #[test]
    fn pooling_by_hand() {
        // One image, 3 tokens of dim 2: cls = (3,4) -> (0.6, 0.8); mean of (1,0),(1,2) = (1,1).
        let data = [3.0, 4.0, 1.0, 0.0, 1.0, 2.0];
        let cls = pool(&manifest(Pooling::Cls, 2), &[1, 3, 2], &data, 1).unwrap();
        assert!((cls[0][0] - 0.6).abs() < 1e-6 && (cls[0][1] - 0.8).abs() < 1e-6);
        let mean = pool(&manifest(Pooling::Mean, 2), &[1, 3, 2], &data, 1).unwrap();
        let r = std::f32::consts::FRAC_1_SQRT_2;
        assert!((mean[0][0] - r).abs() < 1e-6 && (mean[0][1] - r).abs() < 1e-6);
        // GeM p=3 of (1,1) and (0->1e-6, 2): ((1+1)/2)^(1/3)=1, ((1e-18+8)/2)^(1/3)=1.5874
        let gem = pool(&manifest(Pooling::Gem, 2), &[1, 3, 2], &data, 1).unwrap();
        let (a, b) = (1.0f32, 4f32.cbrt());
        let n = (a * a + b * b).sqrt();
        assert!((gem[0][0] - a / n).abs() < 1e-5 && (gem[0][1] - b / n).abs() < 1e-5);
        assert!(pool(&manifest(Pooling::Cls, 3), &[1, 3, 2], &data, 1).is_err());
        assert!(pool(&manifest(Pooling::None, 2), &[1, 2], &[0.0, 0.0], 1).is_err());
    }

    #[test]
    fn preprocess_normalises_per_channel() {
        let m = manifest(Pooling::Cls, 2);
        let img = RgbImage::from_pixel(2, 2, image::Rgb([255, 0, 128]));
        let mut out = vec![0f32; 12];
        preprocess_into(&m, &img, &mut out);
        // (1 - 0.5)/0.25 = 2 ; (0 - 0.5)/0.5 = -1 ; (128/255 - 0.5)/1
        assert!(out[..4].iter().all(|v| (v - 2.0).abs() < 1e-6));
        assert!(out[4..8].iter().all(|v| (v + 1.0).abs() < 1e-6));
        assert!(out[8..]
            .iter()
            .all(|v| (v - (128.0 / 255.0 - 0.5)).abs() < 1e-6));
    }
}
