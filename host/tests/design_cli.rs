//! `host design …` and the design model in `host co2 report`, end to end on the IFC4 test model
//! IfcOpenShell wrote (`design/tests/data/substation_ifc4_m.ifc`: two footings, a slab, two
//! columns, a beam, a wall, a transformer proxy, an arrester and a cable tray): the summary
//! with hand-computed design CO2, strict mapping errors naming the element, Eq. 32 from
//! progress rows keyed by GlobalId beside an unchanged Eq. 26, and progress written back into
//! a copy of the IFC that our reader loads again.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

fn host() -> Command {
    Command::new(env!("CARGO_BIN_EXE_host"))
}

fn model() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../design/tests/data/substation_ifc4_m.ifc")
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("host-design-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn output(cmd: &mut Command) -> (bool, String, String) {
    let out = cmd.output().expect("run host");
    (
        out.status.success(),
        String::from_utf8(out.stdout).unwrap(),
        String::from_utf8(out.stderr).unwrap(),
    )
}

fn run_ok(cmd: &mut Command) -> String {
    let (ok, stdout, stderr) = output(cmd);
    assert!(ok, "host failed: {stderr}");
    stdout
}

const RULES: &str = r#"
[[design.map]]
ifc_type = "IfcFooting"
item = "Concrete C30"
quantity = "volume"

[[design.map]]
ifc_type = "IfcSlab"
item = "Concrete C30"
quantity = "volume"

[[design.map]]
ifc_type = "IfcColumn"
item = "Concrete C30"
quantity = "volume"

[[design.map]]
ifc_type = "IfcBeam"
item = "Hot rolled carbon steel beam"
quantity = "weight"

[[design.map]]
ifc_type = "IfcWall"
material = "*brick*"
item = "Solid brick"
quantity = "volume"

[[design.map]]
name = "Transformer*"
item = "Silicon steel sheet"
quantity = "weight"

[[design.map]]
name = "Arrester*"
item = "Q235 steel"
quantity = "weight"
"#;

/// The cable tray's rule and the site factor it needs (galvanised steel tray by volume: a
/// site figure, not S0's).
const TRAY: &str = r#"
[[design.map]]
ifc_type = "IfcCableCarrierSegment"
item = "Cable tray (site)"
quantity = "volume"

[[co2.factors]]
category = "Building material"
item = "Cable tray (site)"
factor = 20000
unit = "kgCO2e/m3"
"#;

/// A site file next to a copy of the model (`ifc` is relative to the site file).
fn site(dir: &Path, extra: &str) -> PathBuf {
    std::fs::copy(model(), dir.join("model.ifc")).unwrap();
    let text = format!(
        r#"
[site]
id = "design-test"
name = "design test"
origin_lat_deg = 47.0
origin_lon_deg = 8.0
origin_alt_m = 400.0

[co2]
baseline_t = 250.0

[design]
ifc = "model.ifc"
crs_origin = {{ easting_m = 500000.0, northing_m = 5400000.0, height_m = 100.0 }}
{RULES}
{extra}
"#
    );
    let path = dir.join("site.toml");
    std::fs::write(&path, text).unwrap();
    path
}

const F1: &str = "2_HZAft6P6avX9ic6A39$R";
const BEAM: &str = "1CDSsauGb8v9N5nBmBYe_5";
const TRAY_ID: &str = "2t$ea8L9L5rwdYXVmDz3Th";

#[test]
fn summary_prices_every_mapped_element_and_lists_the_unmapped() {
    let dir = scratch("summary");
    let site = site(&dir, "");
    let text = run_ok(host().args(["design", "summary", "--site"]).arg(&site));
    println!("{text}");
    assert!(text.contains("10 elements"), "{text}");
    assert!(
        text.contains("unmapped (1)") && text.contains(TRAY_ID),
        "{text}"
    );
    let json: Value = serde_json::from_str(&run_ok(
        host()
            .args(["design", "summary", "--json", "--site"])
            .arg(&site),
    ))
    .unwrap();
    assert_eq!(json["elements"].as_array().unwrap().len(), 9);
    assert_eq!(json["by_type"]["IfcFooting"], 2);
    assert_eq!(json["by_type"]["IfcColumn"], 2);
    // Hand-computed design CO2 (S0 Table 1 factors, Qto quantities of the file), tCO2e:
    //   footings 2 × 3.2 m3 × 175 kg/m3 = 1.12; slab 9.25 m3 (Net) × 175 = 1.61875;
    //   columns 2 × 0.3456 × 175 = 0.12096; beam 7.065 t × 2380 kg/t = 16.8147;
    //   wall 2.25 m3 × 323.6 = 0.7281; transformer 42 000 kg × 4 kg/kg = 168.0;
    //   arrester 350 kg (GrossWeight) × 3.003 = 1.05105  → 189.45356
    let total = json["design_total_t"].as_f64().unwrap();
    assert!((total - 189.45356).abs() < 1e-6, "design total {total}");
    let f1 = json["elements"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["id"] == F1)
        .expect("footing F1 priced");
    assert!((f1["design_t"].as_f64().unwrap() - 0.56).abs() < 1e-9);
}

