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
pub mod tokens;

use std::path::Path;
use std::sync::OnceLock;

use image::RgbImage;
use ort::session::Session;
use ort::value::Tensor;
use sha2::{Digest, Sha256};

use crate::error::{Error, Result};
pub use fitted::{Fitted, Matrix};
pub use manifest::{ChannelOrder, Manifest, Pooling, Precision, Provider};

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
    Error::Model {
        path: m.model.clone(),
        why: why.to_string(),
    }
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

/// The ONNX Runtime session options skyfix runs models with (`cargo bench --bench embed`
/// measures the alternatives): `threads` intra-op threads that sleep when idle instead of
/// spinning (spinning threads took CPU from the batch reader and from other processes on
/// two cores: 1.2x f32 and 1.5x int8 tiles/s without them, measured under load), and ONNX
/// Runtime's default graph optimisation, all levels (basic or none were slower, extended
/// the same).
pub fn session_builder(threads: usize) -> ort::Result<ort::session::builder::SessionBuilder> {
    Session::builder()?
        .with_intra_threads(threads)?
        .with_intra_op_spinning(false)
}

/// [`session_builder`] for a manifest. A manifest that runs on OpenVINO ([`Manifest::runs_on`])
/// sends its graph to ONNX Runtime's OpenVINO execution provider on the CPU with the same
/// number of threads (a provider that cannot be registered is an error, not a silent
/// fall-back to the CPU provider):
/// - `precision = "bf16"`: OpenVINO's bf16 inference precision. The provider's `precision`
///   must be `ACCURACY` for OpenVINO's own `INFERENCE_PRECISION_HINT` to be kept (its `FP32`
///   sets f32 over it, and the provider accepts nothing else on a CPU). On a CPU with AMX and
///   AVX-512 BF16, 78-83 tiles/s against 17-18 for the f32 graph on the CPU provider
///   (batches of 8, cosine to the f32 vectors at least 0.9998; README, "bf16 model").
/// - no precision: `FP32`, OpenVINO's f32 inference precision, under which it still runs
///   a QDQ graph's quantized products in int8 (the static int8 model: about 62 tiles/s on
///   the same CPU; README, "Static int8 model").
///
/// On a CPU without native bf16 ([`native_bf16`]), or under an `ONEDNN_MAX_CPU_ISA` that
/// keeps OpenVINO from it ([`bf16_capped`]), a bf16 manifest runs at `FP32` too, with
/// one warning on stderr: OpenVINO emulates bf16 there, 0.11 tiles/s against 9.3 for f32 on
/// an Ice Lake Xeon (AVX-512 VNNI, no AVX-512 BF16), and f32 gives the bf16 vectors within
/// their rounding (cosine at least 0.9998), so a bf16 gallery stays usable on such a CPU.
pub fn model_session_builder(
    m: &Manifest,
    threads: usize,
) -> ort::Result<ort::session::builder::SessionBuilder> {
    let b = session_builder(threads)?;
    if m.runs_on() == Provider::Cpu {
        return Ok(b);
    }
    use ort::execution_providers::{
        ArbitrarilyConfigurableExecutionProvider, OpenVINOExecutionProvider,
    };
    let ep = OpenVINOExecutionProvider::default()
        .with_device_type("CPU")
        .with_num_threads(threads);
    let cap = std::env::var("ONEDNN_MAX_CPU_ISA").ok();
    let native = native_bf16();
    let precision = inference_precision(m.precision, bf16_capped(native, cap.as_deref()));
    let ep = match precision {
        Some(Precision::Bf16) => ep.with_precision("ACCURACY").with_arbitrary_config(
            "load_config",
            r#"{"CPU":{"INFERENCE_PRECISION_HINT":"bf16"}}"#,
        ),
        None => ep.with_precision("FP32"),
    };
    let b = b.with_execution_providers([ep.build().error_on_failure()])?;
    if m.precision.is_some() && precision.is_none() {
        static WARNED: std::sync::Once = std::sync::Once::new();
        WARNED.call_once(|| {
            let why = match cap {
                Some(c) if native => format!(
                    "ONEDNN_MAX_CPU_ISA={c} keeps OpenVINO from this CPU's bf16 instructions"
                ),
                _ => "this CPU has no bf16 instructions (AVX-512 BF16 or AMX)".into(),
            };
            eprintln!(
                "warning: model {}: {why}: it runs at f32 (the same vectors within bf16 \
                 rounding, at f32 speed; OpenVINO's emulated bf16 is about 80x slower)",
                m.id
            )
        });
    }
    Ok(b)
}

