//! Model manifests: a small TOML file that makes any ONNX image embedder usable.
//!
//! ```toml
//! id = "denseuav-vits-512"        # stored with every embedding
//! model = "denseuav.onnx"         # relative to the manifest's folder, or absolute
//! input = "image"                 # optional: the first input by default
//! input_size = 224                # square input side
//! channel_order = "rgb"           # or "bgr"
//! mean = [0.485, 0.456, 0.406]    # per channel, on 0..1 values
//! std = [0.229, 0.224, 0.225]
//! output = "features"             # a graph output or any intermediate tensor
//! pooling = "cls"                 # cls | mean | gem | vlad | none (output already [B, D])
//! dim = 512
//! # optional:
//! token_norm = true               # parameter-free layer norm of each token (intermediate blocks)
//! circle = true                   # pool only the patches inside the inscribed circle
//! patch_output = "..."            # tokens kept as patch descriptors for verification
//! transform = "<sha256>"          # a transform fitted by `skyfix adapt`, stored in the gallery
//! precision = "bf16"              # run the f32 graph in bfloat16 (OpenVINO, AMX / AVX-512 BF16)
//! provider = "openvino"           # run the graph on ONNX Runtime's OpenVINO provider (cpu by default)
//! ```

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Text of the shipped default manifest (`models/dinov2-vits14.toml`).
pub const DEFAULT_MANIFEST: &str = include_str!("../../models/dinov2-vits14.toml");

/// How a token sequence `[B, T, D]` becomes one vector `[B, D]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Pooling {
    /// Token 0 (the class token).
    Cls,
    /// Mean of the patch tokens (1..T).
    Mean,
    /// Generalised mean, p = 3, of the patch tokens clamped at 1e-6:
    /// `(1/n * sum max(x,1e-6)^3)^(1/3)`.
    Gem,
    /// VLAD over the patch tokens with a vocabulary fitted on the gallery (`skyfix adapt`):
    /// hard assignment of each L2-normalised token to its nearest centre (cosine), residuals
    /// summed per centre, each centre's sum L2-normalised, signed square root, L2.
    Vlad,
    /// The output is already `[B, D]`.
    None,
}

/// The arithmetic a model's f32 graph runs in, when not as the file says.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// bfloat16 products with f32 accumulation: the graph runs on ONNX Runtime's OpenVINO
    /// execution provider (shipped beside the library by `scripts/setup.sh`) with OpenVINO's
    /// bf16 inference precision, which uses AMX or AVX-512 BF16 where the CPU has them; on a
    /// CPU without them (where OpenVINO would emulate bf16, far slower than f32) skyfix runs
    /// the graph at f32 and says so once on stderr.
    Bf16,
}

impl Precision {
    /// The name a manifest gives it.
    pub fn name(self) -> &'static str {
        match self {
            Precision::Bf16 => "bf16",
        }
    }
}

/// The ONNX Runtime execution provider a model's graph runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Provider {
    /// ONNX Runtime's own CPU provider, the default.
    Cpu,
    /// ONNX Runtime's OpenVINO execution provider on the CPU (shipped beside the library by
    /// `scripts/setup.sh`), at f32 unless `precision` says otherwise. OpenVINO runs the
    /// quantized (QDQ) products of a statically quantized graph in int8, on AMX or AVX-512
    /// VNNI where the CPU has them, and the rest in f32.
    Openvino,
}

