//! Flags shared by the query commands (`locate`, `track`, `eval`) and small value parsers.

use std::path::{Path, PathBuf};

use skyfix::index::VectorIndex;
use skyfix::localize::refine::RefineOptions;
use skyfix::localize::track::TrackOptions;
use skyfix::localize::{query::QueryOptions, LocateOptions, Locator, Strategy};
use skyfix::store::Store;
use skyfix::{Error, Result};

/// Options shared by `locate` and `track`.
#[derive(Debug, clap::Args)]
pub struct QueryArgs {
    /// Gallery database.
    #[arg(long)]
    pub db: PathBuf,
    /// Neighbour-search radius around the prior, metres.
    #[arg(long, default_value_t = 200.0)]
    pub radius_m: f64,
    /// Ignore the photos' EXIF GPS (it is only ever a prior, never the answer).
    #[arg(long)]
    pub no_gps_prior: bool,
    #[command(flatten)]
    pub prep: PrepArgs,
    #[command(flatten)]
    pub refine: RefineArgs,
    /// Candidates fused into the position.
    #[arg(long, default_value_t = 10)]
    pub k: usize,
    /// Best score below which a neighbour search falls back to a global one.
    #[arg(long, default_value_t = 0.5)]
    pub min_score: f32,
    /// Only tiles of these epochs (repeatable).
    #[arg(long)]
    pub epoch: Vec<String>,
    /// Manifest to load the gallery's model from (when its file moved).
    #[arg(long)]
    pub model: Option<PathBuf>,
}

/// Where a photo is searched (shared by locate and serve).
#[derive(Debug, clap::Args)]
pub struct SearchArgs {
    /// global, neighbor, or auto (neighbor when a prior exists; for serve, until the track
    /// runs).
    #[arg(long, value_parser = super::named::<Strategy>(), default_value = "auto")]
    pub strategy: Strategy,
    /// Prior position LAT,LON for the neighbour search (instead of the EXIF GPS).
    #[arg(long, value_name = "LAT,LON")]
    pub near: Option<String>,
}

impl SearchArgs {
    pub fn apply(&self, o: &mut LocateOptions) -> Result<()> {
        o.strategy = self.strategy;
        o.near = self.near.as_deref().map(parse_latlon).transpose()?;
        Ok(())
    }
}

/// The motion model of a track (shared by track and geotag).
#[derive(Debug, clap::Args)]
pub struct TrackArgs {
    /// Neighbour window around the predicted position, metres.
    #[arg(long, default_value_t = 60.0)]
    pub window_m: f64,
    /// Acceleration noise of the constant-velocity motion model, m/s^2.
    #[arg(long, default_value_t = 0.5)]
    pub accel: f64,
    /// Consecutive rejected fixes after which the track is lost.
    #[arg(long, default_value_t = 2)]
    pub max_misses: usize,
}

impl TrackArgs {
    /// The track's options around `locate`, each checked against its range.
    pub fn options(&self, locate: LocateOptions) -> Result<TrackOptions> {
        let o = TrackOptions {
            locate,
            window_m: self.window_m,
            accel_mps2: self.accel,
            max_misses: self.max_misses,
        };
        o.validate()?;
        Ok(o)
    }
}

/// How query photos are prepared (shared by locate, track and eval).
#[derive(Debug, clap::Args)]
pub struct PrepArgs {
    /// Ignore the photos' yaw: try --rotations headings instead.
    #[arg(long)]
    pub no_heading: bool,
    /// Headings tried when a photo has no yaw.
    #[arg(long, default_value_t = 4)]
    pub rotations: usize,
    /// Camera horizontal field of view in degrees (default: from EXIF focal length).
    #[arg(long)]
    pub hfov_deg: Option<f64>,
    /// Height above ground in metres (default: DJI XMP RelativeAltitude).
    #[arg(long)]
    pub altitude_m: Option<f64>,
    /// Ground width of the photos in metres (instead of altitude and field of view).
    #[arg(long)]
    pub footprint_m: Option<f64>,
    /// Heading of the photos' top edge, degrees clockwise from north (instead of their
    /// XMP yaw or trying --rotations headings).
    #[arg(long, allow_hyphen_values = true)]
    pub heading_deg: Option<f64>,
    /// How far the camera may lean from nadir without knowing it, degrees: above 0, a photo
    /// without a gimbal pitch gets the camera's pose fitted to its matches (the fix is then
    /// the camera's nadir, with the pose's error), or, where they hold none, an error that
    /// covers the lean left open. 0 (the default): the camera is level, as a gimbal holds
    /// it.
    #[arg(long, default_value_t = 0.0, value_name = "DEG")]
    pub max_tilt_deg: f64,
    /// Where the camera looks, when its attitude is known: the optical axis leans FORWARD
    /// degrees from straight down toward the photo's top edge and RIGHT toward its right
    /// edge (a camera fixed under the airframe: the aircraft's pitch, and minus its roll).
    /// The photo is turned to nadir before it is fitted, so the fix is the camera's nadir.
    /// Default: the photo's XMP gimbal pitch (+90 = FORWARD), else level.
    #[arg(long, value_name = "FORWARD,RIGHT", allow_hyphen_values = true)]
    pub look_deg: Option<String>,
    /// The look's error, 1-sigma per axis, degrees (an attitude estimate's): the prior of
    /// the lean the refinement's matches correct it by, and what it moves the nadir at the
    /// camera's height enters the fix's stated accuracy.
    #[arg(long, value_name = "DEG", default_value_t = skyfix::localize::query::DEFAULT_LOOK_SIGMA_DEG)]
    pub look_sigma_deg: f64,
}