/// The precision OpenVINO is asked for: the manifest's, except bf16 on a CPU without native
/// bf16, which runs at f32 (see [`model_session_builder`]).
fn inference_precision(wanted: Option<Precision>, native_bf16: bool) -> Option<Precision> {
    wanted.filter(|p| match p {
        Precision::Bf16 => native_bf16,
    })
}

/// Whether this CPU has bf16 products in hardware: AVX-512 BF16 (every CPU with AMX has it
/// too). OpenVINO uses them, or AMX, for a bf16 inference precision and emulates bf16 on
/// any other CPU.
pub fn native_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether OpenVINO may use the CPU's bf16 instructions (`native`, [`native_bf16`]) under
/// `ONEDNN_MAX_CPU_ISA` (oneDNN's cap, which OpenVINO's CPU plugin keeps to; see
/// [`Int8Isa::capped`]): not under a cap below `AVX512_CORE_BF16` (`SSE41` to
/// `AVX512_CORE_VNNI`), where oneDNN takes the CPU as one without them. Whether OpenVINO then
/// emulates bf16 (as on a CPU without it, about 80x slower) or turns to f32 by itself is not
/// measured (no CPU with bf16 here); skyfix runs such a manifest at f32 either way, which is
/// what OpenVINO's own fall-back would give.
pub fn bf16_capped(native: bool, cap: Option<&str>) -> bool {
    native && OnednnCap::parse(cap) == OnednnCap::None
}

/// How far an `ONEDNN_MAX_CPU_ISA` value caps what skyfix looks at: each level leaves what
/// the ones below it leave and more. One reading of the variable for [`Int8Isa::capped`]
/// and [`bf16_capped`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
enum OnednnCap {
    /// `SSE41`, `AVX`, `AVX2`: neither AVX-512 nor AVX-VNNI.
    Avx2,
    /// `AVX2_VNNI*`: AVX-VNNI, no AVX-512.
    Avx2Vnni,
    /// `AVX512_CORE`, `AVX512_CORE_VNNI`: AVX-512 (and AVX-VNNI), no bf16.
    Avx512,
    /// Anything else (`AVX512_CORE_BF16` and above, `AVX10*`, `ALL`, `DEFAULT`, unset).
    None,
}

impl OnednnCap {
    fn parse(cap: Option<&str>) -> OnednnCap {
        let cap = cap.unwrap_or("").trim().to_ascii_uppercase();
        match cap.as_str() {
            "SSE41" | "AVX" | "AVX2" => OnednnCap::Avx2,
            c if c.starts_with("AVX2_VNNI") => OnednnCap::Avx2Vnni,
            "AVX512_CORE" | "AVX512_CORE_VNNI" => OnednnCap::Avx512,
            _ => OnednnCap::None,
        }
    }
}

/// The instructions OpenVINO's int8 products are fast with, on this CPU: AVX-512 or
/// AVX-VNNI. With neither (AVX2 alone) OpenVINO runs a quantized (QDQ) graph slower than the
/// f32 graph. Measured with `ONEDNN_MAX_CPU_ISA` on an Ice Lake Xeon (`cargo bench --bench
/// embed`, the static int8 model against the f32 file on OpenVINO, median of 5 rounds): 2.43x
/// with AVX-512 VNNI, 1.54x with AVX-512 alone, **0.67x** with AVX2 alone.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Int8Isa {
    pub avx512: bool,
    pub avx_vnni: bool,
}

