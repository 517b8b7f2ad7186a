//! The dashboard in a real browser: headless Chromium driven over WebDriver (Debian
//! packages `chromium` and `chromium-driver`, installed by `scripts/setup-system`). Two boxes
//! stream over 127.0.0.1 to a real host; a third never connects and the second reports its
//! IR camera failed. The page must show the tracks `/api/tracks` holds, the CO2 figures
//! `/api/co2` gives (Eq. 26 total and its five parts, the Eq. 32 estimate, with their labels and
//! units), and the dead cameras as dead. Screenshots (the page, and the CO2 panel alone) go to
//! `target/test-artifacts/`.

mod common;

use common::{corner_cameras, hello, host_options, key, site_config};
use host::dashboard::Dashboard;
use host::live_co2::{LiveCo2, SharedLiveCo2};
use nalgebra::Vector3;
use protocol::link::Link;
use protocol::session::edge_handshake;
use protocol::time::{Clock, SharedClock};
use protocol::{CameraKind, FrameReport, Health, MaskStats, Message, SourceHealth, SourceState};
use rand::SeedableRng;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// A clock the test moves by hand (frozen while the browser looks).
#[derive(Debug)]
struct TestClock(AtomicU64);

impl Clock for TestClock {
    fn now_us(&self) -> u64 {
        self.0.load(Ordering::SeqCst)
    }
}

struct Driver {
    child: Child,
    base: String,
}

