//! Element-for-element comparison with an independent IFC implementation: IfcOpenShell
//! (PyPI, installed by `scripts/setup`) writes an IFC2x3 model in millimetres and an IFC4
//! model in metres with IfcMapConversion, and dumps with its geometry kernel every element's
//! GlobalId, type, quantities, world-frame vertices and volume. We read the same files and
//! compare; then we write progress psets and read them back with IfcOpenShell.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;

use design::{CrsOrigin, DesignConfig, Model, ModelToSite, ProgressRecord, ProgressSource};
use serde_json::Value;

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/ifc_models.py")
}

/// Runs the IfcOpenShell script; fails naming `scripts/setup` when it is not installed.
fn python(args: &[&str]) {
    let readers = std::env::var("SITE_VISION_PY_READERS").unwrap_or_else(|_| {
        panic!("SITE_VISION_PY_READERS is not set: run `eval \"$(scripts/setup)\"` (installs IfcOpenShell)")
    });
    let out = Command::new("python3")
        .arg(script())
        .args(args)
        .env("PYTHONPATH", &readers)
        .output()
        .expect("python3 must be installed to run the IfcOpenShell checks");
    assert!(
        out.status.success(),
        "ifc_models.py {args:?} failed (IfcOpenShell missing? run scripts/setup): {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn workdir(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn models(name: &str) -> PathBuf {
    let d = workdir(name);
    python(&["write", d.to_str().unwrap()]);
    d
}

fn dump(ifc: &Path) -> Value {
    let out = ifc.with_extension("json");
    python(&["dump", ifc.to_str().unwrap(), out.to_str().unwrap()]);
    serde_json::from_str(&std::fs::read_to_string(out).unwrap()).unwrap()
}

/// Compares every element; returns (max bound error m, max relative volume error).
fn compare(model: &Model, reference: &Value, to_site: impl Fn([f64; 3]) -> [f64; 3]) -> (f64, f64) {
    let refs = reference["elements"].as_object().unwrap();
    let ours: BTreeSet<&str> = model
        .elements()
        .iter()
        .map(|e| e.global_id.as_str())
        .collect();
    let theirs: BTreeSet<&str> = refs.keys().map(String::as_str).collect();
    assert_eq!(ours, theirs, "GlobalId sets differ");
    let (mut max_bound, mut max_vol) = (0.0f64, 0.0f64);
    for e in model.elements() {
        let r = &refs[&e.global_id];
        assert_eq!(e.ifc_type, r["type"].as_str().unwrap(), "{}", e.global_id);
        assert_eq!(e.name, r["name"].as_str().unwrap());
        let rq = r["quantities"].as_object().unwrap();
        assert_eq!(
            e.quantities.len(),
            rq.len(),
            "{} quantities {:?}",
            e.name,
            e.quantities
        );
        for q in &e.quantities {
            let want = rq[&q.name].as_f64().unwrap();
            assert!(
                (q.value - want).abs() <= 1e-12 * want.abs().max(1.0),
                "{} {}: ours {} IfcOpenShell {}",
                e.name,
                q.name,
                q.value,
                want
            );
        }
        let verts: Vec<[f64; 3]> = r["vertices"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| {
                let c: Vec<f64> = p
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap())
                    .collect();
                to_site([c[0], c[1], c[2]])
            })
            .collect();
        let b = e
            .bounds
            .unwrap_or_else(|| panic!("{} has no geometry: {:?}", e.name, e.geometry_note));
        let mut elem_bound = 0.0f64;
        for k in 0..3 {
            let lo = verts.iter().map(|p| p[k]).fold(f64::INFINITY, f64::min);
            let hi = verts.iter().map(|p| p[k]).fold(f64::NEG_INFINITY, f64::max);
            elem_bound = elem_bound
                .max((b.min[k] - lo).abs())
                .max((b.max[k] - hi).abs());
        }
        max_bound = max_bound.max(elem_bound);
        assert!(
            elem_bound <= 1e-3,
            "{}: bounds {:?} differ by {elem_bound} m",
            e.name,
            b
        );
        let want = r["volume"].as_f64().unwrap();
        let got = e.mesh_volume_m3.unwrap();
        let rel = (got - want).abs() / want;
        max_vol = max_vol.max(rel);
        if elem_bound > 1e-6 || rel > 1e-6 {
            eprintln!(
                "  {} ({}): bound error {elem_bound:.2e} m, volume error {:.3} %",
                e.name,
                e.ifc_type,
                rel * 100.0
            );
        }
        assert!(
            rel <= 0.005,
            "{}: volume ours {got} IfcOpenShell {want}",
            e.name
        );
    }
    (max_bound, max_vol)
}

