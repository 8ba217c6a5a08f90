use std::path::{Path, PathBuf};

use super::common::{PrepArgs, RefineArgs};
use super::output::all_located;
use skyfix::eval::calibration::SigmaCheck;
use skyfix::eval::run::{AtK, EvalOptions, EvalReport};
use skyfix::eval::{plot, queries, report, run};
use skyfix::localize::{LocateOptions, Locator, Strategy};
use skyfix::outfile::write_atomic;
use skyfix::store::Store;
use skyfix::{Error, Result};

/// `skyfix eval`
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Gallery database (embedded).
    #[arg(long)]
    pub db: PathBuf,
    /// Queries with truth: a CSV path,lat,lon[,class], a folder of photos with EXIF GPS, or
    /// denseuav:DIR (a DenseUAV dataset root).
    #[arg(long, value_name = "SPEC")]
    queries: String,
    /// global (rank the whole gallery) or neighbor (only tiles within --radius-m of the truth).
    #[arg(long, value_parser = super::named::<Strategy>(), default_value = "global")]
    strategy: Strategy,
    /// Results kept per query; SDM@K curve up to this K.
    #[arg(long, default_value_t = 100)]
    k: usize,
    /// A tile within this distance of the truth is a hit (default: the grid spacing). Unused
    /// when gallery and queries carry classes (DenseUAV): then a hit is the same class.
    #[arg(long)]
    hit_m: Option<f64>,
    /// Scale s of the metre SDM variant (SDM-m), per metre.
    #[arg(long, default_value_t = 0.05)]
    sdm_m_scale: f64,
    /// Radius of the neighbour search around the truth, metres.
    #[arg(long, default_value_t = 200.0)]
    radius_m: f64,
    /// Candidates fused into the position estimate (as locate --k).
    #[arg(long, default_value_t = 10)]
    fuse_k: usize,
    /// True headings of the queries, a CSV path,heading_deg (as cut-queries writes it): the
    /// heading error is measured against them.
    #[arg(long, value_name = "CSV")]
    headings: Option<PathBuf>,
    /// Give the --headings to the localizer (a known heading) instead of letting it search.
    #[arg(long, requires = "headings")]
    known_headings: bool,
    /// Each query's ground width, a CSV path,footprint_m (as cut-queries writes it with its
    /// camera): the footprint the localizer is told for that query (overrides --footprint-m,
    /// --altitude-m for it).
    #[arg(long, value_name = "CSV")]
    footprints: Option<PathBuf>,
    /// Where each query's camera looks, a CSV path,forward_deg,right_deg (as cut-queries
    /// writes it with its camera, its error included): the look the localizer is told for
    /// that query (overrides --look-deg for it).
    #[arg(long, value_name = "CSV")]
    looks: Option<PathBuf>,
    #[command(flatten)]
    prep: PrepArgs,
    #[command(flatten)]
    refine: RefineArgs,
    /// Only tiles of these epochs (repeatable).
    #[arg(long)]
    epoch: Vec<String>,
    /// Manifest to load the gallery's model from (when its file moved).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Which sigma the calibration checks: fit (the fit's own: queries cut from imagery,
    /// whose truth is in a map's frame) or total (with the map's term: photos with GNSS
    /// truth); by default total for a folder of photos, fit otherwise.
    #[arg(long, value_parser = super::named::<SigmaCheck>())]
    sigma: Option<SigmaCheck>,
    /// The truth's own per-axis 1-sigma, metres, combined with each fix's in the
    /// calibration (a consumer drone's GNSS is off by metres; 0 for cut queries).
    #[arg(long, default_value_t = 0.0, value_name = "M")]
    truth_sigma_m: f64,
    /// Write the report as JSON (aggregates and per-query rows) to this file, `-` for stdout.
    #[arg(long, value_name = "OUT.json")]
    json: Option<PathBuf>,
    /// Write a Markdown report.
    #[arg(long, value_name = "OUT.md")]
    report: Option<PathBuf>,
    /// Draw PNG plots (SDM@K curve, error CDF, truth vs estimate map) into this folder.
    #[arg(long, value_name = "DIR")]
    plots: Option<PathBuf>,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
}

fn line(name: &str, a: &AtK) -> String {
    a.0.iter()
        .map(|(k, v)| format!("{name}@{k} {:.2}%", v * 100.0))
        .collect::<Vec<_>>()
        .join("  ")
}