impl Drop for Driver {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn need(path: &str, package: &str) {
    assert!(
        Path::new(path).exists(),
        "{path} is missing: install the Debian package `{package}` (scripts/setup-system does it)"
    );
}

fn start_driver() -> Driver {
    need("/usr/bin/chromium", "chromium");
    need("/usr/bin/chromedriver", "chromium-driver");
    let port = free_port();
    let child = Command::new("/usr/bin/chromedriver")
        .arg(format!("--port={port}"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("chromedriver starts");
    let base = format!("http://127.0.0.1:{port}");
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        if let Ok(r) = ureq::get(&format!("{base}/status")).call() {
            if r.into_json::<Value>()
                .map(|v| v["value"]["ready"] == true)
                .unwrap_or(false)
            {
                break;
            }
        }
        assert!(
            Instant::now() < deadline,
            "chromedriver did not become ready"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    Driver { child, base }
}

fn wd(method: &str, url: &str, body: Option<Value>) -> Value {
    let req = ureq::request(method, url);
    let resp = match body {
        Some(b) => req.send_json(b),
        None => req.call(),
    };
    match resp {
        Ok(r) => r.into_json().expect("webdriver json"),
        Err(ureq::Error::Status(code, r)) => panic!(
            "webdriver {method} {url}: {code} {}",
            r.into_string().unwrap_or_default()
        ),
        Err(e) => panic!("webdriver {method} {url}: {e}"),
    }
}

fn artefacts() -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/test-artifacts");
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn get_json(url: &str) -> Value {
    ureq::get(url)
        .call()
        .unwrap_or_else(|e| panic!("GET {url}: {e}"))
        .into_json()
        .unwrap()
}

#[test]
fn dashboard_shows_what_the_api_holds_in_headless_chromium() {
    let driver = start_driver();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let t0 = 1_797_000_000_000_000u64;
    let clock = Arc::new(TestClock(AtomicU64::new(t0)));
    let shared: SharedClock = clock.clone();
    // One design element (a plain [design] element, drawn on the plan) for Eq. 32: 40 m³ of
    // C30 → CO2_d = 40 × 0.175 = 7 t.
    let site = site_config(
        3,
        "[co2]\nbaseline_t = 40.0\n[design]\n[[design.elements]]\nid = \"pad\"\nname = \"Transformer pad\"\ntype = \"IfcFooting\"\nitem = \"Concrete C30\"\nquantity = 40.0\nunit = \"m3\"\nmin_in_site_m = [10.0, 4.0, -0.5]\nmax_in_site_m = [18.0, 8.0, 0.0]\n",
    );
    let csv = std::env::temp_dir().join(format!("sv-dash-{}.csv", std::process::id()));
    std::fs::write(
        &csv,
        "time,kind,item,quantity,unit,distance_km,mode,segment\n\
         2026-12-13T08:00:00Z,material,Hot rolled carbon steel beam,10,t,,,\n\
         2026-12-13T08:00:00Z,transport,Hot rolled carbon steel beam,10,t,100,road,\n\
         2026-12-13T08:30:00Z,progress,,10,m3,,,pad\n",
    )
    .unwrap();

    let (http_addr, handle) = rt.block_on(async {
        let opts = host_options(shared.clone());
        let (host, handle) = host::Host::new(site.clone(), opts).unwrap();
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let ingest_addr = listener.local_addr().unwrap();
        tokio::spawn(host.serve_tcp(listener));
        let mut live = LiveCo2::new(
            &site,
            co2::Ledger::open_in_memory().unwrap(),
            co2::PeriodSpec::seconds(3600),
        );
        live.set_design_lines(host::design_cmd::design_lines(&site).unwrap());
        live.ingest_csv(&csv).unwrap();
        let live = SharedLiveCo2::new(live);
        tokio::spawn(live.clone().run(handle.clone(), Duration::from_millis(100)));
        let http = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let http_addr = http.local_addr().unwrap();
        tokio::spawn(Dashboard::new(handle.clone(), Arc::new(live)).serve(http));

        // Boxes 1 and 2 (corner cameras 0 and 1) see two workers standing still; box 3
        // never connects; box 2 says its IR camera failed.
        let cams = corner_cameras();
        let workers = [Vector3::new(12.0, 10.0, 0.0), Vector3::new(25.0, 18.0, 0.0)];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut sessions = Vec::new();
        for d in 1..=2u16 {
            let cam = &cams[d as usize - 1];
            let link = Link::connect_tcp(&ingest_addr.to_string()).await.unwrap();
            let s = edge_handshake(link, &key(d), &hello(d, cam, None, &["worker"]), &shared)
                .await
                .unwrap();
            let (tx, mut rx) = (s.tx, s.rx);
            tokio::spawn(async move { while rx.recv().await.is_ok() {} });
            sessions.push((d, cam.clone(), tx, None::<Health>));
        }
        for step in 0..60u64 {
            let now = clock.0.fetch_add(40_000, Ordering::SeqCst) + 40_000;
            for (d, cam, tx, last_health) in sessions.iter_mut() {
                let detections = workers
                    .iter()
                    .filter_map(|w| cam.detect_cylinder(0, *w, 0.25, 1.8, 0.5, &mut rng))
                    .collect();
                let report = FrameReport {
                    seq: step + 1,
                    camera: CameraKind::Rgb,
                    capture_time_us: now,
                    detections,
                    heat_spots: vec![],
                    mask: MaskStats::default(),
                    site_from_rig: None,
                    appearance: Vec::new(),
                };
                tx.send(&Message::FrameReport(report)).await.unwrap();
                if step % 25 == 0 {
                    let ir_state = if *d == 2 {
                        SourceState::Failed
                    } else {
                        SourceState::Running
                    };
                    let source = |camera, state| SourceHealth {
                        camera,
                        state,
                        fps_centi: 2500,
                        frames_total: step,
                        frames_dropped: 0,
                        failures: 0,
                    };
                    let health = Health {
                        time_us: now,
                        uptime_s: (step / 25) as u32,
                        sources: vec![
                            source(CameraKind::Rgb, SourceState::Running),
                            source(CameraKind::Ir, ir_state),
                        ],
                        stage_fps_centi: vec![],
                        queue_depth: 0,
                        queue_dropped: 0,
                        buffer_len: 0,
                        buffer_capacity: 100,
                        buffer_overflowed: 0,
                        board_temp_centi_c: None,
                        last_ack_times_us: None,
                    };
                    tx.send(&Message::Health(health.clone())).await.unwrap();
                    *last_health = Some(health);
                }
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        // Let fusion catch up, then keep the sessions open while the browser looks (the
        // clock is frozen from here on, so nothing ages out and the CO2 total is fixed). Like
        // real boxes, the sessions keep sending Health once a second: the host ends a session
        // silent for longer than its link timeout (5 s), and a loaded machine can take that
        // long to start the browser.
        tokio::time::sleep(Duration::from_millis(500)).await;
        for (_, _, mut tx, last_health) in sessions {
            let health = last_health.expect("each box sent a Health");
            tokio::spawn(async move {
                loop {
                    if tx.send(&Message::Health(health.clone())).await.is_err() {
                        break;
                    }
                    tokio::time::sleep(Duration::from_secs(1)).await;
                }
            });
        }
        (http_addr, handle)
    });
    let base = format!("http://{http_addr}");
    let api_tracks = get_json(&format!("{base}/api/tracks"));
    let mut api_ids: Vec<String> = api_tracks
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["id"].to_string())
        .collect();
    api_ids.sort();
    assert_eq!(api_ids.len(), 2, "two workers tracked: {api_tracks}");
    let api_co2 = get_json(&format!("{base}/api/co2"));
    let api_total = api_co2["eq26"]["total_t"].as_f64().unwrap();
    // 10 t of beam = 23.80 t (Eq. 27) + 10 t × 100 km × 0.0903 kg/t·km = 0.0903 t (Eq. 28,
    // default road factor) + a little labour from the tracked workers.
    assert!(
        (api_total - 23.8903).abs() < 0.01,
        "Eq. 26 = materials + transport + a little labour: {api_total}"
    );
    // Eq. 32: 10 of 40 m³ built → 7 t × 0.25 = 1.75 t, apart from Eq. 26.
    let api_eq32 = api_co2["eq32"]["total_t"].as_f64().unwrap();
    assert!((api_eq32 - 1.75).abs() < 1e-9, "Eq. 32: {api_eq32}");

    // Drive the page.
    let caps = json!({"capabilities": {"alwaysMatch": {"browserName": "chrome", "goog:chromeOptions": {
        "binary": "/usr/bin/chromium",
        "args": ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--window-size=1400,1000",
                 format!("--user-data-dir={}", std::env::temp_dir().join(format!("sv-chrome-{}", std::process::id())).display())]
    }}}});
    let session = wd("POST", &format!("{}/session", driver.base), Some(caps));
    let sid = session["value"]["sessionId"]
        .as_str()
        .expect("session id")
        .to_string();
    let s = format!("{}/session/{sid}", driver.base);
    wd("POST", &format!("{s}/url"), Some(json!({"url": base})));
    let exec = |script: &str| {
        wd(
            "POST",
            &format!("{s}/execute/sync"),
            Some(json!({"script": script, "args": []})),
        )["value"]
            .clone()
    };
    let deadline = Instant::now() + Duration::from_secs(20);
    while exec("return Number(document.body.dataset.updates || 0);")
        .as_f64()
        .unwrap_or(0.0)
        < 3.0
    {
        assert!(
            Instant::now() < deadline,
            "the page received fewer than 3 live updates in 20 s"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let mut page_ids: Vec<String> = exec("return [...document.querySelectorAll('#plan circle.track')].map(e => e.getAttribute('data-track-id'));")
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    page_ids.sort();
    assert_eq!(
        page_ids, api_ids,
        "the map shows exactly the tracks /api/tracks holds"
    );
    // The page may have redrawn since /api/co2 was read; the clock is frozen, so the live
    // ledger no longer changes: read /api/co2 again for the figures the page shows now.
    let api_co2 = get_json(&format!("{base}/api/co2"));
    let text_of = |id: &str| {
        exec(&format!(
            "return document.getElementById('{id}').textContent;"
        ))
        .as_str()
        .unwrap_or_default()
        .to_string()
    };
    assert_eq!(
        text_of("co2-eq26-total"),
        format!("{:.4}", api_co2["eq26"]["total_t"].as_f64().unwrap()),
        "Eq. 26 total on the page = /api/co2"
    );
    assert_eq!(
        text_of("co2-eq32-total"),
        format!("{:.4}", api_co2["eq32"]["total_t"].as_f64().unwrap()),
        "Eq. 32 total on the page = /api/co2"
    );
    let parts = exec("return [...document.querySelectorAll('#co2-breakdown tbody tr')].map(r => [r.dataset.key, r.lastChild.textContent]);");
    let parts = parts.as_array().unwrap();
    assert_eq!(parts.len(), 6, "five parts and the total: {parts:?}");
    for part in parts {
        let key = part[0].as_str().unwrap();
        assert_eq!(
            part[1].as_str().unwrap(),
            format!("{:.4}", api_co2["eq26"][key].as_f64().unwrap()),
            "{key} on the page = /api/co2"
        );
    }
    // Labels a site manager needs: units, both equations named, the labour reading.
    let panel = text_of("co2-panel");
    for needle in [
        "tCO2e",
        "Eq. 26",
        "Eq. 32",
        "not added to Eq. 26",
        "worker-day",
        "this site's reading",
        "design baseline",
    ] {
        assert!(
            panel.contains(needle),
            "CO2 panel lacks `{needle}`: {panel}"
        );
    }
    let chart = exec("const s = document.getElementById('co2-chart'); return [s.querySelectorAll('rect.period').length, s.querySelectorAll('polyline.eq26').length, s.querySelectorAll('polyline.eq32').length, s.querySelectorAll('line.baseline').length, [...s.querySelectorAll('text')].map(t => t.textContent).join('|')];");
    assert!(chart[0].as_u64().unwrap() >= 3, "stacked bars: {chart}");
    assert_eq!(chart[1], 1, "Eq. 26 cumulative line: {chart}");
    assert_eq!(chart[2], 1, "Eq. 32 line: {chart}");
    assert_eq!(chart[3], 1, "baseline: {chart}");
    let labels = chart[4].as_str().unwrap();
    assert!(
        labels.contains("tCO2e") && labels.contains("period start"),
        "axis titles: {labels}"
    );
    assert!(
        !labels.split('|').any(|l| l == "0.00"),
        "no bare 0.00 axis: {labels}"
    );
    // The plan draws the design element, coloured by its built fraction (10 of 40 m³).
    let design = exec("return [...document.querySelectorAll('#plan polygon.design-element')].map(p => [p.dataset.id, p.dataset.progress]);");
    assert_eq!(
        design,
        json!([["pad", "0.250"]]),
        "design elements on the plan"
    );
    let rows = exec("return [...document.querySelectorAll('#cameras tbody tr')].map(r => [r.className, r.textContent]);");
    let rows = rows.as_array().unwrap();
    let dead: Vec<&str> = rows
        .iter()
        .filter(|r| r[0] == "dead")
        .map(|r| r[1].as_str().unwrap())
        .collect();
    assert!(
        dead.iter()
            .any(|t| t.starts_with("box-3") && t.contains("dead (never)")),
        "box-3 never connected: {rows:?}"
    );
    assert!(
        dead.iter()
            .any(|t| t.starts_with("box-2ir") && t.contains("dead (failed)")),
        "box-2's IR camera failed: {rows:?}"
    );
    assert!(
        rows.iter()
            .any(|r| r[0] == "" && r[1].as_str().unwrap().starts_with("box-1rgb")),
        "box-1 RGB is alive: {rows:?}"
    );

    let shot = wd("GET", &format!("{s}/screenshot"), None);
    let png = base64_decode(shot["value"].as_str().unwrap());
    assert_eq!(&png[1..4], b"PNG");
    std::fs::write(artefacts().join("dashboard.png"), png).unwrap();
    // The CO2 panel alone.
    let found = wd(
        "POST",
        &format!("{s}/element"),
        Some(json!({"using": "css selector", "value": "#co2-panel"})),
    );
    let element = found["value"]
        .as_object()
        .and_then(|o| o.values().next())
        .and_then(Value::as_str)
        .expect("the CO2 panel element")
        .to_string();
    let shot = wd("GET", &format!("{s}/element/{element}/screenshot"), None);
    let png = base64_decode(shot["value"].as_str().unwrap());
    assert_eq!(&png[1..4], b"PNG");
    std::fs::write(artefacts().join("dashboard-co2-panel.png"), png).unwrap();
    wd("DELETE", &s, None);

    handle.shutdown();
    let _ = std::fs::remove_file(&csv);
}

/// Standard base64 (the WebDriver screenshot encoding).
fn base64_decode(s: &str) -> Vec<u8> {
    let val = |c: u8| match c {
        b'A'..=b'Z' => c - b'A',
        b'a'..=b'z' => c - b'a' + 26,
        b'0'..=b'9' => c - b'0' + 52,
        b'+' => 62,
        b'/' => 63,
        _ => panic!("not base64: {c}"),
    };
    let bytes: Vec<u8> = s
        .bytes()
        .filter(|&c| c != b'=' && !c.is_ascii_whitespace())
        .collect();
    let mut out = Vec::with_capacity(bytes.len() * 3 / 4);
    for chunk in bytes.chunks(4) {
        let v: Vec<u32> = chunk.iter().map(|&c| u32::from(val(c))).collect();
        let n = v
            .iter()
            .enumerate()
            .fold(0u32, |acc, (i, x)| acc | (x << (18 - 6 * i)));
        for i in 0..chunk.len().saturating_sub(1) {
            out.push((n >> (16 - 8 * i)) as u8);
        }
    }
    out
}
