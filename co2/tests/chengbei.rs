//! The shipped Chengbei example end to end through the library: its `[co2]` section and
//! activity CSV read without a refused row (no given-total transport, no diesel booked twice),
//! and its report gives Eq. 26 (five parts, nothing else) and Eq. 32 apart, hand-checked.

use std::path::Path;

use co2::activity::read_csv;
use co2::{Co2Config, Ledger, PeriodSpec, ProgressSource, Report};

fn example(file: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("examples/chengbei")
        .join(file)
}

fn config() -> Co2Config {
    let text = std::fs::read_to_string(example("site.toml")).unwrap();
    let site: toml::Value = toml::from_str(&text).unwrap();
    site["co2"].clone().try_into().unwrap()
}

fn report() -> Report {
    let cfg = config();
    let file = std::fs::File::open(example("activity.csv")).unwrap();
    let rows = read_csv(file, &cfg.resolve().unwrap()).unwrap();
    let mut ledger = Ledger::open_in_memory().unwrap();
    ledger.ingest_csv_rows("chengbei", &rows).unwrap();
    Report::build(
        &ledger,
        &cfg,
        &cfg.design_lines(),
        "chengbei",
        PeriodSpec::days(14),
    )
    .unwrap()
}

#[test]
fn eq26_is_its_five_parts_and_eq32_is_apart() {
    let r = report();
    let b = &r.eq26.total;
    let parts = b.materials_t + b.transport_t + b.labour_t + b.machinery_t + b.energy_t;
    assert!((b.total_t - parts).abs() < 1e-9);
    assert_eq!(r.periods.len(), 20);
    // Eq. 32 with every element built (X_m = X_d):
    //   foundations       42 t (given)
    //   steel-structure   19 t × 2.38 = 45.22 t + 19 t × 180 km × 0.0113e-3 t/t·km = 0.038646 t
    //   control-building  75 m³ × 0.3236 t/m³ = 24.27 t
    //   = 111.528646 t, and it is not part of the Eq. 26 total.
    assert!(
        (r.eq32.total_t - 111.528_646).abs() < 1e-6,
        "{}",
        r.eq32.total_t
    );
    assert!(r
        .eq32
        .elements
        .iter()
        .all(|e| e.fraction == 1.0 && e.progress_source == Some(ProgressSource::Activity)));
    // Progress is a state: X_m of the foundations only grows and ends at 340 m³ (not a sum of
    // 340 m³ of cumulative observations).
    assert!((r.eq32.elements[0].x_m - 340.0).abs() < 1e-9);
    let eq32: Vec<f64> = r.periods.iter().map(|p| p.eq32.cumulative_t).collect();
    assert!(eq32.windows(2).all(|w| w[1] >= w[0] - 1e-12), "{eq32:?}");
    let increments: f64 = r.periods.iter().map(|p| p.eq32.increment_t).sum();
    assert!((increments - r.eq32.total_t).abs() < 1e-9);
    // Diesel comes only from machine hours: energy is electricity alone.
    // Σ electricity rows = 18 930 kWh × 0.581 tCO2/MWh = 10.99833 t.
    assert!((b.energy_t - 10.998_33).abs() < 1e-9, "{}", b.energy_t);
    assert_eq!(r.eq26.diesel_source, "machinery");
}
