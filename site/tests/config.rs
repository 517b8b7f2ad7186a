//! The site loader against the commented example and against broken files: every error must
//! name the file and the field, and say what was expected.

use std::path::{Path, PathBuf};

use site::{LinkConfig, SiteConfig, SiteError};

fn here(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)
}

#[test]
fn example_parses_with_every_section() {
    let site = SiteConfig::load(here("site.example.toml")).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(site.site.id, "substation-nord-2026");
    assert_eq!(site.devices.len(), 3);
    let north = site.device(1).unwrap();
    assert_eq!(north.name, "box-north");
    assert_eq!(
        north.link,
        LinkConfig::Tcp {
            addr: "10.20.0.2:7700".into()
        }
    );
    assert_eq!(north.rgb_camera().width, 1920);
    assert_eq!(
        north.rgb_camera().dist.to_array(),
        [-0.12, 0.03, 0.0, 0.0, 0.0]
    );
    // The IR camera came from the calibration file (its [quality] table is ignored).
    let ir = north.ir_camera();
    assert_eq!(
        (ir.width, ir.height, ir.k.fx, ir.k.cy),
        (640, 512, 612.5, 254.9)
    );
    assert!(north
        .ir
        .calibration_file
        .as_ref()
        .unwrap()
        .ends_with("box-north-ir.toml"));
    assert_eq!(north.edge.classes[0], "worker");
    let east = site.device_by_name("box-east").unwrap();
    assert_eq!(
        east.link,
        LinkConfig::Serial {
            path: "/dev/ttyUSB0".into(),
            baud: 115_200
        }
    );
    let crane = site.device(3).unwrap();
    assert!(crane.is_moving() && crane.site_from_rgb().is_none());
    assert!(crane.rgb.to_calibration().site_from_camera.is_none());
    assert_eq!(site.zones.len(), 2);
    assert_eq!(site.co2.machinery[0].fuel_rate_l_per_h, 18.0);
    assert!(site
        .keys
        .registry_file
        .as_ref()
        .unwrap()
        .ends_with("keys/registry.toml"));
    let hello = north.hello("edge 0.1.0", 5);
    assert_eq!(
        (hello.device, hello.classes.len(), hello.ir.width),
        (1, 4, 640)
    );
    assert!(hello.rgb.site_from_camera.is_some());
}

#[test]
fn example_poses_follow_the_geometry_convention() {
    let site = SiteConfig::load(here("site.example.toml")).unwrap();
    // box-north at (0, -20, 6) looks north, 15° down: its optical axis (camera +z) in the
    // site frame is (0, cos 15°, -sin 15°).
    let pose = site.device(1).unwrap().site_from_rgb().unwrap();
    let axis = pose.rotation * geometry::nalgebra::Vector3::z();
    let (s, c) = 15f64.to_radians().sin_cos();
    assert!(
        (axis - geometry::nalgebra::Vector3::new(0.0, c, -s)).norm() < 1e-9,
        "{axis}"
    );
    assert!(
        (pose.translation.vector - geometry::nalgebra::Vector3::new(0.0, -20.0, 6.0)).norm()
            < 1e-12
    );
    let cal = site.device(1).unwrap().rgb.to_calibration();
    let wire = cal.site_from_camera.unwrap();
    assert_eq!(wire.translation_m, [0.0, -20.0, 6.0]);
    let q = pose.rotation.quaternion();
    assert_eq!(wire.rotation_wxyz, [q.w, q.i, q.j, q.k]);
    // box-east looks west.
    let east = site.device(2).unwrap().site_from_rgb().unwrap();
    let axis = east.rotation * geometry::nalgebra::Vector3::z();
    assert!(axis.x < -0.9, "{axis}");
}