impl Provider {
    /// The name a manifest gives it.
    pub fn name(self) -> &'static str {
        match self {
            Provider::Cpu => "cpu",
            Provider::Openvino => "openvino",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ChannelOrder {
    Rgb,
    Bgr,
}

/// A parsed manifest with its model path resolved.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub id: String,
    pub model: PathBuf,
    #[serde(default)]
    pub input: Option<String>,
    pub input_size: u32,
    #[serde(default = "rgb")]
    pub channel_order: ChannelOrder,
    pub mean: [f32; 3],
    pub std: [f32; 3],
    pub output: String,
    pub pooling: Pooling,
    pub dim: usize,
    /// Layer-normalise each token (without learnt scale or shift) before pooling: the
    /// residual stream of intermediate blocks has no normalisation of its own.
    #[serde(default, skip_serializing_if = "is_false")]
    pub token_norm: bool,
    /// Pool only the patches inside the inscribed circle of the input, the part of a tile
    /// that stays the same ground under any rotation about its centre.
    #[serde(default, skip_serializing_if = "is_false")]
    pub circle: bool,
    /// A tensor `[B, T, D]` whose patch tokens become the tile's patch descriptors.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub patch_output: Option<String>,
    /// sha256 of the fitted transform this model applies (stored in the gallery).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub transform: Option<String>,
    /// Run the graph at a lower precision than its own (see [`Precision`]); its vectors are
    /// a model of their own (its own `id`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub precision: Option<Precision>,
    /// The execution provider (see [`Provider`]); unset, the CPU provider, or OpenVINO when
    /// `precision` is set (bf16 runs only there). Part of the model's identity, like the
    /// precision: the same file gives other vectors on another provider.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub provider: Option<Provider>,
}

fn is_false(b: &bool) -> bool {
    !*b
}

fn rgb() -> ChannelOrder {
    ChannelOrder::Rgb
}

impl Manifest {
    /// Parses manifest text; a relative `model` is taken relative to `base`, and made
    /// absolute against the working directory when `base` is relative too (a gallery stores
    /// the manifest, so a path relative to where one command ran would name another file, or
    /// none, where the next one runs: `SKYFIX_MODELS=models-dir` or `--model ./m.toml`).
    pub fn parse(text: &str, base: &Path, origin: &Path) -> Result<Manifest> {
        let mut m: Manifest = toml::from_str(text).map_err(|e| {
            Error::model(origin, format!("bad manifest: {}", e.message()))
                .with_kind(crate::error::ErrorKind::InvalidValue)
        })?;
        if m.model.is_relative() {
            let joined = base.join(&m.model);
            m.model = std::path::absolute(&joined).unwrap_or(joined);
        }
        let bad = |why: String| {
            Error::model(origin, why).with_kind(crate::error::ErrorKind::InvalidValue)
        };
        if m.id.trim().is_empty() {
            return Err(bad("empty model id".into()));
        }
        if !(16..=2048).contains(&m.input_size) {
            return Err(bad(format!(
                "input_size {} outside 16..=2048",
                m.input_size
            )));
        }
        if m.dim == 0 || m.dim > 65536 {
            return Err(bad(format!("dim {} outside 1..=65536", m.dim)));
        }
        if m.std.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(bad("std values must be finite numbers > 0".into()));
        }
        if m.mean.iter().any(|v| !v.is_finite()) {
            return Err(bad("mean values must be finite numbers".into()));
        }
        if let (Some(p), Some(Provider::Cpu)) = (m.precision, m.provider) {
            return Err(bad(format!(
                "precision {} runs only on provider openvino, not cpu",
                p.name()
            )));
        }
        Ok(m)
    }

    /// The execution provider the graph runs on: `provider`, else OpenVINO for a
    /// `precision`, else the CPU provider.
    pub fn runs_on(&self) -> Provider {
        match (self.provider, self.precision) {
            (Some(p), _) => p,
            (None, Some(_)) => Provider::Openvino,
            (None, None) => Provider::Cpu,
        }
    }

    /// Reads a manifest file.
    pub fn load(path: &Path) -> Result<Manifest> {
        let text = crate::input::read_text(path, crate::input::MANIFEST)?;
        let base = path.parent().unwrap_or(Path::new("."));
        Manifest::parse(&text, base, path)
    }

    /// The shipped default manifest, its model looked up in the model folders.
    pub fn default_model() -> Result<Manifest> {
        let dir = model_dir();
        Manifest::parse(DEFAULT_MANIFEST, &dir, &dir.join("dinov2-vits14.toml"))
    }

    /// `--model` value: `default`, the name of a shipped manifest (its file stem in
    /// [`model_dir`], e.g. `dinov2-vits14-int8`), or a manifest path. A bare name (no path
    /// separator, no `.toml`) that is neither shipped nor an existing file is an error that
    /// lists the shipped names.
    pub fn from_arg(arg: Option<&Path>) -> Result<Manifest> {
        let Some(p) = arg else {
            return Manifest::default_model();
        };
        if p.as_os_str() == "default" {
            return Manifest::default_model();
        }
        let Some(name) = bare_name(p) else {
            return Manifest::load(p);
        };
        Manifest::shipped_in(&model_dir(), name).or_else(|e| {
            if p.is_file() {
                Manifest::load(p)
            } else {
                Err(e)
            }
        })
    }

    /// The shipped manifest `<dir>/<name>.toml`; when there is none, an invalid `--model`
    /// value (exit code 2) naming the shipped ones.
    pub fn shipped_in(dir: &Path, name: &str) -> Result<Manifest> {
        let path = dir.join(format!("{name}.toml"));
        if path.is_file() {
            return Manifest::load(&path);
        }
        let names = shipped_names(dir);
        Err(Error::invalid(
            "--model",
            name,
            format!(
                "no such shipped model (shipped in {}: {}; or give a manifest path)",
                dir.display(),
                if names.is_empty() {
                    "none".to_string()
                } else {
                    names.join(", ")
                }
            ),
        ))
    }

