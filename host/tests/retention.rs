//! Retention on schedule with an injected clock: old track history and alert rows are
//! deleted from a real SQLite file, recordings whose end time (file modification time) is past
//! the limit are deleted from the recording folder, the file being written never is, and
//! nothing runs before it is due.

use host::retention::{RecordingDir, Retention, RetentionPolicy};
use host::snapshot::{Alert, AlertKind, ObjectKind, TrackView};
use host::store::{Deleted, Store};
use protocol::time::Clock;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

#[derive(Debug)]
struct ManualClock(AtomicU64);

impl Clock for ManualClock {
    fn now_us(&self) -> u64 {
        self.0.load(Ordering::SeqCst)
    }
}

const H: u64 = 3_600_000_000;
const MIN: u64 = 60_000_000;

fn track(id: u64, time_us: u64) -> TrackView {
    TrackView {
        id,
        class: "worker".into(),
        kind: ObjectKind::Worker,
        position_m: [1.0, 2.0, 0.0],
        velocity_m_per_s: [0.0; 3],
        position_cov_m2: [[0.0; 3]; 3],
        first_seen_us: time_us,
        last_seen_us: time_us,
        hits: 3,
        confirmed: true,
        views: 2,
        lost: false,
        operating: None,
    }
}

fn alert(key: &str, time_us: u64) -> Alert {
    Alert {
        id: 1,
        time_us,
        kind: AlertKind::DangerZone,
        key: key.into(),
        message: "worker in danger zone".into(),
        device: None,
        track_id: Some(1),
        position_m: Some([1.0, 2.0, 0.0]),
        temperature_c: None,
    }
}

fn us_to_system(t: u64) -> SystemTime {
    UNIX_EPOCH + Duration::from_micros(t)
}

fn old_recording(dir: &std::path::Path, name: &str, ended_us: u64) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, b"not really mcap").unwrap();
    let f = std::fs::File::options().write(true).open(&p).unwrap();
    f.set_modified(us_to_system(ended_us)).unwrap();
    p
}