impl Int8Isa {
    /// This CPU's.
    pub fn cpu() -> Int8Isa {
        #[cfg(target_arch = "x86_64")]
        {
            Int8Isa {
                avx512: std::is_x86_feature_detected!("avx512bw"),
                avx_vnni: std::is_x86_feature_detected!("avxvnni"),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            Int8Isa {
                avx512: false,
                avx_vnni: false,
            }
        }
    }

    /// What OpenVINO may use of them under `ONEDNN_MAX_CPU_ISA` (oneDNN's cap on its
    /// instruction sets, which OpenVINO's CPU plugin keeps to): `AVX2` and below leave
    /// neither, `AVX2_VNNI*` AVX-VNNI alone; any other value (`AVX512*`, `AVX10*`, `ALL`,
    /// `DEFAULT`, unset) caps neither.
    pub fn capped(self, cap: Option<&str>) -> Int8Isa {
        let cap = OnednnCap::parse(cap);
        Int8Isa {
            avx512: self.avx512 && cap >= OnednnCap::Avx512,
            avx_vnni: self.avx_vnni && cap >= OnednnCap::Avx2Vnni,
        }
    }

    /// Whether int8 products are faster than f32 ones with these instructions.
    pub fn fast(self) -> bool {
        self.avx512 || self.avx_vnni
    }
}

/// One warning on stderr when a quantized (QDQ) graph is sent to OpenVINO on a CPU where its
/// int8 products are slower than f32 ([`Int8Isa`]): the model still runs (its vectors are its
/// own, and a gallery embedded with it stays usable), at less than the f32 model's speed.
fn warn_slow_int8(m: &Manifest, model: &[u8]) {
    let cpu = Int8Isa::cpu();
    let cap = std::env::var("ONEDNN_MAX_CPU_ISA").ok();
    if cpu.capped(cap.as_deref()).fast() || !onnx::has_op(model, "DequantizeLinear") {
        return;
    }
    let why = match cap {
        Some(c) if cpu.fast() => {
            format!("ONEDNN_MAX_CPU_ISA={c} keeps OpenVINO from AVX-512 and AVX-VNNI")
        }
        _ => "this CPU has neither AVX-512 nor AVX-VNNI".into(),
    };
    static WARNED: std::sync::Once = std::sync::Once::new();
    WARNED.call_once(|| {
        eprintln!(
            "warning: model {}: {why}: OpenVINO runs its int8 products slower than f32 there \
             (with AVX2 alone it ran at 0.67x the f32 file on OpenVINO, \
             `--model dinov2-vits14-openvino`)",
            m.id
        )
    });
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

/// The patch tokens `1..T` of image `i` of a `[B, T, D]` output, layer-normalised per
/// token when the manifest asks for it.
fn image_tokens(m: &Manifest, data: &[f32], i: usize, t: usize, d: usize) -> Vec<f32> {
    let mut tok = data[(i * t + 1) * d..(i + 1) * t * d].to_vec();
    if m.token_norm {
        tokens::layer_norm(&mut tok, d);
    }
    tok
}

/// Pools a raw output to `n` L2-normalised vectors of the manifest's `dim` (see
/// [`Pooling`]), projected by the fitted transform when it has a global projection.
pub fn pool(
    m: &Manifest,
    dims: &[i64],
    data: &[f32],
    n: usize,
    fitted: Option<&Fitted>,
    masks: &[Option<Vec<bool>>],
) -> std::result::Result<Vec<Vec<f32>>, String> {
    let mismatch = || {
        format!(
            "output shape {dims:?} does not fit pooling {:?} with dim {}",
            m.pooling, m.dim
        )
    };
    let mut out = Vec::with_capacity(n);
    match (m.pooling, dims) {
        (Pooling::None, [b, dd]) if *b as usize == n && *dd as usize == m.dim => {
            out.extend(data.chunks_exact(m.dim).take(n).map(|v| v.to_vec()));
        }
        (Pooling::Cls | Pooling::Mean | Pooling::Gem | Pooling::Vlad, [b, t, dd])
            if *b as usize == n && *t >= 2 =>
        {
            let (t, d) = (*t as usize, *dd as usize);
            let g = tokens::grid_side(t - 1);
            let mask = match (m.circle, g) {
                (true, Some(g)) => Some(tokens::circle_mask(g)),
                (true, None) => {
                    return Err(format!("{} patch tokens are not a square grid", t - 1))
                }
                _ => None,
            };
            for i in 0..n {
                if m.pooling == Pooling::Cls {
                    out.push(data[i * t * d..(i * t + 1) * d].to_vec());
                    continue;
                }
                let tok = image_tokens(m, data, i, t, d);
                let mask = tokens::and_masks(mask.clone(), masks.get(i).cloned().flatten());
                out.push(pool_tokens(m, &tok, d, mask.as_deref(), fitted)?);
            }
        }
        _ => return Err(mismatch()),
    }
    out.into_iter()
        .map(|v| finish_vector(m, v, fitted))
        .collect()
}

/// Pools one image's patch tokens (`n x d`, normalised as the manifest asks) with the
/// manifest's pooling over the kept tokens (not projected yet).
pub fn pool_tokens(
    m: &Manifest,
    tok: &[f32],
    d: usize,
    mask: Option<&[bool]>,
    fitted: Option<&Fitted>,
) -> std::result::Result<Vec<f32>, String> {
    Ok(match m.pooling {
        Pooling::Mean => tokens::mean(tok, d, mask),
        Pooling::Gem => tokens::gem(tok, d, mask),
        Pooling::Vlad => {
            let c = fitted
                .and_then(|f| f.get(tokens::VLAD_CENTRES))
                .filter(|c| c.cols == d)
                .ok_or("pooling vlad needs a fitted vocabulary of the tokens' dim")?;
            tokens::vlad(tok, d, c, mask)
        }
        p => return Err(format!("pooling {p:?} does not pool patch tokens")),
    })
}

/// The final vector of a pooled one: projected by the fitted transform when it has a
/// global projection, L2-normalised, of the manifest's dim.
pub fn finish_vector(
    m: &Manifest,
    mut v: Vec<f32>,
    fitted: Option<&Fitted>,
) -> std::result::Result<Vec<f32>, String> {
    if let Some(p) = fitted.and_then(|f| f.get(tokens::GLOBAL_PROJ)) {
        if p.cols != v.len() {
            return Err(format!(
                "the fitted projection takes {} values, not {}",
                p.cols,
                v.len()
            ));
        }
        v = tokens::project(&v, fitted.and_then(|f| f.get(tokens::GLOBAL_MEAN)), p);
    }
    if v.len() != m.dim {
        return Err(format!(
            "the model gives {} values, its manifest says dim {}",
            v.len(),
            m.dim
        ));
    }
    if !normalise(&mut v) {
        return Err("model produced a zero or non-finite vector".into());
    }
    Ok(v)
}

/// The patch descriptors of `n` images from a `[B, T, D]` output (see
/// [`tokens::patch_descriptors`]); the fitted transform must hold the patch projection.
pub fn patches(
    m: &Manifest,
    dims: &[i64],
    data: &[f32],
    n: usize,
    fitted: Option<&Fitted>,
    masks: &[Option<Vec<bool>>],
) -> std::result::Result<Vec<Patches>, String> {
    let [b, t, d] = dims else {
        return Err(format!("patch output shape {dims:?} is not [B, T, D]"));
    };
    let (t, d) = (*t as usize, *d as usize);
    let grid = tokens::grid_side(t.saturating_sub(1))
        .filter(|_| *b as usize == n)
        .ok_or_else(|| format!("patch output shape {dims:?} has no square patch grid"))?;
    let mean = fitted
        .and_then(|f| f.get(tokens::PATCH_MEAN))
        .filter(|mu| mu.cols == d && (mu.rows == 1 || mu.rows == t - 1))
        .ok_or("patch descriptors need fitted mean tokens of the tokens' dim")?;
    let proj = fitted.and_then(|f| f.get(tokens::PATCH_PROJ));
    if proj.is_some_and(|p| p.cols != d) {
        return Err("the fitted patch projection does not fit the tokens' dim".into());
    }
    let pd = proj.map_or(d, |p| p.rows);
    Ok((0..n)
        .map(|i| {
            let mut data =
                tokens::patch_descriptors(&image_tokens(m, data, i, t, d), d, mean, proj);
            // Patches outside the photo get no descriptor (zeros match nothing).
            if let Some(Some(valid)) = masks.get(i) {
                for (desc, ok) in data.chunks_exact_mut(pd).zip(valid) {
                    if !ok {
                        desc.fill(0);
                    }
                }
            }
            Patches {
                grid,
                dim: pd,
                data,
            }
        })
        .collect())
}

/// L2-normalises in place; false if the vector is zero or not finite.
pub fn normalise(v: &mut [f32]) -> bool {
    tokens::normalise(v)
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bf16_runs_at_bf16_only_where_the_cpu_has_it() {
        let bf16 = Some(Precision::Bf16);
        assert_eq!(inference_precision(bf16, true), bf16);
        assert_eq!(inference_precision(bf16, false), None);
        assert_eq!(inference_precision(None, true), None);
        assert_eq!(inference_precision(None, false), None);
    }

    #[test]
    fn bf16_is_used_only_where_onednns_cap_leaves_it() {
        for cap in [
            None,
            Some("ALL"),
            Some("default"),
            Some("AVX512_CORE_BF16"),
            Some("avx512_core_amx"),
            Some("AVX10_1_512"),
        ] {
            assert!(bf16_capped(true, cap), "{cap:?}");
            assert!(!bf16_capped(false, cap), "{cap:?}: a cap adds nothing");
        }
        for cap in [
            "SSE41",
            "AVX2",
            " avx2_vnni ",
            "AVX2_VNNI_2",
            "AVX512_CORE",
            "AVX512_CORE_VNNI",
        ] {
            assert!(!bf16_capped(true, Some(cap)), "{cap}");
        }
    }

    #[test]
    fn int8_is_fast_with_avx512_or_avx_vnni_under_onednns_cap() {
        let isa = |avx512, avx_vnni| Int8Isa { avx512, avx_vnni };
        let (both, none) = (isa(true, true), isa(false, false));
        assert!(both.fast() && isa(true, false).fast() && isa(false, true).fast());
        assert!(!none.fast());
        for cap in [
            None,
            Some("ALL"),
            Some("default"),
            Some("AVX512_CORE_AMX"),
            Some("x"),
        ] {
            assert_eq!(both.capped(cap), both, "{cap:?}");
        }
        for cap in ["AVX2", "avx2", " AVX ", "SSE41"] {
            assert_eq!(both.capped(Some(cap)), none, "{cap}");
        }
        assert_eq!(both.capped(Some("AVX2_VNNI")), isa(false, true));
        assert_eq!(both.capped(Some("AVX2_VNNI_2")), isa(false, true));
        assert_eq!(both.capped(Some("AVX512_CORE")), both);
        assert_eq!(both.capped(Some("AVX10_1_512")), both);
        // A cap adds nothing the CPU lacks.
        assert_eq!(none.capped(Some("ALL")), none);
        assert_eq!(
            isa(false, true).capped(Some("AVX512_CORE")),
            isa(false, true)
        );
    }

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
            token_norm: false,
            circle: false,
            patch_output: None,
            transform: None,
            precision: None,
            provider: None,
        }
    }

