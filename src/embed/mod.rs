//! Embeddings: a model manifest, an ONNX Runtime session, pre-processing and pooling.
//!
//! Pre-processing: the image is resized (Catmull-Rom) to `input_size` square, scaled to 0..1,
//! normalised per channel `(v - mean) / std` and laid out NCHW. The model output is pooled
//! ([`Pooling`]) to one vector and L2-normalised, so cosine similarity is a dot product.

pub mod fitted;
pub mod gallery;
pub mod identity;
pub mod manifest;
pub mod onnx;
mod pooling;
mod runtime;
pub(crate) mod tokens;

use std::path::Path;
use std::sync::OnceLock;

use image::RgbImage;
use ort::session::Session;
use ort::value::Tensor;
use sha2::{Digest, Sha256};

use crate::error::{Error, Result};
pub use fitted::{Fitted, Matrix};
pub use manifest::{ChannelOrder, Manifest, Pooling, Precision, Provider};
pub use pooling::*;
pub use runtime::*;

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
                .map_err(|e| format!("cannot load ONNX Runtime: {e}"))?;
            // ONNX Runtime's own log repeats, over several lines, the errors skyfix reports
            // in one: only fatal ones unless `ORT_LOG` (error, warning, info, verbose) asks.
            if std::env::var_os("ORT_LOG").is_none() {
                if let Ok(env) = ort::environment::get_environment() {
                    env.set_log_level(ort::logging::LogLevel::Fatal);
                }
            }
            Ok(())
        })
        .clone()
        .map_err(|why| Error::model(lib, why))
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
    /// The transform the manifest names (`skyfix adapt`), once given.
    fitted: Option<Fitted>,
}

/// One image's embedding: its global vector and, for models with a `patch_output`, its
/// patch descriptors.
#[derive(Debug, Clone)]
pub struct Embedded {
    pub global: Vec<f32>,
    pub patches: Option<Patches>,
}

pub use crate::store::embeddings::Patches;

/// A raw model output: its shape and values.
pub type Tensor3 = (Vec<i64>, Vec<f32>);

fn model_err(m: &Manifest, why: impl ToString) -> Error {
    Error::model(&m.model, why)
}

/// The model bytes with exactly the tensors of `wanted` as outputs (rewriting the graph's
/// outputs, and dropping the nodes that do not feed them, unless they are its outputs), and
/// the sizes of its input that the model fixes as constants (see `onnx::with_static_dims`:
/// the same outputs, bit for bit), so what only they feed is computed at load. One pass,
/// one copy of the bytes (`onnx::with_outputs_and_static_dims`).
fn with_tensors<'a>(
    bytes: &'a [u8],
    wanted: &[&str],
    m: &Manifest,
) -> Result<std::borrow::Cow<'a, [u8]>> {
    let (outputs, produced) =
        onnx::tensor_names(bytes).ok_or_else(|| model_err(m, "is not an ONNX model"))?;
    if let Some(w) = wanted
        .iter()
        .find(|w| !outputs.iter().any(|o| o == *w) && !produced.iter().any(|p| p == *w))
    {
        return Err(model_err(
            m,
            format!(
                "has no tensor named '{w}' (outputs: {})",
                outputs.join(", ")
            ),
        ));
    }
    let same =
        outputs.len() == wanted.len() && wanted.iter().all(|w| outputs.iter().any(|o| o == *w));
    onnx::with_outputs_and_static_dims(bytes, (!same).then_some(wanted))
        .ok_or_else(|| model_err(m, "is not an ONNX model"))
}

