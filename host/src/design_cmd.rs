//! `host design …`: the site's design model (the `[design]` section: an IFC model and/or plain
//! elements, read by the `design` crate) — a summary with each element's design CO2, the
//! element table as CSV/JSON keyed by GlobalId, and per-element progress (S0 Eq. 32, from the
//! CO2 ledger) exported as CSV/JSON and written back into a copy of the IFC as a property set.
//!
//! [`design_lines`] is also where `host co2` and `host run` get their Eq. 32 design lines: the
//! design model's elements, mapped to catalogue items by `[[design.map]]`, plus any
//! `[[co2.segments]]` (a site without a model); an id in both is an error.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use serde::Serialize;

use co2::{DesignLine, Ledger, PeriodSpec, Report};

/// `host design` arguments.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    command: DesignCommand,
}

#[derive(Debug, clap::Subcommand)]
enum DesignCommand {
    /// Counts by type and catalogue item, design CO2 per element and in total, unmapped elements.
    Summary(SummaryArgs),
    /// The element table (GlobalId, type, name, storey, material, quantities, bounds).
    Export(ExportArgs),
    /// Per-element progress from the CO2 ledger: CSV/JSON keyed by GlobalId and an IFC copy
    /// with a `SiteVision_Progress` property set per element.
    Progress(ProgressArgs),
}

