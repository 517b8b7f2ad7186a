//! Tests without Python: plain TOML elements, mapping rules (strict and lenient), the
//! summary, exports, and malformed/truncated STEP input over the checked-in IFC fixtures
//! (written once by `ifc_models.py write`).

use std::path::Path;

use design::{export, step, summary, DesignConfig, DesignError, Model};
use rand::{Rng, SeedableRng};

fn data() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data"))
}

const SECTION: &str = r#"
ifc = "substation_ifc2x3_mm.ifc"
model_to_site = { translation_m = [0.0, 0.0, 0.0], yaw_deg = 0.0 }

[[elements]]
id = "foundations"
type = "IfcFooting"
name = "Foundations"
item = "Concrete C30"
quantity = 340.0
unit = "m3"
min_in_site_m = [0.0, 0.0, -2.5]
max_in_site_m = [60.0, 40.0, 0.0]

[[elements]]
id = "fence"
item = "Hot rolled carbon steel wire rod"
quantity = 1.5
unit = "t"
footprint_m = [[0.0, 0.0], [4.0, 0.0], [4.0, 3.0]]
z_min_m = 0.0
z_max_m = 2.0

[[map]]
ifc_type = "IfcFooting"
material = "*c30*"
item = "Concrete C30"
quantity = "volume"

[[map]]
ifc_type = "IfcWall"
item = "Brick"
quantity = "area"

[[map]]
ifc_type = "IfcBeam"
item = "Hot rolled carbon steel beam"
quantity = "weight"

[[map]]
ifc_type = "IfcColumn"
item = "Concrete C30"
quantity = "volume"

[[map]]
name = "Transformer*"
item = "Transformer"
quantity = "count"

[[map]]
ifc_type = "IfcFlowTerminal"
item = "Cabinet steel"
quantity = "weight"
"#;

fn load(section: &str) -> Result<Model, DesignError> {
    let cfg: DesignConfig = toml::from_str(section).unwrap();
    Model::load(Path::new("site.toml"), &cfg, data())
}

#[test]
fn plain_elements_mapping_and_summary() {
    let model = load(SECTION).unwrap();
    // 10 IFC elements? No: the IFC2x3 fixture has 9, plus 2 plain ones.
    assert_eq!(model.elements().len(), 11);
    let f = model.element("foundations").unwrap();
    // Box 60 x 40 x 2.5 = 6000 m3.
    assert!((f.mesh_volume_m3.unwrap() - 6000.0).abs() < 1e-9);
    let fence = model.element("fence").unwrap();
    // Triangle footprint 4 x 3 / 2 = 6 m2, 2 m high -> 12 m3.
    assert!((fence.mesh_volume_m3.unwrap() - 12.0).abs() < 1e-9);
    assert_eq!(fence.ifc_type, "IfcBuildingElementProxy");

    let (resolved, unmapped) = model.mapping.resolve_lenient(&model);
    // The slab has no rule; the cabinet's rule wants a weight it lacks: both listed.
    let mut names: Vec<&str> = unmapped.iter().map(|u| u.name.as_str()).collect();
    names.sort();
    assert_eq!(names, ["Cabinet K1", "Ground slab"]);
    assert!(unmapped.iter().any(|u| u.reason.contains("Weight")));
    let err = model.mapping.resolve(&model).unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("2 unmapped") && msg.contains("Ground slab") && msg.contains("IfcSlab"),
        "{msg}"
    );

    let beam = resolved.iter().find(|r| r.name == "Beam B1").unwrap();
    // NetWeight 7065 kg -> 7.065 t.
    assert_eq!((beam.quantity, beam.unit.as_str()), (7.065, "t"));
    let wall = resolved.iter().find(|r| r.name == "Wall W1").unwrap();
    assert_eq!(
        (wall.quantity, wall.unit.as_str(), wall.rule),
        (11.25, "m2", Some(1))
    );
    let tr = resolved
        .iter()
        .find(|r| r.name == "Transformer T1")
        .unwrap();
    assert_eq!((tr.quantity, tr.unit.as_str()), (1.0, "piece"));

    let s = summary(&model);
    assert_eq!(s.elements, 11);
    assert_eq!(s.by_type["IfcFooting"], 3);
    assert_eq!(s.unmapped.len(), 2);
    // Concrete C30 m3: plain 340 + footings 2 x 3.2 + columns 2 x 0.3456 = 347.0912.
    let c30 = &s.by_item["Concrete C30 [m3]"];
    assert_eq!(c30.elements, 5);
    assert!((c30.quantity - 347.0912).abs() < 1e-9, "{}", c30.quantity);

    let mut csv = Vec::new();
    export::elements_csv(&model, &mut csv).unwrap();
    let csv = String::from_utf8(csv).unwrap();
    assert_eq!(csv.lines().count(), 12);
    let json: serde_json::Value = serde_json::from_str(&export::elements_json(&model)).unwrap();
    assert_eq!(json["foundations"]["ifc_type"], "IfcFooting");
}

#[test]
fn config_errors_name_the_field() {
    let err = load("[[elements]]\nid = \"a\"\nitem = \"x\"\nquantity = 1.0\nunit = \"m3\"\nmin_in_site_m = [0.0, 0.0, 0.0]\nmax_in_site_m = [1.0, 1.0, -1.0]\n").unwrap_err();
    assert!(
        err.to_string().contains("design.elements[0].max_in_site_m"),
        "{err}"
    );
    let err = load("[[elements]]\nid = \"a\"\nitem = \"x\"\nquantity = 1.0\nunit = \"m3\"\n[[elements]]\nid = \"a\"\nitem = \"x\"\nquantity = 1.0\nunit = \"m3\"\n").unwrap_err();
    assert!(err.to_string().contains("design.elements[1].id"), "{err}");
    let err = load("ifc = \"missing.ifc\"\n").unwrap_err();
    assert!(
        matches!(err, DesignError::Io { .. }) && err.to_string().contains("missing.ifc"),
        "{err}"
    );
}