    #[test]
    fn pooling_by_hand() {
        // One image, 3 tokens of dim 2: cls = (3,4) -> (0.6, 0.8); mean of (1,0),(1,2) = (1,1).
        let data = [3.0, 4.0, 1.0, 0.0, 1.0, 2.0];
        let cls = pool(&manifest(Pooling::Cls, 2), &[1, 3, 2], &data, 1, None, &[]).unwrap();
        assert!((cls[0][0] - 0.6).abs() < 1e-6 && (cls[0][1] - 0.8).abs() < 1e-6);
        let mean = pool(&manifest(Pooling::Mean, 2), &[1, 3, 2], &data, 1, None, &[]).unwrap();
        let r = std::f32::consts::FRAC_1_SQRT_2;
        assert!((mean[0][0] - r).abs() < 1e-6 && (mean[0][1] - r).abs() < 1e-6);
        // GeM p=3 of (1,1) and (0->1e-6, 2): ((1+1)/2)^(1/3)=1, ((1e-18+8)/2)^(1/3)=1.5874
        let gem = pool(&manifest(Pooling::Gem, 2), &[1, 3, 2], &data, 1, None, &[]).unwrap();
        let (a, b) = (1.0f32, 4f32.cbrt());
        let n = (a * a + b * b).sqrt();
        assert!((gem[0][0] - a / n).abs() < 1e-5 && (gem[0][1] - b / n).abs() < 1e-5);
        assert!(pool(&manifest(Pooling::Cls, 3), &[1, 3, 2], &data, 1, None, &[]).is_err());
        assert!(pool(
            &manifest(Pooling::None, 2),
            &[1, 2],
            &[0.0, 0.0],
            1,
            None,
            &[]
        )
        .is_err());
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