fn find<'a>(m: &'a Model, name: &str) -> &'a design::Element {
    m.elements()
        .iter()
        .find(|e| e.name == name)
        .unwrap_or_else(|| panic!("no element {name}"))
}

#[test]
fn ifc2x3_millimetres_matches_ifcopenshell() {
    let dir = models("ifc2x3");
    let ifc = dir.join("ifc2x3_mm.ifc");
    let reference = dump(&ifc);
    let cfg = DesignConfig {
        ifc: Some(ifc.clone()),
        model_to_site: Some(ModelToSite {
            translation_m: [100.0, 200.0, 5.0],
            yaw_deg: 20.0,
        }),
        ..Default::default()
    };
    let model = Model::load(Path::new("site.toml"), &cfg, &dir).unwrap();
    assert_eq!(model.schema.as_deref(), Some("IFC2X3"));
    let (c, s) = (20f64.to_radians().cos(), 20f64.to_radians().sin());
    let (b, v) = compare(&model, &reference, |p| {
        [
            c * p[0] - s * p[1] + 100.0,
            s * p[0] + c * p[1] + 200.0,
            p[2] + 5.0,
        ]
    });
    eprintln!(
        "IFC2x3 mm: {} elements, max bound error {b:.2e} m, max volume error {:.3} %",
        model.elements().len(),
        v * 100.0
    );
    // Semantics IfcOpenShell's dump does not carry, checked against what the writer set.
    let slab = find(&model, "Ground slab");
    assert_eq!(slab.materials, ["Concrete C30/37", "Screed"]);
    assert_eq!(slab.storey.as_deref(), Some("Ground"));
    assert_eq!(find(&model, "Beam B1").storey.as_deref(), Some("Level 1"));
    let tr = find(&model, "Transformer T1");
    assert_eq!(tr.group.as_deref(), Some("HV bay 1"));
    assert_eq!(tr.materials, ["Steel", "Mineral oil"]);
    // 3000 mm quantity -> 2.75 m column length (mm -> m), the slab's volume prefers NetVolume.
    assert_eq!(find(&model, "Column C1").length_m(), Some(2.75));
    assert_eq!(slab.volume_m3(), Some(9.25));
}