/// Geometric refinement (shared by locate, track and eval).
#[derive(Debug, clap::Args)]
pub struct RefineArgs {
    /// Keep the retrieval fix: no feature matching against the candidates' imagery.
    #[arg(long)]
    pub no_refine: bool,
    /// Retrieval candidates verified by feature matching.
    #[arg(long, default_value_t = 10)]
    pub refine_candidates: usize,
    /// RANSAC inliers a match needs to replace the retrieval fix.
    #[arg(long, default_value_t = 15)]
    pub min_inliers: usize,
    /// Time budget of one photo's refinement in ms: no further candidate is tried when it
    /// would end later (the first always is); 0 (the default): no limit, so fixes do not
    /// depend on the machine's load.
    #[arg(long, default_value_t = 0.0)]
    pub refine_budget_ms: f64,
}

impl RefineArgs {
    pub fn apply(&self, r: &mut RefineOptions) -> Result<()> {
        skyfix::value::number(
            "refine-budget-ms",
            self.refine_budget_ms,
            skyfix::value::Bound::Incl(0.0),
            skyfix::value::Bound::Open,
        )?;
        r.enabled = !self.no_refine;
        r.candidates = self.refine_candidates;
        r.min_inliers = self.min_inliers;
        r.budget_ms = (self.refine_budget_ms > 0.0).then_some(self.refine_budget_ms);
        Ok(())
    }
}

impl PrepArgs {
    pub fn apply(&self, q: &mut QueryOptions) -> Result<()> {
        use skyfix::value::{number, positive, Bound};
        if let Some(f) = self.footprint_m {
            positive("footprint-m", f)?;
        }
        if let Some(h) = self.heading_deg {
            number("heading-deg", h, Bound::Open, Bound::Open)?;
        }
        q.use_heading = !self.no_heading;
        q.rotations = self.rotations;
        q.hfov_deg = self.hfov_deg;
        q.altitude_m = self.altitude_m;
        q.footprint_m = self.footprint_m;
        q.heading_deg = self.heading_deg.map(skyfix::geo::wrap_deg);
        number(
            "max-tilt-deg",
            self.max_tilt_deg,
            Bound::Incl(0.0),
            Bound::Incl(60.0),
        )?;
        q.max_tilt_deg = self.max_tilt_deg;
        q.look = self
            .look_deg
            .as_deref()
            .map(|s| skyfix::localize::look::Look::parse("look-deg", s))
            .transpose()?;
        q.look_sigma_deg = number(
            "look-sigma-deg",
            self.look_sigma_deg,
            Bound::Incl(0.0),
            Bound::Incl(30.0),
        )?;
        Ok(())
    }
}

impl QueryArgs {
    /// The options, each checked against its range (exit 2 naming the flag).
    pub fn options(&self) -> Result<LocateOptions> {
        for e in &self.epoch {
            skyfix::value::label("epoch", e)?;
        }
        let mut o = LocateOptions {
            radius_m: self.radius_m,
            gps_prior: !self.no_gps_prior,
            k: self.k,
            min_score: self.min_score,
            epochs: self.epoch.clone(),
            ..Default::default()
        };
        self.prep.apply(&mut o.query)?;
        self.refine.apply(&mut o.refine)?;
        o.validate()?;
        Ok(o)
    }

    pub fn locator(&self) -> Result<Locator> {
        open_locator(&self.db, &self.epoch, self.model.as_deref())
    }
}

/// The locator of a gallery, checking the epochs asked for.
pub fn open_locator(db: &Path, epochs: &[String], model: Option<&Path>) -> Result<Locator> {
    let store = Store::open_read(db)?;
    store.check_epochs(epochs)?;
    let loc = Locator::open(&store, model)?;
    warn_partial(&store, &loc.index)?;
    Ok(loc)
}

/// Warns (on stderr) when the model searched has vectors for only part of the gallery's
/// tiles: the others cannot be found until `skyfix embed` has run.
pub fn warn_partial(store: &Store, index: &VectorIndex) -> Result<()> {
    let tiles = store.tile_count()?;
    if (index.len() as i64) < tiles {
        eprintln!(
            "warning: database {}: only {} of {tiles} tiles are embedded with model {}; the others cannot be found (run skyfix embed)",
            store.path.display(),
            index.len(),
            index.model
        );
    }
    Ok(())
}

/// Parses `LAT,LON`.
pub fn parse_latlon(s: &str) -> Result<(f64, f64)> {
    let v: Vec<f64> = s.split(',').filter_map(|p| p.trim().parse().ok()).collect();
    match v.as_slice() {
        [lat, lon] if (-90.0..=90.0).contains(lat) && (-180.0..=180.0).contains(lon) => {
            Ok((*lat, *lon))
        }
        _ => Err(Error::invalid(
            "LAT,LON",
            s,
            "expected two numbers, lat in -90..90, lon in -180..180",
        )),
    }
}