#[test]
fn conversion_based_units() {
    let base = std::fs::read_to_string(data().join("substation_ifc4_m.ifc")).unwrap();
    // Length unit replaced by a foot defined through its conversion factor 0.3048 m.
    let line = base
        .lines()
        .find(|l| l.contains("IFCSIUNIT(*,.LENGTHUNIT."))
        .unwrap()
        .to_string();
    let id = line.split('=').next().unwrap();
    let foot = format!("{id}=IFCCONVERSIONBASEDUNIT(#999001,.LENGTHUNIT.,'FOOT',#999002);\n#999001=IFCDIMENSIONALEXPONENTS(1,0,0,0,0,0,0);\n#999002=IFCMEASUREWITHUNIT(IFCLENGTHMEASURE(0.3048),#999003);\n#999003=IFCSIUNIT(*,.LENGTHUNIT.,$,.METRE.);");
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR"));
    std::fs::write(dir.join("feet.ifc"), base.replace(&line, &foot)).unwrap();
    let cfg = DesignConfig {
        ifc: Some("feet.ifc".into()),
        model_to_site: Some(design::ModelToSite {
            translation_m: [0.0; 3],
            yaw_deg: 0.0,
        }),
        ..Default::default()
    };
    let m = Model::load(Path::new("site.toml"), &cfg, dir).unwrap();
    let metres = Model::load(
        Path::new("site.toml"),
        &DesignConfig {
            ifc: Some(data().join("substation_ifc4_m.ifc")),
            ..cfg.clone()
        },
        dir,
    )
    .unwrap();
    // Every coordinate scales by 0.3048, volumes by 0.3048^3.
    for (a, b) in m.elements().iter().zip(metres.elements()) {
        let (ba, bb) = (a.bounds.unwrap(), b.bounds.unwrap());
        for k in 0..3 {
            assert!((ba.max[k] - 0.3048 * bb.max[k]).abs() < 1e-9);
        }
        let r = a.mesh_volume_m3.unwrap() / b.mesh_volume_m3.unwrap();
        assert!((r - 0.3048f64.powi(3)).abs() < 1e-9);
    }
    // A conversion-based unit without a usable factor is an error naming it.
    let bad = format!("{id}=IFCCONVERSIONBASEDUNIT(#999001,.LENGTHUNIT.,'CUBIT',$);\n#999001=IFCDIMENSIONALEXPONENTS(1,0,0,0,0,0,0);");
    std::fs::write(dir.join("cubit.ifc"), base.replace(&line, &bad)).unwrap();
    let err = Model::load(
        Path::new("site.toml"),
        &DesignConfig {
            ifc: Some("cubit.ifc".into()),
            ..cfg
        },
        dir,
    )
    .unwrap_err();
    assert!(err.to_string().contains("CUBIT"), "{err}");
}

#[test]
fn truncated_and_flipped_step_never_panics() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    for name in ["substation_ifc2x3_mm.ifc", "substation_ifc4_m.ifc"] {
        let bytes = std::fs::read(data().join(name)).unwrap();
        let full = step::parse(&bytes).unwrap();
        let (mut errors, mut runs) = (0, 0);
        for _ in 0..300 {
            let cut = rng.random_range(0..full.data_end);
            runs += 1;
            // Any cut before the DATA section's end is an error, never a panic.
            match step::parse(&bytes[..cut]) {
                Err(_) => errors += 1,
                Ok(_) => panic!("{name}: truncation at {cut} parsed"),
            }
        }
        assert_eq!(errors, runs);
        for _ in 0..300 {
            let mut b = bytes.clone();
            for _ in 0..rng.random_range(1..4) {
                let i = rng.random_range(0..b.len());
                b[i] = rng.random();
            }
            // Parse and interpret: either result is fine, a panic is not.
            if let Ok(f) = step::parse(&b) {
                let _ = design::ifc::read(&f);
            }
        }
    }
}

/// A `skip = true` rule leaves elements out on purpose, and a rule without a quantity is a
/// config error naming it.
#[test]
fn skip_rules_leave_elements_out_and_incomplete_rules_are_named() {
    let dir = std::env::temp_dir().join(format!("design-skip-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let model =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/substation_ifc4_m.ifc");
    let base = |rules: &str| -> Result<design::Model, design::DesignError> {
        let cfg: design::DesignConfig = toml::from_str(&format!(
            "ifc = {:?}\ncrs_origin = {{ easting_m = 500000.0, northing_m = 5400000.0, height_m = 100.0 }}\n{rules}",
            model.display().to_string()
        ))
        .unwrap();
        design::Model::load(&dir.join("site.toml"), &cfg, &dir)
    };
    let m = base("[[map]]\nname = \"Cable*\"\nskip = true\n[[map]]\nname = \"*\"\nitem = \"X\"\nquantity = \"count\"\n").unwrap();
    let s = design::summary(&m);
    assert_eq!(s.skipped, 1);
    assert!(s.unmapped.is_empty(), "{:?}", s.unmapped);
    let (lines, _) = m.mapping.resolve_lenient(&m);
    assert_eq!(lines.len(), 9, "the cable tray is left out");
    let e = base("[[map]]\nname = \"*\"\nitem = \"X\"\n").unwrap_err();
    assert!(e.to_string().contains("design.map[0].quantity"), "{e}");
}
