//! Whether the fixes' stated accuracy is true: the share of fixes within 1, 2 and 3 sigma
//! against the stated model (a circular normal, [`crate::localize::accuracy`]), the
//! misleading-information rate (error beyond the protection level while integrity is ok)
//! and the availability (share with integrity ok), per kind of fix.
//!
//! The sigma checked is the fit's (`fit`: queries cut from imagery, whose truth is in a
//! map's frame) or the total with the map's term (`total`: photos with GNSS truth), each
//! combined in quadrature with the truth's own per-axis sigma (`--truth-sigma-m`: a consumer
//! drone's GNSS is off by metres). The protection level is scaled alike.

use serde::Serialize;

use crate::localize::accuracy::{rayleigh_within, Accuracy, FixKind, Integrity};

/// Which of a fix's sigmas an evaluation checks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SigmaCheck {
    /// The fit's own, in the map's frame.
    Fit,
    /// The fit's and the map's together.
    Total,
}

crate::named_enum!(SigmaCheck { Fit => "fit", Total => "total" });

/// The sigmas of one fix as checked.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Checked {
    /// The sigma the error is compared with, metres.
    pub sigma_m: f64,
    /// The protection level compared with, metres.
    pub protection_m: f64,
    /// Error over that sigma.
    pub normalized: f64,
}

impl SigmaCheck {
    /// The sigma and protection level of `a` as checked, with the truth's own sigma, for a
    /// fix `error_m` from its truth.
    pub fn check(self, a: &Accuracy, truth_sigma_m: f64, error_m: f64) -> Checked {
        let own = match self {
            SigmaCheck::Fit => a.fit_sigma_m,
            SigmaCheck::Total => a.sigma_m(),
        };
        let sigma = own.hypot(truth_sigma_m);
        let total = a.sigma_m();
        let scale = if total > 0.0 { sigma / total } else { 1.0 };
        Checked {
            sigma_m: sigma,
            protection_m: a.protection_m * scale,
            normalized: if sigma > 0.0 {
                error_m / sigma
            } else {
                f64::INFINITY
            },
        }
    }
}

/// Observed against stated share within `k` sigma.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Reliability {
    pub k: f64,
    pub observed: f64,
    pub stated: f64,
}

/// The calibration of one group of fixes.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct GroupCalibration {
    pub fixes: usize,
    /// Share within 1, 2 and 3 sigma (stated: 39.3%, 86.5%, 98.9%).
    pub within_1_sigma: f64,
    pub within_2_sigma: f64,
    pub within_3_sigma: f64,
    /// Error over sigma: median and largest.
    pub median_normalized: f64,
    pub max_normalized: f64,
    /// Share of the group's fixes with integrity ok.
    pub availability: f64,
    /// Share of the group's fixes whose error exceeds the protection level with integrity ok.
    pub misleading: f64,
    /// Observed vs stated share within k sigma, k = 0.25 ..= 4.
    pub reliability: Vec<Reliability>,
}

/// One fix as the calibration sees it.
#[derive(Debug, Clone, Copy)]
pub struct Sample {
    pub kind: FixKind,
    pub ok: bool,
    pub error_m: f64,
    pub checked: Checked,
}

impl Sample {
    /// The fix of accuracy `a`, `error_m` from its truth, with its sigmas as checked.
    pub fn of(a: &Accuracy, checked: Checked, error_m: f64) -> Sample {
        Sample {
            kind: a.kind,
            ok: a.integrity == Integrity::Ok,
            error_m,
            checked,
        }
    }
}

/// Steps of the reliability curve, in sigmas.
const RELIABILITY_STEP: f64 = 0.25;
const RELIABILITY_MAX: f64 = 4.0;

fn share(v: &[Sample], f: impl Fn(&Sample) -> bool) -> f64 {
    v.iter().filter(|s| f(s)).count() as f64 / v.len() as f64
}

/// The calibration of `v`, None when empty.
pub fn group(v: &[Sample]) -> Option<GroupCalibration> {
    if v.is_empty() {
        return None;
    }
    let within = |k: f64| share(v, |s| s.checked.normalized <= k);
    let mut z: Vec<f64> = v.iter().map(|s| s.checked.normalized).collect();
    z.sort_by(f64::total_cmp);
    let steps = (RELIABILITY_MAX / RELIABILITY_STEP).round() as usize;
    Some(GroupCalibration {
        fixes: v.len(),
        within_1_sigma: within(1.0),
        within_2_sigma: within(2.0),
        within_3_sigma: within(3.0),
        median_normalized: super::run::percentile(&z, 0.5),
        max_normalized: z[z.len() - 1],
        availability: share(v, |s| s.ok),
        misleading: share(v, |s| s.ok && s.error_m > s.checked.protection_m),
        reliability: (1..=steps)
            .map(|i| {
                let k = i as f64 * RELIABILITY_STEP;
                Reliability {
                    k,
                    observed: within(k),
                    stated: rayleigh_within(k),
                }
            })
            .collect(),
    })
}

