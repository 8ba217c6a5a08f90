//! The ranges of the query options, checked before any work with [`crate::value`]: a value
//! outside them (NaN, infinite, zero where zero means nothing) is an error naming its flag,
//! never clamped.

use super::query::QueryOptions;
use super::refine::RefineOptions;
use super::track::TrackOptions;
use super::LocateOptions;
use crate::error::Result;
use crate::value::{self, Bound};

/// Most headings tried for a photo without a yaw (one every 5 degrees).
pub const MAX_ROTATIONS: usize = 72;
/// Headings embedded in one model run: memory stays flat whatever `rotations` is.
pub const ROTATION_BATCH: usize = 8;
/// Highest camera altitude above ground, metres.
pub const MAX_ALTITUDE_M: f64 = 100_000.0;
/// Most results (`--k`) a lookup or fusion takes.
pub const MAX_K: usize = 10_000;
/// Most candidates the refinement verifies.
pub const MAX_REFINE_CANDIDATES: usize = 100;
/// Fewest RANSAC inliers that can define a fit (a homography needs 4 points).
pub const MIN_INLIERS: usize = 4;
/// Most rejected fixes in a row before a track counts as lost.
pub const MAX_MISSES: usize = 1000;

impl QueryOptions {
    /// Checks the ranges: rotations 1..=72, field of view in (0, 180) degrees, altitude in
    /// (0, 100 km], heading finite.
    pub fn validate(&self) -> Result<()> {
        value::count("rotations", self.rotations, 1, MAX_ROTATIONS)?;
        if let Some(f) = self.hfov_deg {
            value::number("hfov-deg", f, Bound::Excl(0.0), Bound::Excl(180.0))?;
        }
        if let Some(a) = self.altitude_m {
            value::number(
                "altitude-m",
                a,
                Bound::Excl(0.0),
                Bound::Incl(MAX_ALTITUDE_M),
            )?;
        }
        if let Some(h) = self.heading_deg {
            value::number("heading-deg", h, Bound::Open, Bound::Open)?;
        }
        Ok(())
    }
}

impl RefineOptions {
    /// Checks the ranges: candidates 1..=100, min inliers 4..=100000, window factor > 0.
    pub fn validate(&self) -> Result<()> {
        value::count(
            "refine-candidates",
            self.candidates,
            1,
            MAX_REFINE_CANDIDATES,
        )?;
        value::count("min-inliers", self.min_inliers, MIN_INLIERS, 100_000)?;
        value::positive("window-factor", self.window_factor)?;
        Ok(())
    }
}

impl LocateOptions {
    /// Checks every option (and the query and refinement options): the CLI before any file
    /// is read, the locator again before each search.
    pub fn validate(&self) -> Result<()> {
        value::positive("radius-m", self.radius_m)?;
        value::count("k", self.k, 1, MAX_K)?;
        let s = f64::from(self.min_score);
        value::number("min-score", s, Bound::Incl(-1.0), Bound::Incl(1.0))?;
        value::positive("tau", f64::from(self.tau))?;
        if let Some((lat, lon)) = self.near {
            value::number("near", lat, Bound::Incl(-90.0), Bound::Incl(90.0))?;
            value::number("near", lon, Bound::Incl(-180.0), Bound::Incl(180.0))?;
        }
        self.query.validate()?;
        self.refine.validate()
    }
}

impl TrackOptions {
    /// Checks the window (> 0 m), the acceleration noise (> 0 m/s^2), the misses (1..=1000)
    /// and the locate options.
    pub fn validate(&self) -> Result<()> {
        value::positive("window-m", self.window_m)?;
        value::positive("accel", self.accel_mps2)?;
        value::count("max-misses", self.max_misses, 1, MAX_MISSES)?;
        self.locate.validate()
    }
}
