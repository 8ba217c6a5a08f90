//! ONNX Runtime sessions as skyfix runs them: thread and optimisation settings, the
//! execution provider, and the CPU's bf16 and int8 capabilities (with oneDNN's cap).

use super::*;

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
pub(super) fn warn_slow_int8(m: &Manifest, model: &[u8]) {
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
}