impl Embedder {
    /// Loads the manifest's model with `threads` intra-op threads (0 = all cores).
    pub fn new(manifest: Manifest, threads: usize) -> Result<Embedder> {
        init_runtime()?;
        let bytes = crate::input::read(&manifest.model, crate::input::ONNX)?;
        let threads = if threads == 0 {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        } else {
            threads
        };
        // The file's sha256 (its identity) on a thread of its own while the graph is
        // rewritten and ONNX Runtime builds the session (mostly on one thread): 81 ms of an
        // f32 model's load on this machine.
        let (file_sha256, session) = std::thread::scope(|s| {
            let sha = s.spawn(|| format!("{:x}", Sha256::digest(&bytes)));
            let session = with_tensors(&bytes, &manifest.tensors(), &manifest).and_then(|model| {
                let builder = model_session_builder(&manifest, threads).map_err(|e| {
                    let needs = match (manifest.precision, manifest.runs_on()) {
                        (Some(p), _) => Some(format!("its {} precision", p.name())),
                        (None, p @ Provider::Openvino) => {
                            Some(format!("its provider {}", p.name()))
                        }
                        (None, Provider::Cpu) => None,
                    };
                    let why = match needs {
                        Some(what) => format!(
                            "{what} needs ONNX Runtime's OpenVINO execution provider beside {} \
                             (run scripts/setup.sh): {e}",
                            manifest::ort_library().display()
                        ),
                        None => format!("ONNX Runtime refused its session options: {e}"),
                    };
                    model_err(&manifest, why)
                })?;
                builder
                    .commit_from_memory(&model)
                    .map_err(|e| model_err(&manifest, format!("ONNX Runtime refused it: {e}")))
            });
            (
                sha.join().expect("the sha256 thread does not panic"),
                session,
            )
        });
        let session = session?;
        if manifest.runs_on() == Provider::Openvino {
            warn_slow_int8(&manifest, &bytes);
        }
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
            fitted: None,
        })
    }

    /// Gives the transform the manifest names; refuses any other.
    pub fn set_fitted(&mut self, f: Fitted) -> Result<()> {
        match &self.manifest.transform {
            Some(sha) if *sha == f.sha256() => {
                self.fitted = Some(f);
                Ok(())
            }
            Some(sha) => Err(model_err(
                &self.manifest,
                format!(
                    "the stored transform has sha256 {}, the manifest names {}",
                    &f.sha256()[..12],
                    &sha[..12.min(sha.len())]
                ),
            )),
            None => Err(model_err(&self.manifest, "applies no fitted transform")),
        }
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

    /// Runs the model on `n` pre-processed images laid out back to back; the raw values of
    /// each tensor in `names`.
    pub fn forward(&mut self, pixels: Vec<f32>, n: usize, names: &[&str]) -> Result<Vec<Tensor3>> {
        let s = self.manifest.input_size as i64;
        let tensor = Tensor::from_array(([n as i64, 3, s, s], pixels))
            .map_err(|e| model_err(&self.manifest, e))?;
        let outputs = self
            .session
            .run(ort::inputs![self.input.as_str() => tensor])
            .map_err(|e| model_err(&self.manifest, format!("inference failed: {e}")))?;
        names
            .iter()
            .map(|name| {
                let (shape, data) = outputs
                    .get(name)
                    .ok_or_else(|| model_err(&self.manifest, format!("has no output '{name}'")))?
                    .try_extract_tensor::<f32>()
                    .map_err(|e| model_err(&self.manifest, format!("output is not f32: {e}")))?;
                Ok((shape.iter().copied().collect(), data.to_vec()))
            })
            .collect()
    }

    /// Runs the model on `n` pre-processed images: their global vectors and patches.
    pub fn run_full(&mut self, pixels: Vec<f32>, n: usize) -> Result<Vec<Embedded>> {
        self.run_masked(pixels, n, &[])
    }

    /// [`Self::run_full`] where `masks[i]` (when given) marks the pixels of image `i`, a
    /// square of `input_size`, that are real: the tokens of the others are left out of the
    /// pooling and their patch descriptors are zero.
    pub fn run_masked(
        &mut self,
        pixels: Vec<f32>,
        n: usize,
        masks: &[Option<Vec<bool>>],
    ) -> Result<Vec<Embedded>> {
        let m = self.manifest.clone();
        let names = m.tensors();
        let outs = self.forward(pixels, n, &names)?;
        let (gdims, gdata) = &outs[0];
        let side = m.input_size as usize;
        let token_masks = |dims: &[i64]| -> Vec<Option<Vec<bool>>> {
            let g = dims
                .get(1)
                .and_then(|t| tokens::grid_side((*t as usize).saturating_sub(1)));
            (0..n)
                .map(|i| match (g, masks.get(i).and_then(|x| x.as_ref())) {
                    (Some(g), Some(px)) => Some(tokens::token_mask(px, side, g)),
                    _ => None,
                })
                .collect()
        };
        let globals = pool(
            &m,
            gdims,
            gdata,
            n,
            self.fitted.as_ref(),
            &token_masks(gdims),
        )
        .map_err(|why| model_err(&m, why))?;
        let patches = match &m.patch_output {
            Some(_) => {
                let (pdims, pdata) = outs.last().expect("patch tensor fetched");
                let pm = token_masks(pdims);
                Some(
                    patches(&m, pdims, pdata, n, self.fitted.as_ref(), &pm)
                        .map_err(|why| model_err(&m, why))?,
                )
            }
            None => None,
        };
        Ok(globals
            .into_iter()
            .enumerate()
            .map(|(i, global)| Embedded {
                global,
                patches: patches.as_ref().map(|p| p[i].clone()),
            })
            .collect())
    }

    /// Runs the model on `n` pre-processed images laid out back to back.
    pub fn run(&mut self, pixels: Vec<f32>, n: usize) -> Result<Vec<Vec<f32>>> {
        Ok(self
            .run_full(pixels, n)?
            .into_iter()
            .map(|e| e.global)
            .collect())
    }

    /// The pixels of images (any size; each is resized to the model's input).
    fn pixels(&self, imgs: &[&RgbImage]) -> Vec<f32> {
        let per = 3 * (self.manifest.input_size as usize).pow(2);
        let mut pixels = vec![0f32; per * imgs.len()];
        use rayon::prelude::*;
        pixels
            .par_chunks_mut(per)
            .zip(imgs.par_iter())
            .for_each(|(out, img)| preprocess_into(&self.manifest, img, out));
        pixels
    }

    /// Embeds images (any size; each is resized to the model's input).
    pub fn embed_images(&mut self, imgs: &[&RgbImage]) -> Result<Vec<Vec<f32>>> {
        if imgs.is_empty() {
            return Ok(Vec::new());
        }
        let pixels = self.pixels(imgs);
        self.run(pixels, imgs.len())
    }

    /// Embeds images with their patch descriptors.
    pub fn embed_full(&mut self, imgs: &[&RgbImage]) -> Result<Vec<Embedded>> {
        self.embed_masked(imgs, &[])
    }

    /// [`Self::embed_full`] with the validity of each image's pixels (same size as the
    /// image, which must be square), see [`Self::run_masked`].
    pub fn embed_masked(
        &mut self,
        imgs: &[&RgbImage],
        valid: &[Option<&[bool]>],
    ) -> Result<Vec<Embedded>> {
        if imgs.is_empty() {
            return Ok(Vec::new());
        }
        let s = self.manifest.input_size;
        let masks: Vec<Option<Vec<bool>>> = imgs
            .iter()
            .enumerate()
            .map(|(i, img)| {
                valid.get(i).copied().flatten().map(|v| {
                    let m = image::GrayImage::from_fn(img.width(), img.height(), |x, y| {
                        image::Luma([if v[(y * img.width() + x) as usize] {
                            255
                        } else {
                            0
                        }])
                    });
                    let r =
                        image::imageops::resize(&m, s, s, image::imageops::FilterType::Triangle);
                    r.pixels().map(|p| p.0[0] >= 128).collect()
                })
            })
            .collect();
        let pixels = self.pixels(imgs);
        self.run_masked(pixels, imgs.len(), &masks)
    }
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
    let mut e = Embedder::new(m, 0)?;
    if e.manifest.transform.is_some() {
        gallery::load_transform(store, &mut e)?;
    }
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