    /// Fails unless the model file exists (checked before long work starts).
    pub fn check_file(&self) -> Result<()> {
        if self.model.is_file() {
            Ok(())
        } else {
            Err(Error::model(
                &self.model,
                "no such model file (run scripts/setup.sh for the default model)",
            )
            .with_kind(crate::error::ErrorKind::NotFound))
        }
    }

    /// The tensors a forward pass fetches: the output, then the patch output (if another).
    pub fn tensors(&self) -> Vec<&str> {
        let mut v = vec![self.output.as_str()];
        if let Some(p) = &self.patch_output {
            if *p != self.output {
                v.push(p.as_str());
            }
        }
        v
    }

    /// Manifest text with the model path made absolute, as stored in a gallery.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("manifest serialises")
    }
}

/// `p` as the name of a shipped manifest: one path component, not ending in `.toml`.
fn bare_name(p: &Path) -> Option<&str> {
    let s = p.to_str()?;
    let plain = !s.is_empty()
        && !s.contains(std::path::MAIN_SEPARATOR)
        && !s.contains('/')
        && !s.ends_with(".toml")
        && s != "."
        && s != "..";
    plain.then_some(s)
}

/// The names `--model` accepts besides paths: the stems of the manifests in `dir`, sorted.
pub fn shipped_names(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let n = e.file_name().into_string().ok()?;
            let stem = n.strip_suffix(".toml")?;
            (e.path().is_file() && !stem.is_empty()).then(|| stem.to_string())
        })
        .collect();
    names.sort();
    names
}

/// Where models and the ONNX Runtime library live: `$SKYFIX_MODELS`, else the source tree's
/// `models/` (filled by `scripts/setup.sh`), else `models/` next to the executable.
pub fn model_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("SKYFIX_MODELS") {
        return PathBuf::from(d);
    }
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    if src.is_dir() {
        return src;
    }
    std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(|p| p.join("models")))
        .unwrap_or(src)
}

