//! The office screen's login in a real browser (headless Chromium through chromedriver, Debian
//! packages `chromium` and `chromium-driver`, installed by `scripts/setup-system`): the
//! dashboard served over TLS with tokens on 0.0.0.0, reached at 127.0.0.1 (self-signed
//! certificate accepted by the browser flag). A page without a session lands on `/login`; a
//! wrong token is refused on the page; the right one sets an HttpOnly cookie (invisible to
//! scripts) with which the page and its live updates (SSE) work.

use host::dashboard::auth::{self, Role};
use host::dashboard::security::Security;
use host::dashboard::{tls, Co2Source, Dashboard};
use serde_json::{json, Value};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

struct NoCo2;

impl Co2Source for NoCo2 {
    fn report(&self) -> Result<co2::Report, String> {
        Err("no ledger in this test".into())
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

fn need(path: &str, package: &str) {
    assert!(
        Path::new(path).exists(),
        "{path} is missing: install the Debian package `{package}` (scripts/setup-system does it)"
    );
}

fn start_driver() -> Driver {
    need("/usr/bin/chromium", "chromium");
    need("/usr/bin/chromedriver", "chromium-driver");
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let child = Command::new("/usr/bin/chromedriver")
        .arg(format!("--port={port}"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("chromedriver starts");
    let base = format!("http://127.0.0.1:{port}");
    let deadline = Instant::now() + Duration::from_secs(20);
    while !ureq::get(&format!("{base}/status"))
        .call()
        .ok()
        .and_then(|r| r.into_json::<Value>().ok())
        .is_some_and(|v| v["value"]["ready"] == true)
    {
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

#[test]
fn the_office_screen_logs_in_with_a_token_and_gets_live_updates() {
    let driver = start_driver();
    let dir = std::env::temp_dir().join(format!("sv-login-browser-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let (cert, key) = tls::self_signed(&["127.0.0.1".into()]).unwrap();
    tls::write_pem(&dir.join("cert.pem"), &cert, false).unwrap();
    tls::write_pem(&dir.join("key.pem"), &key, true).unwrap();
    let (entry, token) = auth::new_token("office-screen", Role::Viewer).unwrap();
    auth::write_tokens(&dir.join("tokens"), &[entry]).unwrap();
    let site_file = dir.join("site.toml");
    std::fs::write(
        &site_file,
        "[site]\nid = \"login-site\"\nname = \"Login test\"\norigin_lat_deg = 47.0\norigin_lon_deg = 8.0\n\
         [host.dashboard]\ntls_cert = \"cert.pem\"\ntls_key = \"key.pem\"\ntokens_file = \"tokens\"\n",
    )
    .unwrap();
    let site = site::SiteConfig::load(&site_file).unwrap();
    let security = Security::load(&site.host.dashboard, &site_file).unwrap();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let (handle, port) = rt.block_on(async {
        let clock: protocol::time::SharedClock = Arc::new(protocol::time::SystemClock);
        let (_host, handle) = host::Host::new(site, host::HostOptions::new(clock)).unwrap();
        let http = tokio::net::TcpListener::bind("0.0.0.0:0").await.unwrap();
        let local = http.local_addr().unwrap();
        security.check_bind(local).unwrap();
        let dash = Dashboard::new(handle.clone(), Arc::new(NoCo2))
            .with_access(security.access.clone().unwrap());
        tokio::spawn(dash.serve_tls(http, security.tls.clone().unwrap()));
        (handle, local.port())
    });

    let caps = json!({"capabilities": {"alwaysMatch": {"browserName": "chrome", "goog:chromeOptions": {
        "binary": "/usr/bin/chromium",
        "args": ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                 "--ignore-certificate-errors",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 format!("--user-data-dir={}", dir.join("chrome").display())]
    }}}});
    let session = wd("POST", &format!("{}/session", driver.base), Some(caps));
    let sid = session["value"]["sessionId"]
        .as_str()
        .expect("session id")
        .to_string();
    let s = format!("{}/session/{sid}", driver.base);
    let exec = |script: &str| {
        wd(
            "POST",
            &format!("{s}/execute/sync"),
            Some(json!({"script": script, "args": []})),
        )["value"]
            .clone()
    };
    let wait_for = |script: &str, what: &str| {
        let deadline = Instant::now() + Duration::from_secs(20);
        while exec(script) != Value::Bool(true) {
            assert!(Instant::now() < deadline, "{what} within 20 s");
            std::thread::sleep(Duration::from_millis(100));
        }
    };

    wd(
        "POST",
        &format!("{s}/url"),
        Some(json!({"url": format!("https://127.0.0.1:{port}/")})),
    );
    wait_for(
        "return location.pathname === '/login' && !!document.getElementById('token');",
        "the page without a session lands on /login",
    );
    exec("document.getElementById('token').value = 'sv1.00000000.' + '0'.repeat(64); document.getElementById('login').requestSubmit();");
    wait_for(
        "return document.getElementById('error').textContent === 'Token not accepted.';",
        "a wrong token is refused on the page",
    );
    exec(&format!(
        "document.getElementById('token').value = '{token}'; document.getElementById('login').requestSubmit();"
    ));
    wait_for(
        "return location.pathname === '/' && Number(document.body.dataset.updates || 0) >= 2;",
        "after login the dashboard receives live updates",
    );
    assert_eq!(
        exec("return document.getElementById('site-name').textContent;"),
        "— Login test"
    );
    assert_eq!(
        exec("return document.cookie;"),
        "",
        "the session cookie is HttpOnly: scripts cannot read it"
    );
    let _ = wd("DELETE", &s, None);
    handle.shutdown();
    let _ = std::fs::remove_dir_all(&dir);
}