fn summary(r: &EvalReport) -> Result<()> {
    outln!(
        "{} queries ({} located) against {} tiles, {}",
        r.queries,
        r.evaluated,
        r.gallery_tiles,
        match r.hit.threshold_m {
            Some(t) => format!("hit = tile within {t} m"),
            None => "hit = same class".into(),
        }
    )?;
    outln!("{}  AP {:.2}%", line("R", &r.recall), r.ap * 100.0)?;
    outln!("{}", line("SDM", &r.sdm))?;
    outln!("{}  (s = {}/m)", line("SDM-m", &r.sdm_m), r.sdm_m_scale)?;
    outln!("{}  (top-1 tile)", line("MA", &r.ma))?;
    for (name, s) in [
        ("top-1 error", r.top1_error_m),
        ("retrieval error", r.retrieval_error_m),
        ("fix error", r.error_m),
    ] {
        if let Some(s) = s {
            outln!(
                "{name}: median {:.1} m, mean {:.1} m, p90 {:.1} m",
                s.median,
                s.mean,
                s.p90
            )?;
        }
    }
    if let Some(h) = r.heading_error_deg {
        outln!(
            "refined {:.0}% of queries; heading error median {:.1} deg, p90 {:.1} deg",
            r.refined_share * 100.0,
            h.median,
            h.p90
        )?;
        let errors: Vec<f64> = r.rows.iter().filter_map(|x| x.heading_error_deg).collect();
        if let Some(n) = reversed_yaw_note(&errors) {
            eprintln!("{n}");
        }
    } else {
        outln!("refined {:.0}% of queries", r.refined_share * 100.0)?;
    }
    calibration_lines(r)?;
    outln!(
        "{:.0} ms per query ({:.0} ms of it refining)",
        r.ms_per_query,
        r.refine_ms_per_query
    )?;
    Ok(())
}

/// One line per kind of fix: the shares within 1/2/3 sigma, availability, misleading rate.
fn calibration_lines(r: &EvalReport) -> Result<()> {
    let c = &r.calibration;
    for (name, g) in c.groups() {
        let Some(g) = g else { continue };
        outln!(
            "calibration ({} sigma) {name}: {} fixes, within 1/2/3 sigma {:.0}/{:.0}/{:.0}% \
             (stated 39/86/99), integrity ok {:.0}%, misleading {:.1}%",
            c.sigma,
            g.fixes,
            g.within_1_sigma * 100.0,
            g.within_2_sigma * 100.0,
            g.within_3_sigma * 100.0,
            g.availability * 100.0,
            g.misleading * 100.0
        )?;
    }
    Ok(())
}

/// The options of an evaluation, each checked against its range (exit 2 naming the flag).
fn options(a: &Args) -> Result<EvalOptions> {
    skyfix::value::count("fuse-k", a.fuse_k, 1, skyfix::localize::validate::MAX_K)?;
    for e in &a.epoch {
        skyfix::value::label("epoch", e)?;
    }
    let mut locate = LocateOptions {
        k: a.fuse_k,
        epochs: a.epoch.clone(),
        ..Default::default()
    };
    a.prep.apply(&mut locate.query)?;
    a.refine.apply(&mut locate.refine)?;
    let o = EvalOptions {
        strategy: a.strategy,
        depth: a.k,
        hit_m: a.hit_m,
        sdm_m_scale: a.sdm_m_scale,
        radius_m: a.radius_m,
        locate,
        headings: match &a.headings {
            Some(p) => queries::load_headings(p)?,
            None => Default::default(),
        },
        headings_known: a.known_headings,
        footprints: match &a.footprints {
            Some(p) => queries::load_footprints(p)?,
            None => Default::default(),
        },
        looks: match &a.looks {
            Some(p) => queries::load_looks(p)?,
            None => Default::default(),
        },
        sigma: a
            .sigma
            .unwrap_or(if std::path::Path::new(&a.queries).is_dir() {
                SigmaCheck::Total
            } else {
                SigmaCheck::Fit
            }),
        truth_sigma_m: a.truth_sigma_m,
    };
    o.validate()?;
    Ok(o)
}

/// Refuses outputs that are one file, or that would replace an input.
fn check_paths(a: &Args) -> Result<()> {
    let outputs: Vec<_> = [
        ("json", &a.json),
        ("report", &a.report),
        ("plots", &a.plots),
    ]
    .into_iter()
    .filter_map(|(f, p)| p.as_deref().map(|p| (f, p)))
    .collect();
    let mut inputs = vec![("db", a.db.as_path()), ("queries", Path::new(&a.queries))];
    inputs.extend(a.headings.as_deref().map(|p| ("headings", p)));
    inputs.extend(a.footprints.as_deref().map(|p| ("footprints", p)));
    inputs.extend(a.looks.as_deref().map(|p| ("looks", p)));
    inputs.extend(a.model.as_deref().map(|p| ("model", p)));
    skyfix::outfile::distinct(&outputs, &inputs)
}

/// Warns about queries without their heading, footprint or look, and entries of no query.
fn warn_mismatches(a: &Args, qs: &[queries::Query], o: &EvalOptions) {
    let files = [
        (
            &a.headings,
            queries::numbers_mismatch(qs, &o.headings, "heading"),
        ),
        (
            &a.footprints,
            queries::numbers_mismatch(qs, &o.footprints, "footprint"),
        ),
        (&a.looks, queries::numbers_mismatch(qs, &o.looks, "look")),
    ];
    for (file, warnings) in files {
        if let Some(f) = file {
            for w in warnings {
                eprintln!("warning: {}: {w}", f.display());
            }
        }
    }
}