/// The calibration of an evaluation: all fixes, and each kind alone.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Calibration {
    /// Which sigma was checked, and the truth's own sigma it was combined with.
    pub sigma: SigmaCheck,
    pub truth_sigma_m: f64,
    pub all: Option<GroupCalibration>,
    pub refined: Option<GroupCalibration>,
    pub verified: Option<GroupCalibration>,
    pub retrieval: Option<GroupCalibration>,
}

/// The calibration of `samples`.
pub fn calibration(samples: &[Sample], sigma: SigmaCheck, truth_sigma_m: f64) -> Calibration {
    let of = |k: FixKind| {
        let v: Vec<Sample> = samples.iter().filter(|s| s.kind == k).copied().collect();
        group(&v)
    };
    Calibration {
        sigma,
        truth_sigma_m,
        all: group(samples),
        refined: of(FixKind::Refined),
        verified: of(FixKind::Verified),
        retrieval: of(FixKind::Retrieval),
    }
}

impl Calibration {
    /// The groups with a name, in report order.
    pub fn groups(&self) -> [(&'static str, Option<&GroupCalibration>); 4] {
        [
            ("all", self.all.as_ref()),
            ("refined", self.refined.as_ref()),
            ("verified", self.verified.as_ref()),
            ("retrieval", self.retrieval.as_ref()),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::localize::accuracy::Source;

    fn sample(source: Source, sigma: f64, error: f64, ok: bool) -> Sample {
        let mut a = Accuracy::stated(source, sigma, 0.0);
        if !ok {
            a.integrity = Integrity::Suspect;
        }
        Sample::of(&a, SigmaCheck::Fit.check(&a, 0.0, error), error)
    }

    /// Errors drawn from the stated model's own quantiles come out calibrated; the same
    /// errors with sigmas halved (an overconfident localizer) do not.
    #[test]
    fn rayleigh_quantiles_are_calibrated_and_halved_sigmas_are_not() {
        let n = 1000;
        let errors: Vec<f64> = (0..n)
            .map(|i| {
                let p = (i as f64 + 0.5) / n as f64;
                (-2.0 * (1.0 - p).ln()).sqrt() * 3.0
            })
            .collect();
        let fine: Vec<Sample> = errors
            .iter()
            .map(|&e| sample(Source::Refined, 3.0, e, true))
            .collect();
        let g = group(&fine).unwrap();
        assert!((g.within_1_sigma - 0.393).abs() < 0.01, "{g:?}");
        assert!((g.within_2_sigma - 0.865).abs() < 0.01);
        assert!((g.within_3_sigma - 0.989).abs() < 0.01);
        assert!(g.misleading <= 0.001 + 1e-9);
        let over: Vec<Sample> = errors
            .iter()
            .map(|&e| sample(Source::Refined, 1.5, e, true))
            .collect();
        let g = group(&over).unwrap();
        assert!(g.within_2_sigma < 0.5 && g.within_3_sigma < 0.7, "{g:?}");
        // Ten times the 1e-3 the protection level states, whatever the kind's tail factor.
        assert!(g.misleading > 0.01, "{g:?}");
    }

    #[test]
    fn groups_split_by_kind_and_integrity_counts() {
        let s = [
            sample(Source::Refined, 1.0, 0.5, true),
            sample(Source::Refined, 1.0, 50.0, false),
            sample(Source::Retrieval, 10.0, 5.0, true),
        ];
        let c = calibration(&s, SigmaCheck::Fit, 0.0);
        let r = c.refined.unwrap();
        assert_eq!(r.fixes, 2);
        assert_eq!(r.availability, 0.5);
        assert_eq!(r.misleading, 0.0, "the far fix is flagged suspect");
        assert!(c.verified.is_none());
        assert_eq!(c.all.unwrap().fixes, 3);
    }

    #[test]
    fn truth_noise_adds_in_quadrature() {
        let a = Accuracy::stated(Source::Refined, 3.0, 4.0);
        let c = SigmaCheck::Fit.check(&a, 4.0, 10.0);
        assert!((c.sigma_m - 5.0).abs() < 1e-12);
        assert!((c.normalized - 2.0).abs() < 1e-12);
        let t = SigmaCheck::Total.check(&a, 0.0, 10.0);
        assert!((t.sigma_m - 5.0).abs() < 1e-12);
    }
}