/// Loads a broken file and returns its error text, asserting it names the file and `field`.
fn broken(name: &str, field: &str) -> String {
    let path = here(&format!("tests/broken/{name}"));
    let err = match SiteConfig::load(&path) {
        Ok(_) => panic!("{name} should not load"),
        Err(e) => e,
    };
    let text = err.to_string();
    assert!(
        text.contains(name),
        "error does not name the file {name}: {text}"
    );
    assert_eq!(err.field(), Some(field), "wrong field in: {text}");
    assert!(
        text.contains(&format!("`{field}`")),
        "error does not name the field {field}: {text}"
    );
    text
}

#[test]
fn wrong_type_names_the_field_and_the_expected_type() {
    let text = broken("wrong_type.toml", "devices[1].rgb.fx");
    assert!(text.contains("expected f64"), "{text}");
}

#[test]
fn unknown_field_is_rejected_with_the_allowed_ones() {
    let text = broken("unknown_field.toml", "devices[1].ir.zoom");
    assert!(text.contains("unknown field `zoom`"), "{text}");
    assert!(
        text.contains("calibration_file"),
        "should list the expected fields: {text}"
    );
}

#[test]
fn a_shared_key_hex_is_refused_with_what_to_do() {
    let text = broken("bad_key_hex.toml", "devices[1].key_hex");
    assert!(text.contains("host keys enrol"), "{text}");
}

#[test]
fn missing_intrinsic_names_it() {
    let text = broken("missing_field.toml", "devices[0].rgb.cy");
    assert!(
        text.contains("missing") && text.contains("calibration_file"),
        "{text}"
    );
}

#[test]
fn duplicate_id_and_name_are_rejected() {
    let text = broken("duplicate_id.toml", "devices[1].id");
    assert!(text.contains("duplicate device id 1"), "{text}");
    let text = broken("duplicate_name.toml", "devices[1].name");
    assert!(text.contains("duplicate device name"), "{text}");
}

#[test]
fn non_positive_focal_length_is_rejected() {
    let text = broken("negative_focal.toml", "devices[1].rgb.fx");
    assert!(text.contains("focal length > 0"), "{text}");
}

#[test]
fn calibration_file_problems_name_that_file() {
    let text = broken("calibration_missing.toml", "devices[0].ir.calibration_file");
    assert!(text.contains("missing.toml"), "{text}");
    // An extra key in the [intrinsics] table: the error is about the calibration file.
    let err = SiteConfig::load(here("tests/broken/calibration_extra_key.toml")).unwrap_err();
    let text = err.to_string();
    assert!(
        text.contains("bad-intrinsics.toml") && text.contains("intrinsics.k4"),
        "{text}"
    );
}

#[test]
fn syntax_error_and_missing_file_are_reported() {
    let err = SiteConfig::from_str("[site\nid = 1", "inline.toml").unwrap_err();
    assert!(matches!(err, SiteError::Parse { .. }));
    assert!(err.to_string().starts_with("inline.toml: "), "{err}");
    let err = SiteConfig::load(here("tests/broken/does-not-exist.toml")).unwrap_err();
    assert!(matches!(err, SiteError::Read { .. }), "{err}");
    // A missing required table names it.
    let err = SiteConfig::from_str("[host]\n", "nosite.toml").unwrap_err();
    assert!(err.to_string().contains("site"), "{err}");
}

#[test]
fn link_needs_exactly_one_transport() {
    let text = std::fs::read_to_string(here("tests/broken/wrong_type.toml")).unwrap();
    let fixed = text.replace("fx = \"wide\"", "fx = 1400.0");
    let both = fixed.replacen(
        "link = { tcp = \"127.0.0.1:7700\" }",
        "link = { tcp = \"127.0.0.1:7700\", serial = \"/dev/ttyS0\" }",
        1,
    );
    let err =
        SiteConfig::from_str_in(&both, Path::new("both.toml"), &here("tests/broken")).unwrap_err();
    assert_eq!(err.field(), Some("devices[0].link"), "{err}");
    let ok = SiteConfig::from_str_in(&fixed, Path::new("ok.toml"), &here("tests/broken")).unwrap();
    assert_eq!(ok.devices.len(), 2);
}