/// The gallery evaluated and its locator; for a catalog, the assembly they are on: its
/// shards around the queries' truths (the neighbour search's priors), or for a global
/// evaluation (which ranks every tile) the whole region.
fn open_gallery(
    a: &Args,
    qs: &[queries::Query],
    o: &EvalOptions,
) -> Result<(Store, Locator, Option<skyfix::catalog::assemble::Assembled>)> {
    let assembled = if skyfix::catalog::is_catalog(&a.db) {
        Some(if o.strategy == Strategy::Neighbor {
            let priors: Vec<(f64, f64)> = qs.iter().map(|q| (q.lat, q.lon)).collect();
            skyfix::catalog::assemble::around(&a.db, &priors, o.radius_m)?
        } else {
            skyfix::catalog::assemble::whole(&a.db)?
        })
    } else {
        None
    };
    let db = assembled
        .as_ref()
        .map_or(a.db.as_path(), |g| g.path.as_path());
    let store = Store::open_read(db)?;
    store.check_epochs(&a.epoch)?;
    let mut loc = Locator::open(&store, a.model.as_deref())?;
    super::common::warn_partial(&store, &loc.index)?;
    if assembled.is_some() {
        // The region's scales (an assembly around the truths may hold only some).
        loc.scales = skyfix::catalog::Catalog::load(&a.db)?.gallery_scales()?;
        let whole = o.strategy != Strategy::Neighbor;
        loc.assembled_from = Some(skyfix::localize::Assembly {
            catalog: a.db.clone(),
            global: whole,
            fallback: whole,
        });
    }
    Ok((store, loc, assembled))
}

pub fn run(a: Args) -> Result<()> {
    check_paths(&a)?;
    let o = options(&a)?;
    let qs = queries::load(&a.queries)?;
    warn_mismatches(&a, &qs, &o);
    let (store, mut loc, assembled) = open_gallery(&a, &qs, &o)?;
    let pb = super::progress_bar(a.quiet, "eval");
    let mut r = run::evaluate(&mut loc, &store, &qs, &o, &pb)?;
    if assembled.is_some() {
        // The region's, not the assembly's.
        r.db = a.db.display().to_string();
        r.gallery_tiles = skyfix::catalog::Catalog::load(&a.db)?.tiles as usize;
    }
    if let [f] = &r.failed[..] {
        if r.queries == 1 {
            // One query: its error is the command's (one line, not two).
            return Err(Error::Failed(f.error.clone()));
        }
    }
    for f in &r.failed {
        eprintln!("error: {}", super::one_line(&f.error));
    }
    let mut plots = Vec::new();
    if let Some(dir) = &a.plots {
        if r.rows.is_empty() {
            eprintln!("warning: no query was located: no plots drawn");
        } else {
            let centres: Vec<(f64, f64)> = loc.index.tiles().map(|t| (t.lat, t.lon)).collect();
            let footprint = store.summary()?.footprint_bbox;
            let imagery = plot::Imagery {
                store: &store,
                epoch: a.epoch.first().cloned(),
            };
            plots = plot::all(&r, &centres, footprint, Some(&imagery), dir)?;
        }
    }
    if let Some(md) = &a.report {
        let base = md.parent().map(|p| p.to_path_buf()).unwrap_or_default();
        let rel: Vec<String> = plots
            .iter()
            .map(|p| {
                let abs = std::path::absolute(p).unwrap_or(p.clone());
                let b = std::path::absolute(&base).unwrap_or(base.clone());
                abs.strip_prefix(&b)
                    .map(|x| x.display().to_string())
                    .unwrap_or_else(|_| abs.display().to_string())
            })
            .collect();
        write_atomic(md, report::markdown(&r, &rel).as_bytes())?;
    }
    let json = skyfix::json::to_value(&r)
        .map_err(std::io::Error::other)?
        .to_string();
    match a.json.as_deref() {
        Some(p) if p.as_os_str() == "-" => outln!("{json}")?,
        Some(p) => {
            write_atomic(p, json.as_bytes())?;
            if !a.quiet {
                summary(&r)?;
            }
        }
        None => summary(&r)?,
    }
    all_located(r.failed.len(), r.queries, "queries")
}

/// A note when most heading errors are near 180 degrees: then the truth's yaw (the photos'
/// XMP or --headings) is more likely reversed than the fixes.
fn reversed_yaw_note(errors: &[f64]) -> Option<String> {
    let reversed = errors.iter().filter(|&&e| e > 150.0).count();
    (reversed >= 2 && 2 * reversed > errors.len()).then(|| {
        format!(
            "note: {reversed} of {} refined headings are 150-180 degrees from the truth's yaw: that yaw is likely reversed (a camera or its yaw recorded facing backwards), not the fixes",
            errors.len()
        )
    })
}

#[cfg(test)]
mod tests {
    #[test]
    fn most_headings_near_180_degrees_get_a_note() {
        assert!(super::reversed_yaw_note(&[177.0, 178.5, 3.0]).is_some());
        assert!(super::reversed_yaw_note(&[177.0, 2.0, 3.0]).is_none());
        assert!(
            super::reversed_yaw_note(&[170.0]).is_none(),
            "one is not a pattern"
        );
    }
}