/// The ONNX Runtime shared library: `$ORT_DYLIB_PATH`, else `<model_dir>/lib/libonnxruntime.so`.
pub fn ort_library() -> PathBuf {
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH") {
        return PathBuf::from(p);
    }
    model_dir().join("lib").join("libonnxruntime.so")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_manifest_parses() {
        let m = Manifest::default_model().unwrap();
        assert_eq!(m.dim, 384);
        assert_eq!(m.pooling, Pooling::Mean);
        assert!(m.model.ends_with("vit_s_focus.onnx"));
        let again = Manifest::parse(&m.to_toml(), Path::new("/elsewhere"), Path::new("x")).unwrap();
        assert_eq!(
            again.model, m.model,
            "stored manifests keep absolute model paths"
        );
        // A relative folder (a relative SKYFIX_MODELS, `--model ./m.toml`) gives an absolute
        // model path all the same: the gallery stores it, and later commands run elsewhere.
        let rel =
            Manifest::parse(DEFAULT_MANIFEST, Path::new("some/models"), Path::new("x")).unwrap();
        assert!(rel.model.is_absolute(), "{}", rel.model.display());
        assert_eq!(
            rel.model,
            std::env::current_dir()
                .unwrap()
                .join("some/models/vit_s_focus.onnx")
        );
    }

    #[test]
    fn shipped_manifests_by_name() {
        // The source tree's models/ folder, whatever $SKYFIX_MODELS says.
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
        let names = shipped_names(&dir);
        assert!(
            names.iter().any(|n| n == "dinov2-vits14")
                && names.iter().any(|n| n == "dinov2-vits14-int8"),
            "{names:?}"
        );
        let int8 = Manifest::shipped_in(&dir, "dinov2-vits14-int8").unwrap();
        assert_eq!(int8.id, "dinov2-vits14-int8");
        assert_eq!(int8.model, dir.join("vit_s_focus_int8.onnx"));
        let f32 = Manifest::shipped_in(&dir, "dinov2-vits14").unwrap();
        let default = Manifest::parse(DEFAULT_MANIFEST, &dir, Path::new("x")).unwrap();
        assert_eq!(f32.to_toml(), default.to_toml());
        // Everything but the model file and the id is the default's.
        let mut same = int8.clone();
        same.id = default.id.clone();
        same.model = default.model.clone();
        assert_eq!(same.to_toml(), default.to_toml());
        // The bf16 model is the default's file run at another precision, and says so in the
        // manifest a gallery stores.
        let bf16 = Manifest::shipped_in(&dir, "dinov2-vits14-bf16").unwrap();
        assert_eq!(bf16.id, "dinov2-vits14-bf16");
        assert_eq!(bf16.precision, Some(Precision::Bf16));
        assert!(bf16.to_toml().contains("precision = \"bf16\""));
        let again = Manifest::parse(&bf16.to_toml(), &dir, Path::new("x")).unwrap();
        assert_eq!(again.precision, Some(Precision::Bf16));
        let mut same = bf16.clone();
        same.id = default.id.clone();
        same.precision = None;
        assert_eq!(same.to_toml(), default.to_toml());
        assert_eq!(default.precision, None);
        assert_eq!(bf16.runs_on(), Provider::Openvino);
        assert_eq!(default.runs_on(), Provider::Cpu);
        // The static int8 model: its own file, run on OpenVINO at f32 (its quantized
        // products in int8), the rest the default's.
        let stat = Manifest::shipped_in(&dir, "dinov2-vits14-int8-static").unwrap();
        assert_eq!(stat.model, dir.join("vit_s_focus_int8_static.onnx"));
        assert_eq!(
            (stat.provider, stat.precision, stat.runs_on()),
            (Some(Provider::Openvino), None, Provider::Openvino)
        );
        assert!(stat.to_toml().contains("provider = \"openvino\""));
        let again = Manifest::parse(&stat.to_toml(), &dir, Path::new("x")).unwrap();
        assert_eq!(again.provider, Some(Provider::Openvino));
        let mut same = stat.clone();
        same.id = default.id.clone();
        same.model = default.model.clone();
        same.provider = None;
        assert_eq!(same.to_toml(), default.to_toml());

        // The OpenVINO f32 model: the default's file and precision on OpenVINO.
        let ov = Manifest::shipped_in(&dir, "dinov2-vits14-openvino").unwrap();
        assert_eq!(
            (ov.provider, ov.precision, ov.runs_on()),
            (Some(Provider::Openvino), None, Provider::Openvino)
        );
        let mut same = ov.clone();
        same.id = default.id.clone();
        same.provider = None;
        assert_eq!(same.to_toml(), default.to_toml());

        let e = Manifest::shipped_in(&dir, "dinov2-vitl14").unwrap_err();
        assert_eq!(e.kind(), crate::ErrorKind::InvalidValue, "a bad value");
        let e = e.to_string();
        assert!(!e.contains('\n'), "one line: {e}");
        assert!(
            e.contains("dinov2-vitl14")
                && e.contains("dinov2-vits14, dinov2-vits14-bf16, dinov2-vits14-int8"),
            "{e}"
        );
        let empty = tempfile::tempdir().unwrap();
        let e = Manifest::shipped_in(empty.path(), "x")
            .unwrap_err()
            .to_string();
        assert!(e.contains("none"), "{e}");
    }

    #[test]
    fn model_args_that_are_names_or_paths() {
        for (arg, name) in [
            ("dinov2-vits14-int8", Some("dinov2-vits14-int8")),
            ("default", Some("default")),
            ("m.toml", None),
            ("dir/m", None),
            ("./m", None),
            ("..", None),
            ("", None),
        ] {
            assert_eq!(bare_name(Path::new(arg)), name, "{arg}");
        }
        // A path to a manifest is loaded as before.
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
        let m = Manifest::from_arg(Some(&dir.join("dinov2-vits14-int8.toml"))).unwrap();
        assert_eq!(m.id, "dinov2-vits14-int8");
    }

    #[test]
    fn bad_manifests_are_refused() {
        let base = Path::new(".");
        for (text, needle) in [
            ("id = 'x'", "missing field"),
            (
                "id='x'\nmodel='m.onnx'\ninput_size=224\nmean=[0,0,0]\nstd=[1,0,1]\noutput='o'\npooling='cls'\ndim=3",
                "std",
            ),
            (
                "id='x'\nmodel='m.onnx'\ninput_size=224\nmean=[0,0,0]\nstd=[1,1,1]\noutput='o'\npooling='max'\ndim=3",
                "unknown variant `max`",
            ),
            (
                "id='x'\nmodel='m.onnx'\ninput_size=224\nmean=[0,0,0]\nstd=[1,1,1]\noutput='o'\npooling='cls'\ndim=3\nprecision='fp8'",
                "unknown variant `fp8`",
            ),
            (
                "id='x'\nmodel='m.onnx'\ninput_size=224\nmean=[0,0,0]\nstd=[1,1,1]\noutput='o'\npooling='cls'\ndim=3\nprovider='cuda'",
                "unknown variant `cuda`",
            ),
            (
                "id='x'\nmodel='m.onnx'\ninput_size=224\nmean=[0,0,0]\nstd=[1,1,1]\noutput='o'\npooling='cls'\ndim=3\nprecision='bf16'\nprovider='cpu'",
                "precision bf16 runs only on provider openvino",
            ),
        ] {
            let e = Manifest::parse(text, base, Path::new("bad.toml")).unwrap_err();
            assert!(e.to_string().contains(needle), "{e}");
            assert!(e.to_string().contains("bad.toml"), "{e}");
        }
    }
}
