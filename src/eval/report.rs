//! The Markdown report of an evaluation.

use std::fmt::Write;

use super::run::{AtK, EvalReport, Stats};

fn pct(v: f64) -> String {
    format!("{:.2}%", v * 100.0)
}

fn at_row(out: &mut String, name: &str, a: &AtK) {
    for (k, v) in &a.0 {
        let _ = writeln!(out, "| {name}@{k} | {} |", pct(*v));
    }
}

fn stats_row(out: &mut String, name: &str, s: &Option<Stats>) {
    if let Some(s) = s {
        let _ = writeln!(
            out,
            "| {name} median / mean / p90 | {:.1} m / {:.1} m / {:.1} m |",
            s.median, s.mean, s.p90
        );
    }
}

/// Renders `r` as Markdown; `plots` are image paths relative to the report, if drawn.
pub fn markdown(r: &EvalReport, plots: &[String]) -> String {
    let mut o = String::new();
    let _ = writeln!(o, "# skyfix eval\n");
    let _ = writeln!(
        o,
        "- gallery: `{}` ({} tiles), model `{}`\n- strategy: {}, queries: {} ({} located, {} failed)",
        r.db,
        r.gallery_tiles,
        r.model,
        r.strategy,
        r.queries,
        r.evaluated,
        r.failed.len()
    );
    if let Some(f) = &r.fitted_on {
        let _ = writeln!(
            o,
            "- model adapted on epochs {} ({} tiles, {} pairs)",
            f["epochs"], f["tiles"], f["pairs"]
        );
    }
    let _ = match r.hit.threshold_m {
        Some(t) => writeln!(o, "- a hit: a tile centre within {t} m of the truth"),
        None => writeln!(o, "- a hit: a tile of the query's class"),
    };
    let _ = writeln!(
        o,
        "- SDM: DenseUAV's (degrees, s = 5000); SDM-m: metres, s = {} per metre\n",
        r.sdm_m_scale
    );
    let _ = writeln!(o, "| metric | value |\n|---|---|");
    at_row(&mut o, "R", &r.recall);
    let _ = writeln!(o, "| AP | {} |", pct(r.ap));
    at_row(&mut o, "SDM", &r.sdm);
    at_row(&mut o, "SDM-m", &r.sdm_m);
    at_row(&mut o, "MA (top-1)", &r.ma);
    at_row(&mut o, "MA (fix)", &r.ma_fused);
    stats_row(&mut o, "top-1 error", &r.top1_error_m);
    stats_row(&mut o, "retrieval error", &r.retrieval_error_m);
    stats_row(&mut o, "fix error", &r.error_m);
    at_row(&mut o, "MA (retrieval)", &r.ma_retrieval);
    let _ = writeln!(o, "| refined | {} |", pct(r.refined_share));
    if let Some(h) = &r.heading_error_deg {
        let _ = writeln!(
            o,
            "| heading error median / mean / p90 | {:.1} / {:.1} / {:.1} deg |",
            h.median, h.mean, h.p90
        );
    }
    let _ = writeln!(
        o,
        "| time per query | {:.0} ms ({:.0} ms refining) |",
        r.ms_per_query, r.refine_ms_per_query
    );
    calibration_table(&mut o, r);
    for p in plots {
        if p.ends_with(".png") {
            let _ = writeln!(o, "\n![{p}]({p})");
        } else {
            let _ = writeln!(o, "\n[{p}]({p})");
        }
    }
    queries_table(&mut o, r);
    o
}

/// The calibration per kind of fix against the stated model.
fn calibration_table(o: &mut String, r: &EvalReport) {
    let c = &r.calibration;
    let _ = writeln!(
        o,
        "\n## Calibration\n\nThe {} sigma checked (truth sigma {} m); a circular normal puts \
         39.3% / 86.5% / 98.9% within 1 / 2 / 3 sigma.\n\n\
         | fixes | n | within 1 sigma | within 2 sigma | within 3 sigma | largest error/sigma | integrity ok | misleading |\n\
         |---|---|---|---|---|---|---|---|",
        c.sigma, c.truth_sigma_m
    );
    for (name, g) in c.groups() {
        let Some(g) = g else { continue };
        let _ = writeln!(
            o,
            "| {name} | {} | {} | {} | {} | {:.1} | {} | {} |",
            g.fixes,
            pct(g.within_1_sigma),
            pct(g.within_2_sigma),
            pct(g.within_3_sigma),
            g.max_normalized,
            pct(g.availability),
            pct(g.misleading)
        );
    }
}

/// One line per query, then the failures.
fn queries_table(o: &mut String, r: &EvalReport) {
    let _ = writeln!(
        o,
        "\n## Queries\n\n| query | truth lat, lon | fused lat, lon | error m | top-1 error m | R@1 | AP | SDM@1 |\n|---|---|---|---|---|---|---|---|"
    );
    for row in &r.rows {
        let name = std::path::Path::new(&row.query)
            .file_name()
            .map(|f| f.to_string_lossy().into_owned())
            .unwrap_or_else(|| row.query.clone());
        let _ = writeln!(
            o,
            "| {} | {:.7}, {:.7} | {:.7}, {:.7} | {:.1} | {:.1} | {} | {:.3} | {:.3} |",
            name.replace('|', "\\|"),
            row.truth.lat,
            row.truth.lon,
            row.fused.lat,
            row.fused.lon,
            row.error_m,
            row.top1_error_m,
            row.recall.get(1).unwrap_or(0.0),
            row.ap,
            row.sdm.get(1).unwrap_or(0.0)
        );
    }
    for f in &r.failed {
        let _ = writeln!(o, "\nfailed: `{}`: {}", f.query, f.error);
    }
}