#[derive(Debug, clap::Args)]
struct SummaryArgs {
    /// The site file (its `[design]` section).
    #[arg(long)]
    site: PathBuf,
    /// Print JSON instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, clap::Args)]
struct ExportArgs {
    /// The site file (its `[design]` section).
    #[arg(long)]
    site: PathBuf,
    /// `csv` or `json`.
    #[arg(long, default_value = "csv")]
    format: String,
    /// Output file (stdout if absent).
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
struct ProgressArgs {
    /// The site file (its `[design]` and `[co2]` sections).
    #[arg(long)]
    site: PathBuf,
    /// Activity CSVs whose `progress` rows give X_m.
    #[arg(long, num_args = 1..)]
    activity: Vec<PathBuf>,
    /// A ledger database to read (and to ingest `--activity` into).
    #[arg(long)]
    ledger: Option<PathBuf>,
    /// Write progress as CSV here.
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Write progress as JSON here (`-` for stdout).
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write a copy of the site's IFC with a progress property set per element here.
    #[arg(long)]
    ifc_out: Option<PathBuf>,
}

/// Runs `host design …`.
pub fn run(args: Args) -> anyhow::Result<()> {
    match args.command {
        DesignCommand::Summary(a) => summary(a),
        DesignCommand::Export(a) => export(a),
        DesignCommand::Progress(a) => progress(a),
    }
}

fn load_site(path: &Path) -> anyhow::Result<site::SiteConfig> {
    site::SiteConfig::load(path).with_context(|| format!("loading site file {}", path.display()))
}

/// The site's design model, `None` without a `[design]` section.
pub fn load_model(site: &site::SiteConfig) -> anyhow::Result<Option<design::Model>> {
    let Some(cfg) = &site.design else {
        return Ok(None);
    };
    let dir = site.source.parent().unwrap_or(Path::new("."));
    let model = design::Model::load(&site.source, cfg, dir)
        .with_context(|| format!("loading the design model of {}", site.source.display()))?;
    Ok(Some(model))
}

/// Eq. 32 design lines of the design model (every element mapped, strictly: an unmapped
/// element is an error naming it) followed by the `[[co2.segments]]`.
pub fn design_lines(site: &site::SiteConfig) -> anyhow::Result<Vec<DesignLine>> {
    match load_model(site)? {
        Some(model) => lines_of_model(site, &model),
        None => Ok(site.co2.design_lines()),
    }
}

/// [`design_lines`] of a model already loaded.
fn lines_of_model(
    site: &site::SiteConfig,
    model: &design::Model,
) -> anyhow::Result<Vec<DesignLine>> {
    let resolved = model.mapping.resolve(model).with_context(|| {
        format!(
            "mapping the design elements of {} to catalogue items ([[design.map]])",
            site.source.display()
        )
    })?;
    let mut lines: Vec<DesignLine> = resolved.into_iter().map(line_of).collect();
    let segments = site.co2.design_lines();
    for s in &segments {
        if lines.iter().any(|l| l.id == s.id) {
            bail!(
                "{}: co2.segments `{}` has the id of a design element; rename one",
                site.source.display(),
                s.id
            );
        }
    }
    lines.extend(segments);
    Ok(lines)
}

fn line_of(r: design::Resolved) -> DesignLine {
    DesignLine {
        id: r.global_id,
        item: r.item,
        quantity: r.quantity,
        unit: r.unit,
        name: Some(if r.name.is_empty() {
            r.ifc_type
        } else {
            format!("{} ({})", r.name, r.ifc_type)
        }),
        design_t: None,
        transport_distance_km: None,
        transport_mode: None,
    }
}

/// What `host design summary --json` prints.
#[derive(Debug, Serialize)]
struct SummaryOut {
    site: String,
    #[serde(flatten)]
    model: design::Summary,
    /// Design CO2 per mapped element (Eq. 27 of its design quantity, + Eq. 28 where given).
    elements: Vec<ElementCo2>,
    design_total_t: f64,
}

#[derive(Debug, Serialize)]
struct ElementCo2 {
    id: String,
    name: Option<String>,
    item: String,
    quantity: f64,
    unit: String,
    design_t: f64,
}

fn summary(a: SummaryArgs) -> anyhow::Result<()> {
    let site = load_site(&a.site)?;
    let Some(model) = load_model(&site)? else {
        bail!("{}: no [design] section", site.source.display());
    };
    let model_summary = design::summary(&model);
    let (resolved, _) = model.mapping.resolve_lenient(&model);
    let lines: Vec<DesignLine> = resolved.into_iter().map(line_of).collect();
    let cfg = site
        .co2
        .resolve()
        .with_context(|| format!("{}: [co2]", site.source.display()))?;
    let priced = co2::design::resolve_lines(&lines, &cfg)
        .with_context(|| format!("pricing the design elements of {}", site.source.display()))?;
    let elements: Vec<ElementCo2> = priced
        .iter()
        .map(|p| ElementCo2 {
            id: p.line.id.clone(),
            name: p.line.name.clone(),
            item: p.line.item.clone(),
            quantity: p.line.quantity,
            unit: p.line.unit.clone(),
            design_t: p.design_t,
        })
        .collect();
    let design_total_t = elements.iter().map(|e| e.design_t).sum();
    let out = SummaryOut {
        site: site.site.id.clone(),
        model: model_summary,
        elements,
        design_total_t,
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        print!("{}", summary_text(&out));
    }
    Ok(())
}

fn summary_text(o: &SummaryOut) -> String {
    use std::fmt::Write;
    let m = &o.model;
    let mut s = String::new();
    let _ = writeln!(s, "design model of site {}", o.site);
    if let Some(ifc) = &m.ifc {
        let _ = writeln!(
            s,
            "  IFC {} ({})",
            ifc.display(),
            m.schema.as_deref().unwrap_or("?")
        );
    }
    let _ = writeln!(s, "  frame: {}", m.frame);
    let _ = writeln!(
        s,
        "  {} elements, {} without geometry",
        m.elements, m.without_geometry
    );
    let _ = writeln!(
        s,
        "  {} assemblies booked by their parts, {} elements skipped by rule",
        m.assemblies, m.skipped
    );
    let _ = writeln!(s, "by type:");
    for (t, n) in &m.by_type {
        let _ = writeln!(s, "  {t:<32} {n:>5}");
    }
    let _ = writeln!(s, "by catalogue item:");
    for (item, t) in &m.by_item {
        let _ = writeln!(
            s,
            "  {item:<40} {:>5} elements  {:>12.3}",
            t.elements, t.quantity
        );
    }
    let _ = writeln!(s, "design CO2 per element (tCO2e):");
    for e in &o.elements {
        let _ = writeln!(
            s,
            "  {:<24} {:<40} {:>10.3} {:<6} {:>10.4}",
            e.id,
            e.name.as_deref().unwrap_or(""),
            e.quantity,
            e.unit,
            e.design_t
        );
    }
    let _ = writeln!(s, "design total: {:.4} tCO2e", o.design_total_t);
    if m.unmapped.is_empty() {
        let _ = writeln!(s, "unmapped: none");
    } else {
        let _ = writeln!(s, "unmapped ({}):", m.unmapped.len());
        for u in &m.unmapped {
            let _ = writeln!(s, "  {u}");
        }
    }
    s
}

fn export(a: ExportArgs) -> anyhow::Result<()> {
    let site = load_site(&a.site)?;
    let Some(model) = load_model(&site)? else {
        bail!("{}: no [design] section", site.source.display());
    };
    let text = match a.format.as_str() {
        "csv" => {
            let mut buf = Vec::new();
            design::export::elements_csv(&model, &mut buf).context("writing CSV")?;
            String::from_utf8(buf).context("CSV is not UTF-8")?
        }
        "json" => design::export::elements_json(&model),
        other => bail!("--format `{other}`: use csv or json"),
    };
    write_out(a.out.as_deref(), &text)
}

fn write_out(path: Option<&Path>, text: &str) -> anyhow::Result<()> {
    match path {
        None => {
            print!("{text}");
            Ok(())
        }
        Some(p) if p.as_os_str() == "-" => {
            print!("{text}");
            Ok(())
        }
        Some(p) => std::fs::write(p, text).with_context(|| format!("writing {}", p.display())),
    }
}

/// Progress of every design element someone observed, from the report's Eq. 32 part (an
/// element never observed is left out: writing 0 % would claim a report that was not made).
fn progress_records(report: &Report) -> Vec<(String, design::ProgressRecord)> {
    report
        .eq32
        .elements
        .iter()
        .filter(|e| e.progress_source.is_some())
        .map(|e| {
            (
                e.id.clone(),
                design::ProgressRecord {
                    progress: e.fraction,
                    source: match e.progress_source {
                        Some(co2::ProgressSource::Cameras) => design::ProgressSource::Cameras,
                        _ => design::ProgressSource::Activity,
                    },
                    observed_at: e.progress_time.clone().unwrap_or_default(),
                    design_quantity: e.x_d,
                    built_quantity: e.x_m,
                },
            )
        })
        .collect()
}

fn progress(a: ProgressArgs) -> anyhow::Result<()> {
    let site = load_site(&a.site)?;
    let model = load_model(&site)?;
    let lines = match &model {
        Some(m) => lines_of_model(&site, m)?,
        None => design_lines(&site)?,
    };
    let mut ledger = match &a.ledger {
        Some(p) => Ledger::open(p).with_context(|| format!("opening ledger {}", p.display()))?,
        None => Ledger::open_in_memory().context("opening an in-memory ledger")?,
    };
    let cfg = site
        .co2
        .resolve()
        .with_context(|| format!("{}: [co2]", site.source.display()))?;
    for path in &a.activity {
        let file =
            std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
        let rows = co2::activity::read_csv(std::io::BufReader::new(file), &cfg)
            .with_context(|| format!("reading {}", path.display()))?;
        ledger
            .ingest_csv_rows(&site.site.id, &rows)
            .with_context(|| format!("ingesting {}", path.display()))?;
    }
    // One period over everything (100 years): the elements' state at its end is exported.
    let report = Report::build(
        &ledger,
        &site.co2,
        &lines,
        &site.site.id,
        PeriodSpec::days(36_500),
    )
    .with_context(|| format!("building the Eq. 32 progress of {}", site.source.display()))?;
    let records = progress_records(&report);
    let mut wrote = false;
    if let Some(p) = &a.csv {
        let mut buf = Vec::new();
        design::export::progress_csv(&records, &mut buf).context("writing progress CSV")?;
        write_out(
            Some(p),
            &String::from_utf8(buf).context("CSV is not UTF-8")?,
        )?;
        wrote = true;
    }
    if let Some(p) = &a.json {
        write_out(Some(p), &design::export::progress_json(&records))?;
        wrote = true;
    }
    if let Some(out) = &a.ifc_out {
        let Some(ifc) = model.as_ref().and_then(|m| m.ifc_path.clone()) else {
            bail!(
                "--ifc-out: {} has no design.ifc to copy",
                site.source.display()
            );
        };
        let in_model: std::collections::HashSet<&str> = model
            .iter()
            .flat_map(|m| m.elements().iter())
            .filter(|e| matches!(e.source, design::ElementSource::Ifc { .. }))
            .map(|e| e.global_id.as_str())
            .collect();
        let in_ifc: Vec<(String, design::ProgressRecord)> = records
            .iter()
            .filter(|(id, _)| in_model.contains(id.as_str()))
            .cloned()
            .collect();
        design::write_progress_pset(&ifc, out, &in_ifc).with_context(|| {
            format!(
                "writing progress of {} elements into {}",
                in_ifc.len(),
                out.display()
            )
        })?;
        println!(
            "host: wrote SiteVision_Progress for {} elements into {}",
            in_ifc.len(),
            out.display()
        );
        wrote = true;
    }
    if !wrote {
        let mut buf = Vec::new();
        design::export::progress_csv(&records, &mut buf).context("writing progress CSV")?;
        print!("{}", String::from_utf8(buf).context("CSV is not UTF-8")?);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_design_element_becomes_an_eq32_line_keyed_by_its_global_id() {
        let l = line_of(design::Resolved {
            global_id: "2O2Fr$t4X7Zf8NOew3FLOH".into(),
            ifc_type: "IfcFooting".into(),
            name: "F1".into(),
            item: "Concrete C30".into(),
            quantity: 4.5,
            unit: "m3".into(),
            rule: Some(0),
        });
        assert_eq!(l.id, "2O2Fr$t4X7Zf8NOew3FLOH");
        assert_eq!(l.name.as_deref(), Some("F1 (IfcFooting)"));
        assert_eq!(
            (l.item.as_str(), l.quantity, l.unit.as_str()),
            ("Concrete C30", 4.5, "m3")
        );
        assert_eq!(l.design_t, None, "design CO2 is priced from the catalogue");
    }
}