#[test]
fn the_co2_report_refuses_an_unmapped_element_by_name() {
    let dir = scratch("strict");
    let site = site(&dir, "");
    let csv = dir.join("activity.csv");
    std::fs::write(
        &csv,
        "time,kind,item,quantity,unit,distance_km,mode,segment\n",
    )
    .unwrap();
    let (ok, _, stderr) = output(
        host()
            .args(["co2", "report", "--json", "--period-days", "7", "--site"])
            .arg(&site)
            .arg("--activity")
            .arg(&csv),
    );
    assert!(!ok, "an unmapped element must stop the report");
    assert!(
        stderr.contains(TRAY_ID) && stderr.contains("Cable tray"),
        "the error names the element: {stderr}"
    );
}

#[test]
fn progress_by_global_id_gives_eq32_beside_eq26_and_goes_back_into_the_ifc() {
    let dir = scratch("progress");
    let site = site(&dir, TRAY);
    let csv = dir.join("activity.csv");
    // F1 fully built, the beam half (3.5325 of 7.065 t), and one material delivery.
    std::fs::write(
        &csv,
        format!(
            "time,kind,item,quantity,unit,distance_km,mode,segment\n\
             2026-12-01T09:00:00Z,material,Concrete C30,3.2,m3,,,\n\
             2026-12-02T09:00:00Z,progress,,3.2,m3,,,{F1}\n\
             2026-12-03T09:00:00Z,progress,,3.5325,t,,,{BEAM}\n"
        ),
    )
    .unwrap();
    let report: Value = serde_json::from_str(&run_ok(
        host()
            .args(["co2", "report", "--json", "--period-days", "7", "--site"])
            .arg(&site)
            .arg("--activity")
            .arg(&csv),
    ))
    .unwrap();
    // Eq. 26: only the delivery, 3.2 m3 × 175 kg/m3 = 0.56 t; its parts sum to it.
    let eq26 = &report["eq26"];
    let total26 = eq26["total_t"].as_f64().unwrap();
    assert!((total26 - 0.56).abs() < 1e-9, "{eq26}");
    // Eq. 32: F1 0.56 × 1 + beam 16.8147 × 0.5 = 8.96735 t, reported apart.
    let eq32 = &report["eq32"];
    let total32 = eq32["total_t"].as_f64().unwrap();
    assert!((total32 - 8.96735).abs() < 1e-6, "{eq32}");
    let beam = eq32["elements"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["id"] == BEAM)
        .unwrap();
    assert!((beam["fraction"].as_f64().unwrap() - 0.5).abs() < 1e-9);
    assert_eq!(beam["progress_source"], "activity");

    let out_ifc = dir.join("progress.ifc");
    let out_json = dir.join("progress.json");
    let said = run_ok(
        host()
            .args(["design", "progress", "--site"])
            .arg(&site)
            .arg("--activity")
            .arg(&csv)
            .arg("--json")
            .arg(&out_json)
            .arg("--ifc-out")
            .arg(&out_ifc),
    );
    // Only the two observed elements get a property set (no claim of 0 % for the rest).
    assert!(said.contains("for 2 elements"), "{said}");
    let progress: Value =
        serde_json::from_str(&std::fs::read_to_string(&out_json).unwrap()).unwrap();
    println!("{progress}");
    let text = std::fs::read_to_string(&out_ifc).unwrap();
    assert_eq!(text.matches("'SiteVision_Progress'").count(), 2);
    // The copy is still a model our reader loads, element for element.
    let again = design::Model::load(
        &dir.join("site.toml"),
        &design::DesignConfig {
            ifc: Some(out_ifc.clone()),
            crs_origin: Some(design::CrsOrigin {
                easting_m: 500000.0,
                northing_m: 5400000.0,
                height_m: 100.0,
            }),
            ..Default::default()
        },
        &dir,
    )
    .expect("the copy with progress loads");
    assert_eq!(again.elements().len(), 10);
}