#[test]
fn retention_deletes_old_rows_and_recordings_on_schedule() {
    let dir = std::env::temp_dir().join(format!("sv-retention-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let db = dir.join("host.db");
    let recdir = dir.join("rec");
    // The clock starts at the machine's now, so file times and row times share one axis.
    let t0 = host::retention::system_time_us(SystemTime::now());
    let clock = Arc::new(ManualClock(AtomicU64::new(t0)));

    let policy = RetentionPolicy::from_settings(
        &site::zones::RetentionSettings::default(),
        std::path::Path::new("site.toml"),
    )
    .unwrap();
    assert_eq!(policy.track_history, Duration::from_secs(168 * 3600));
    assert_eq!(policy.alerts, Duration::from_secs(720 * 3600));
    assert_eq!(policy.recordings, Duration::from_secs(72 * 3600));

    {
        let mut s = Store::open(Some(&db), "site-a").unwrap();
        // History: 200 h old (goes), 100 h old (stays), 1 s old (stays).
        let tracks = [
            track(1, t0 - 200 * H),
            track(1, t0 - 100 * H),
            track(2, t0 - 1_000_000),
        ];
        // Alerts: 800 h old (goes), 200 h old (stays: alerts live 30 days).
        let alerts = [alert("a", t0 - 800 * H), alert("b", t0 - 200 * H)];
        s.write_batch(&tracks, &[], &alerts).unwrap();
    }
    let rd = RecordingDir::create(&recdir, (47.0, 8.0, 400.0), t0).unwrap();
    let first_file = rd.recorder.path().unwrap();
    let name = host::record::recording_file_name;
    let gone = old_recording(&recdir, &name(t0 - 101 * H), t0 - 100 * H);
    let kept = old_recording(&recdir, &name(t0 - 11 * H), t0 - 10 * H);
    let other = old_recording(&recdir, "notes.txt", t0 - 1000 * H);
    // Someone else's files in the folder: old *.mcap not named as the host names them.
    let foreign = [
        old_recording(&recdir, "survey-2025.mcap", t0 - 1000 * H),
        old_recording(&recdir, "host-old.mcap", t0 - 1000 * H),
        old_recording(&recdir, "host-20250101T000000Z.mcap.bak", t0 - 1000 * H),
    ];

    let retention = Retention::new(policy, Some(db.clone()), "site-a", Some(rd), clock.clone());
    // First tick: nothing ran yet, so it runs.
    let r = retention
        .tick()
        .unwrap()
        .expect("the first tick runs a pass");
    assert_eq!(
        r.deleted,
        Deleted {
            track_history: 1,
            alerts: 1
        }
    );
    assert_eq!(r.recordings_deleted, vec![gone.clone()]);
    assert!(!gone.exists() && kept.exists() && other.exists() && first_file.exists());

    // 5 min later: not due (check_period 10 min).
    clock.0.fetch_add(5 * MIN, Ordering::SeqCst);
    assert_eq!(retention.tick().unwrap(), None);

    // 10 min after the first pass the 100 h old row is still young enough; 69 h later it is
    // 169 h old and goes, as does the recording that ended 10 h before t0 (now 79 h).
    clock.0.fetch_add(5 * MIN, Ordering::SeqCst);
    let r = retention.tick().unwrap().expect("due after check_period");
    assert_eq!(r.deleted, Deleted::default());
    assert!(r.recordings_deleted.is_empty());
    // The rotation period (60 min) passed meanwhile: a new file is being written, the first
    // one finished.
    clock.0.store(t0 + 69 * H, Ordering::SeqCst);
    let r = retention.tick().unwrap().expect("due");
    assert_eq!(r.deleted.track_history, 1, "{r:?}");
    assert_eq!(r.deleted.alerts, 0);
    assert_eq!(r.recordings_deleted, vec![kept.clone()]);
    let current = retention_current(&recdir, &first_file);
    assert!(
        first_file.exists(),
        "a finished file 69 h old is kept (limit 72 h)"
    );

    // 80 h: the first file (ended at real now ≈ t0) is past 72 h and goes; the file being
    // written has an old modification time too, but it is never deleted.
    clock.0.store(t0 + 80 * H, Ordering::SeqCst);
    let r = retention.run_now().unwrap();
    assert_eq!(r.recordings_deleted, vec![first_file.clone()]);
    assert!(current.exists(), "the file being written is never deleted");
    assert!(other.exists(), "only *.mcap files are recordings");
    for f in &foreign {
        assert!(f.exists(), "{} is not the host's: kept", f.display());
    }
    let s = Store::open(Some(&db), "site-a").unwrap();
    assert_eq!(
        s.count("track_history").unwrap(),
        1,
        "the 1 s old row stays"
    );
    assert_eq!(s.count("alerts").unwrap(), 1);
    assert_eq!(retention.last().unwrap().time_us, t0 + 80 * H);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The `.mcap` file in `dir` other than `first` (the rotated-in current file).
fn retention_current(dir: &std::path::Path, first: &std::path::Path) -> PathBuf {
    let files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(host::record::is_recording_file_name)
                && p != first
        })
        .collect();
    assert_eq!(files.len(), 1, "one rotated-in file: {files:?}");
    files[0].clone()
}

/// A rotation that fails (the recording folder is gone) does not stop the deletion pass: the
/// old rows go and the pass reports the rotation error separately.
#[test]
fn a_failed_rotation_does_not_skip_deletion() {
    let dir = std::env::temp_dir().join(format!("sv-retention-rot-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let db = dir.join("host.db");
    let recdir = dir.join("rec");
    let t0 = host::retention::system_time_us(SystemTime::now());
    let clock = Arc::new(ManualClock(AtomicU64::new(t0)));
    let policy = RetentionPolicy::from_settings(
        &site::zones::RetentionSettings::default(),
        std::path::Path::new("site.toml"),
    )
    .unwrap();
    {
        let mut s = Store::open(Some(&db), "site-a").unwrap();
        s.write_batch(&[track(1, t0 - 200 * H)], &[], &[]).unwrap();
    }
    let rd = RecordingDir::create(&recdir, (47.0, 8.0, 400.0), t0).unwrap();
    let retention = Retention::new(policy, Some(db.clone()), "site-a", Some(rd), clock.clone());
    // The folder disappears (unmounted disk); the rotation is due at the same tick.
    std::fs::remove_dir_all(&recdir).unwrap();
    clock.0.store(t0 + 2 * H, Ordering::SeqCst);
    let r = retention
        .tick()
        .expect("deletion ran despite the rotation error")
        .expect("the first tick runs a pass");
    assert_eq!(r.deleted.track_history, 1, "{r:?}");
    let why = r.rotation_error.expect("the rotation error is reported");
    assert!(why.contains("rec"), "{why}");
    assert!(retention.last().unwrap().rotation_error.is_some());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_settings_name_the_file_and_field() {
    let s = site::zones::RetentionSettings {
        alerts_h: 0.0,
        ..Default::default()
    };
    let e = RetentionPolicy::from_settings(&s, std::path::Path::new("/srv/site.toml"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("/srv/site.toml") && e.contains("alerts_h"),
        "{e}"
    );
}

/// `host run --db … --record-dir …`: the schedule runs at start, so rows stored long ago are
/// gone within seconds, young ones stay, and the first recording file is being written.
#[test]
fn host_run_deletes_old_rows_at_start() {
    use std::io::Read;
    let dir = std::env::temp_dir().join(format!("sv-retention-run-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let site = dir.join("site.toml");
    std::fs::write(
        &site,
        "[site]\nid = \"run-site\"\norigin_lat_deg = 47.0\norigin_lon_deg = 8.0\n\
         [host.retention]\ntrack_history_h = 1\nalerts_h = 2\n",
    )
    .unwrap();
    let db = dir.join("host.db");
    let now = host::retention::system_time_us(SystemTime::now());
    {
        let mut s = Store::open(Some(&db), "run-site").unwrap();
        s.write_batch(
            &[track(1, now - 2 * H), track(1, now - 60_000_000)],
            &[],
            &[alert("old", now - 3 * H), alert("new", now - H)],
        )
        .unwrap();
    }
    let rec = dir.join("rec");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_host"))
        .args([
            "run",
            "--config",
            site.to_str().unwrap(),
            "--listen",
            "127.0.0.1:0",
        ])
        .args([
            "--db",
            db.to_str().unwrap(),
            "--record-dir",
            rec.to_str().unwrap(),
        ])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    let counts = || {
        let s = Store::open(Some(&db), "run-site").unwrap();
        (
            s.count("track_history").unwrap(),
            s.count("alerts").unwrap(),
        )
    };
    while counts() != (1, 1) {
        if std::time::Instant::now() > deadline || child.try_wait().unwrap().is_some() {
            let _ = child.kill();
            let mut out = String::new();
            let _ = child.stdout.take().unwrap().read_to_string(&mut out);
            panic!("old rows not deleted within 30 s: {:?}\n{out}", counts());
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    let files: Vec<_> = std::fs::read_dir(&rec)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    child.kill().unwrap();
    let _ = child.wait();
    assert_eq!(files.len(), 1, "{files:?}");
    let name = files[0].file_name().unwrap().to_str().unwrap().to_string();
    assert!(
        name.starts_with("host-") && name.ends_with("Z.mcap"),
        "{name}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