#[test]
fn ifc4_metres_with_map_conversion_matches_ifcopenshell() {
    let dir = models("ifc4");
    let ifc = dir.join("ifc4_m.ifc");
    let reference = dump(&ifc);
    let origin = CrsOrigin {
        easting_m: 500_010.0,
        northing_m: 5_400_020.0,
        height_m: 98.0,
    };
    let cfg = DesignConfig {
        ifc: Some(PathBuf::from("ifc4_m.ifc")), // relative to the site folder
        crs_origin: Some(origin.clone()),
        ..Default::default()
    };
    let model = Model::load(Path::new("site.toml"), &cfg, &dir).unwrap();
    assert!(matches!(
        model.frame,
        design::FrameRule::MapConversion { .. }
    ));
    let mc = &reference["map_conversion"];
    let th = mc["ordinate"]
        .as_f64()
        .unwrap()
        .atan2(mc["abscissa"].as_f64().unwrap());
    let k = mc["scale"].as_f64().unwrap();
    let (e0, n0, h0) = (
        mc["eastings"].as_f64().unwrap(),
        mc["northings"].as_f64().unwrap(),
        mc["height"].as_f64().unwrap(),
    );
    let (b, v) = compare(&model, &reference, |p| {
        [
            k * (th.cos() * p[0] - th.sin() * p[1]) + e0 - origin.easting_m,
            k * (th.sin() * p[0] + th.cos() * p[1]) + n0 - origin.northing_m,
            k * p[2] + h0 - origin.height_m,
        ]
    });
    eprintln!("IFC4 m + IfcMapConversion: {} elements, max bound error {b:.2e} m, max volume error {:.3} %", model.elements().len(), v * 100.0);
    assert_eq!(
        find(&model, "Arrester A1").materials,
        ["Porcelain", "Aluminium"]
    );
    assert_eq!(find(&model, "Arrester A1").weight_kg(), Some(350.0));

    // Without crs_origin the map conversion cannot be used: the error names the field.
    let err = Model::load(
        Path::new("site.toml"),
        &DesignConfig {
            crs_origin: None,
            ..cfg.clone()
        },
        &dir,
    )
    .unwrap_err();
    assert!(err.to_string().contains("design.crs_origin"), "{err}");
    // model_to_site overrides the map conversion.
    let m2 = Model::load(
        Path::new("site.toml"),
        &DesignConfig {
            model_to_site: Some(ModelToSite {
                translation_m: [0.0; 3],
                yaw_deg: 0.0,
            }),
            ..cfg
        },
        &dir,
    )
    .unwrap();
    compare(&m2, &reference, |p| p);
}

#[test]
fn progress_psets_read_back_by_ifcopenshell() {
    let dir = models("psets");
    for name in ["ifc2x3_mm.ifc", "ifc4_m.ifc"] {
        let ifc = dir.join(name);
        let cfg = DesignConfig {
            ifc: Some(ifc.clone()),
            model_to_site: Some(ModelToSite {
                translation_m: [0.0; 3],
                yaw_deg: 0.0,
            }),
            ..Default::default()
        };
        let model = Model::load(Path::new("site.toml"), &cfg, &dir).unwrap();
        let records: Vec<(String, ProgressRecord)> = model
            .elements()
            .iter()
            .take(3)
            .enumerate()
            .map(|(i, e)| {
                (
                    e.global_id.clone(),
                    ProgressRecord {
                        progress: [0.0, 0.5, 1.0][i],
                        source: if i == 1 {
                            ProgressSource::Cameras
                        } else {
                            ProgressSource::Activity
                        },
                        observed_at: format!("2026-03-0{}T12:00:00Z", i + 1),
                        design_quantity: 3.2 + i as f64,
                        built_quantity: (3.2 + i as f64) * [0.0, 0.5, 1.0][i],
                    },
                )
            })
            .collect();
        let out = dir.join(format!("progress_{name}"));
        design::write_progress_pset(&ifc, &out, &records).unwrap();
        let json = out.with_extension("json");
        python(&["psets", out.to_str().unwrap(), json.to_str().unwrap()]);
        let v: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        let psets = v["psets"].as_object().unwrap();
        assert_eq!(psets.len(), records.len(), "{name}: {psets:?}");
        for (gid, r) in &records {
            let p = &psets[gid];
            assert_eq!(p["Progress"].as_f64(), Some(r.progress), "{name} {gid}");
            assert_eq!(p["Source"].as_str(), Some(r.source.label()));
            assert_eq!(p["ObservedAt"].as_str(), Some(r.observed_at.as_str()));
            assert_eq!(p["DesignQuantity"].as_f64(), Some(r.design_quantity));
            assert_eq!(p["BuiltQuantity"].as_f64(), Some(r.built_quantity));
        }
        let errors = v["validation_errors"].as_array().unwrap();
        assert!(
            errors.is_empty(),
            "{name}: IfcOpenShell validation: {errors:?}"
        );
        // The copy still reads with our crate, same elements.
        let again = Model::load(
            Path::new("site.toml"),
            &DesignConfig {
                ifc: Some(out.clone()),
                ..cfg
            },
            &dir,
        )
        .unwrap();
        assert_eq!(again.elements().len(), model.elements().len());
    }
}
