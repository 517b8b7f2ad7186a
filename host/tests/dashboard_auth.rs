//! The dashboard off loopback, over real TCP: bound to 0.0.0.0 (every interface, so beyond
//! loopback) with TLS and tokens made by the `host tokens add` / `host tls self-signed`
//! commands and loaded the way `host run` loads them; reached at 127.0.0.1 (the only address
//! every test machine has). Without credentials nothing but the login page is served, plain
//! HTTP to the port gets no HTTP at all, roles are enforced, failures are rate-limited, and
//! `host run` refuses a non-loopback bind without TLS and tokens.

use host::dashboard::security::Security;
use host::dashboard::{Co2Source, Dashboard};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::time::Duration;

struct NoCo2;

impl Co2Source for NoCo2 {
    fn report(&self) -> Result<co2::Report, String> {
        Err("no ledger in this test".into())
    }
}

fn host_bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_host"))
}

/// Runs the `host` binary, returns stdout; panics with stderr when it fails.
fn host_cli(args: &[&str]) -> String {
    let out = host_bin().args(args).output().expect("running host");
    assert!(
        out.status.success(),
        "host {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// How often the tests' hosts re-read the tokens file.
const TOKENS_RELOAD: Duration = Duration::from_millis(200);

struct Server {
    _rt: tokio::runtime::Runtime,
    handle: host::HostHandle,
    port: u16,
    viewer: String,
    admin: String,
    agent: ureq::Agent,
    dir: PathBuf,
}

impl Drop for Server {
    fn drop(&mut self) {
        self.handle.shutdown();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

impl Server {
    fn url(&self, path: &str) -> String {
        format!("https://127.0.0.1:{}{path}", self.port)
    }
}

/// (status, response) of a request that may fail with a status.
fn status(r: Result<ureq::Response, ureq::Error>) -> (u16, ureq::Response) {
    match r {
        Ok(r) => (r.status(), r),
        Err(ureq::Error::Status(code, r)) => (code, r),
        Err(e) => panic!("transport error: {e}"),
    }
}

/// A site file with `[host.dashboard]`, a certificate and two tokens (made by the CLI), a
/// host, and its dashboard served over TLS on 0.0.0.0.
fn start(tag: &str, max_failed: u32) -> Server {
    let dir = std::env::temp_dir().join(format!("sv-dash-auth-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("tls")).unwrap();
    let (cert, key) = (dir.join("tls/cert.pem"), dir.join("tls/key.pem"));
    host_cli(&[
        "tls",
        "self-signed",
        "--cert",
        cert.to_str().unwrap(),
        "--key",
        key.to_str().unwrap(),
        "--name",
        "localhost",
        "--name",
        "127.0.0.1",
    ]);
    let extra = format!(
        "[host.dashboard]\ntls_cert = \"tls/cert.pem\"\ntls_key = \"tls/key.pem\"\n\
         tokens_file = \"tokens\"\nmax_failed_auth_per_min = {max_failed}\n"
    );
    let site_file = dir.join("site.toml");
    // The test site (from the shared helper) with our table; written out so the CLI and
    // `Security::load` read a real file with relative paths.
    let text =
        format!("[site]\nid = \"test-site\"\norigin_lat_deg = 47.0\norigin_lon_deg = 8.0\n{extra}");
    std::fs::write(&site_file, &text).unwrap();
    let cfg = site_file.to_str().unwrap();
    let viewer = host_cli(&[
        "tokens",
        "add",
        "--config",
        cfg,
        "--role",
        "viewer",
        "--name",
        "office-screen",
    ]);
    let admin = host_cli(&[
        "tokens",
        "add",
        "--config",
        cfg,
        "--role",
        "admin",
        "--name",
        "site-manager",
    ]);
    let (viewer, admin) = (viewer.trim().to_string(), admin.trim().to_string());
    let stored = std::fs::read_to_string(dir.join("tokens")).unwrap();
    assert!(
        !stored.contains(&viewer[13..]) && !stored.contains(&admin[13..]),
        "secrets stored"
    );
    assert!(stored.contains("office-screen") && stored.contains("$argon2id$"));

    let site = site::SiteConfig::load(&site_file).unwrap();
    assert_eq!(site.host.dashboard.max_failed_auth_per_min, max_failed);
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
        assert!(!local.ip().is_loopback());
        security
            .check_bind(local)
            .expect("TLS and tokens are configured");
        let access = security.access.clone().unwrap();
        // The tokens file is re-read as `host run` does, faster (TOKENS_RELOAD).
        let stopped = handle.clone();
        tokio::spawn(access.clone().watch_file(
            security.tokens_file.clone().unwrap(),
            TOKENS_RELOAD,
            async move { stopped.stopped().await },
        ));
        let dash = Dashboard::new(handle.clone(), Arc::new(NoCo2)).with_access(access);
        tokio::spawn(dash.serve_tls(http, security.tls.clone().unwrap()));
        (handle, local.port())
    });

    // A client that trusts exactly this certificate.
    let pem = std::fs::read(&cert).unwrap();
    let mut roots = rustls::RootCertStore::empty();
    for c in rustls::pki_types::CertificateDer::pem_slice_iter(&pem) {
        roots.add(c.unwrap()).unwrap();
    }
    let tls = rustls::ClientConfig::builder_with_provider(host::dashboard::tls::crypto_provider())
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_root_certificates(roots)
        .with_no_client_auth();
    let agent = ureq::AgentBuilder::new()
        .tls_config(Arc::new(tls))
        .redirects(0)
        .timeout(Duration::from_secs(20))
        .build();
    Server {
        _rt: rt,
        handle,
        port,
        viewer,
        admin,
        agent,
        dir,
    }
}

use rustls::pki_types::pem::PemObject;

#[test]
fn off_loopback_the_dashboard_needs_credentials_and_tls() {
    let s = start("main", 50);
    let get = |path: &str| s.agent.get(&s.url(path));

    // No credentials: every API route (SSE and metrics included) is refused, pages redirect
    // to the login page, which alone is served.
    for path in [
        "/api/tracks",
        "/api/snapshot",
        "/api/events",
        "/metrics",
        "/api/inventory.csv",
        "/api/inventory.geojson",
        "/api/site",
        "/api/whoami",
    ] {
        let (code, r) = status(get(path).call());
        assert_eq!(code, 401, "{path}");
        assert_eq!(
            r.header("www-authenticate"),
            Some("Bearer realm=\"site-vision\"")
        );
        let body = r.into_string().unwrap();
        assert!(!body.contains("test-site"), "{path} leaked: {body}");
    }
    for path in ["/", "/assets/app.js"] {
        let (code, r) = status(get(path).call());
        assert_eq!(code, 303, "{path}");
        assert_eq!(r.header("location"), Some("/login"));
    }
    let (code, r) = status(get("/login").call());
    assert_eq!(code, 200);
    assert!(r.header("strict-transport-security").is_some());
    assert!(r.into_string().unwrap().contains("Access token"));
    let (code, _) = status(s.agent.post(&s.url("/api/admin/retention")).call());
    assert_eq!(code, 401);

    // Wrong secret under a real id, and garbage.
    let mut forged = s.viewer.clone();
    let last = forged.pop().unwrap();
    forged.push(if last == 'a' { 'b' } else { 'a' });
    for bad in [forged.as_str(), "sv1.00000000.00", "nonsense"] {
        let (code, _) = status(
            get("/api/tracks")
                .set("Authorization", &format!("Bearer {bad}"))
                .call(),
        );
        assert_eq!(code, 401, "{bad}");
    }

    // The viewer reads everything, changes nothing.
    let bearer = |t: &str| format!("Bearer {t}");
    let (code, r) = status(
        get("/api/tracks")
            .set("Authorization", &bearer(&s.viewer))
            .call(),
    );
    assert_eq!(code, 200);
    assert_eq!(r.into_string().unwrap(), "[]");
    let (code, r) = status(
        get("/metrics")
            .set("Authorization", &bearer(&s.viewer))
            .call(),
    );
    assert_eq!(code, 200);
    assert!(r
        .into_string()
        .unwrap()
        .contains("sitevision_reports_total"));
    let who: serde_json::Value = get("/api/whoami")
        .set("Authorization", &bearer(&s.viewer))
        .call()
        .unwrap()
        .into_json()
        .unwrap();
    assert_eq!(who["role"], "viewer");
    assert_eq!(who["name"], "office-screen");
    let (code, _) = status(
        s.agent
            .post(&s.url("/api/admin/retention"))
            .set("Authorization", &bearer(&s.viewer))
            .call(),
    );
    assert_eq!(code, 403);
    // The admin reaches the admin route (this host schedules no retention: 404 says so).
    let (code, r) = status(
        s.agent
            .post(&s.url("/api/admin/retention"))
            .set("Authorization", &bearer(&s.admin))
            .call(),
    );
    assert_eq!(code, 404);
    assert!(r
        .into_string()
        .unwrap()
        .contains("retention is not scheduled"));

    // The office screen: login with the token, then the session cookie.
    let (code, r) = status(
        s.agent
            .post(&s.url("/api/login"))
            .send_json(serde_json::json!({ "token": s.viewer })),
    );
    assert_eq!(code, 200);
    let set_cookie = r.header("set-cookie").unwrap().to_string();
    for attr in [
        "HttpOnly",
        "Secure",
        "SameSite=Strict",
        "Path=/",
        "Max-Age=43200",
    ] {
        assert!(set_cookie.contains(attr), "{set_cookie}");
    }
    let cookie = set_cookie.split(';').next().unwrap().to_string();
    let (code, r) = status(get("/").set("Cookie", &cookie).call());
    assert_eq!(code, 200);
    assert!(r.into_string().unwrap().contains("Site Vision"));
    let (code, r) = status(get("/api/snapshot").set("Cookie", &cookie).call());
    assert_eq!(code, 200);
    assert!(r.into_string().unwrap().contains("bounds_min_m"));
    // SSE with the cookie: the first event is a snapshot.
    let r = get("/api/events").set("Cookie", &cookie).call().unwrap();
    assert_eq!(r.content_type(), "text/event-stream");
    let mut first = [0u8; 15];
    r.into_reader().read_exact(&mut first).unwrap();
    assert_eq!(&first, b"event: snapshot");
    let (code, _) = status(
        s.agent
            .post(&s.url("/api/login"))
            .send_json(serde_json::json!({ "token": forged })),
    );
    assert_eq!(code, 401);
    // Logout ends the session.
    let (code, _) = status(
        s.agent
            .post(&s.url("/api/logout"))
            .set("Cookie", &cookie)
            .call(),
    );
    assert_eq!(code, 204);
    let (code, _) = status(get("/api/snapshot").set("Cookie", &cookie).call());
    assert_eq!(code, 401);

    // Plain HTTP to the TLS port: the handshake fails, not a byte of HTTP comes back.
    let addr: SocketAddr = format!("127.0.0.1:{}", s.port).parse().unwrap();
    let mut tcp = TcpStream::connect_timeout(&addr, Duration::from_secs(5)).unwrap();
    tcp.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    tcp.write_all(
        b"GET /api/tracks HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer x\r\n\r\n",
    )
    .unwrap();
    let mut answer = Vec::new();
    let _ = tcp.read_to_end(&mut answer);
    assert!(
        !String::from_utf8_lossy(&answer).contains("HTTP/"),
        "plain HTTP was answered: {answer:?}"
    );
    assert!(
        answer.is_empty() || answer[0] == 0x15,
        "expected nothing or a TLS alert record, got {answer:?}"
    );
    let plain = ureq::AgentBuilder::new()
        .timeout(Duration::from_secs(10))
        .build()
        .get(&format!("http://127.0.0.1:{}/api/tracks", s.port))
        .set("Authorization", &bearer(&s.viewer))
        .call();
    assert!(
        matches!(plain, Err(ureq::Error::Transport(_))),
        "plain HTTP got a response: {:?}",
        plain.map(|r| r.status())
    );
    // The server still serves TLS after those.
    let (code, _) = status(
        get("/api/tracks")
            .set("Authorization", &bearer(&s.viewer))
            .call(),
    );
    assert_eq!(code, 200);
}

#[test]
fn failed_attempts_are_rate_limited_per_source() {
    let s = start("limit", 3);
    let get = |auth: &str| {
        status(
            s.agent
                .get(&s.url("/api/tracks"))
                .set("Authorization", &format!("Bearer {auth}"))
                .call(),
        )
        .0
    };
    let wrong = format!("{}0", &s.viewer[..s.viewer.len() - 1]);
    let wrong = if wrong == s.viewer {
        format!("{}1", &s.viewer[..s.viewer.len() - 1])
    } else {
        wrong
    };
    // Stale session cookies are not guesses: they do not count.
    for _ in 0..5 {
        let (code, _) = status(
            s.agent
                .get(&s.url("/api/tracks"))
                .set("Cookie", &format!("sv_session={}", "0".repeat(64)))
                .call(),
        );
        assert_eq!(code, 401);
    }
    assert_eq!(get(&s.viewer), 200);
    let (code, r) = status(
        s.agent
            .post(&s.url("/api/login"))
            .send_json(serde_json::json!({ "token": s.viewer })),
    );
    assert_eq!(code, 200);
    let session = r
        .header("set-cookie")
        .and_then(|c| c.split(';').next())
        .unwrap()
        .to_string();
    for _ in 0..3 {
        assert_eq!(get(&wrong), 401);
    }
    // Over the limit (an attacker behind the office's NAT): the office screen's cached
    // token and its session still work, at the login route too ...
    assert_eq!(get(&s.viewer), 200);
    let (code, _) = status(
        s.agent
            .get(&s.url("/api/tracks"))
            .set("Cookie", &session)
            .call(),
    );
    assert_eq!(code, 200, "a live session is accepted over the limit");
    let (code, _) = status(
        s.agent
            .post(&s.url("/api/login"))
            .send_json(serde_json::json!({ "token": s.viewer })),
    );
    assert_eq!(code, 200, "a cached token logs in over the limit");
    // ... while every attempt that would reach argon2 or name an unknown id is refused: a
    // token not verified yet, a wrong one, garbage.
    assert_eq!(get(&s.admin), 429);
    assert_eq!(get(&wrong), 429);
    assert_eq!(get("sv1.nonsense"), 429);
    let (code, _) = status(
        s.agent
            .post(&s.url("/api/login"))
            .send_json(serde_json::json!({ "token": s.admin })),
    );
    assert_eq!(code, 429);
}

/// Reads an SSE response until it ends; sends `()` on `first` at the first snapshot event.
fn read_events(r: ureq::Response, first: std::sync::mpsc::Sender<()>) -> std::io::Result<()> {
    use std::io::BufRead;
    let mut lines = std::io::BufReader::new(r.into_reader());
    let mut sent = false;
    let mut line = String::new();
    loop {
        line.clear();
        if lines.read_line(&mut line)? == 0 {
            return Ok(());
        }
        if !sent && line.starts_with("event: snapshot") {
            let _ = first.send(());
            sent = true;
        }
    }
}

#[test]
fn live_updates_end_when_the_token_is_removed() {
    let s = start("sse", 50);
    let open_stream = |auth: (&str, String)| {
        let r = s
            .agent
            .get(&s.url("/api/events"))
            .set(auth.0, &auth.1)
            .call()
            .unwrap();
        // The reader reports when the stream ended on its own channel (a stream that never
        // ends fails the test at the deadline instead of hanging it).
        let (tx, rx) = std::sync::mpsc::channel();
        let (end_tx, end_rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let _ = end_tx.send(read_events(r, tx).map(|()| std::time::Instant::now()));
        });
        rx.recv_timeout(Duration::from_secs(5))
            .expect("a first snapshot");
        end_rx
    };
    let by_token = open_stream(("Authorization", format!("Bearer {}", s.viewer)));
    // A session of the same token.
    let (code, r) = status(
        s.agent
            .post(&s.url("/api/login"))
            .send_json(serde_json::json!({ "token": s.viewer })),
    );
    assert_eq!(code, 200);
    let cookie = r
        .header("set-cookie")
        .unwrap()
        .split(';')
        .next()
        .unwrap()
        .to_string();
    let by_session = open_stream(("Cookie", cookie));
    // The admin's stream is not affected.
    let admin = open_stream(("Authorization", format!("Bearer {}", s.admin)));
    let viewer_id = s.viewer.split('.').nth(1).unwrap().to_string();
    host_cli(&[
        "tokens",
        "remove",
        "--config",
        s.dir.join("site.toml").to_str().unwrap(),
        "--id",
        &viewer_id,
    ]);
    let removed = std::time::Instant::now();
    // Within the reload period + one tick (+ slack for a loaded test machine).
    let bound = TOKENS_RELOAD + host::dashboard::LIVE_PERIOD + Duration::from_secs(2);
    for (what, ended) in [("token", by_token), ("session", by_session)] {
        let ended = ended
            .recv_timeout(bound + Duration::from_secs(5))
            .unwrap_or_else(|_| panic!("the {what} stream did not end"))
            .expect("the stream ends cleanly");
        let after = ended.duration_since(removed);
        assert!(
            after < bound,
            "{what} stream ended {after:?} after the removal"
        );
    }
    assert!(admin.try_recv().is_err(), "the admin's stream goes on");
}

fn write_site(dir: &Path, extra: &str) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let p = dir.join("site.toml");
    std::fs::write(
        &p,
        format!("[site]\nid = \"s\"\norigin_lat_deg = 47.0\norigin_lon_deg = 8.0\n{extra}"),
    )
    .unwrap();
    p
}

/// `host run` with `--http ADDR` and the given `[host.dashboard]`: its exit output, or the
/// first dashboard line when it starts (then it is killed).
fn host_run(site: &Path, http: &str) -> (bool, String) {
    let mut child = host_bin()
        .args([
            "run",
            "--config",
            site.to_str().unwrap(),
            "--listen",
            "127.0.0.1:0",
            "--http",
            http,
        ])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut out = child.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut text = String::new();
        let mut buf = [0u8; 4096];
        while let Ok(n) = out.read(&mut buf) {
            if n == 0 {
                break;
            }
            text.push_str(&String::from_utf8_lossy(&buf[..n]));
            if text.contains("dashboard on") {
                let _ = tx.send(text.clone());
            }
        }
        let _ = tx.send(text);
    });
    let first = rx.recv_timeout(Duration::from_secs(30)).unwrap_or_default();
    if first.contains("dashboard on") {
        child.kill().unwrap();
        let _ = child.wait();
        return (true, first);
    }
    let status = child.wait().unwrap();
    let mut err = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    (status.success(), format!("{first}{err}"))
}

#[test]
fn host_run_refuses_a_non_loopback_bind_without_tls_and_tokens() {
    let dir = std::env::temp_dir().join(format!("sv-dash-refuse-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let bare = write_site(&dir.join("bare"), "");
    let (ok, out) = host_run(&bare, "0.0.0.0:0");
    assert!(!ok, "{out}");
    assert!(
        out.contains("refusing to serve the dashboard on 0.0.0.0"),
        "{out}"
    );
    assert!(
        out.contains("tls_cert + tls_key (TLS) and tokens_file (credentials)"),
        "{out}"
    );
    assert!(out.contains("bare/site.toml"), "{out}");
    assert!(
        !out.contains("listening on tcp"),
        "refused before any box is accepted: {out}"
    );

    // Tokens alone are not enough.
    let tokens_only = write_site(
        &dir.join("tok"),
        "[host.dashboard]\ntokens_file = \"tokens\"\n",
    );
    host_cli(&[
        "tokens",
        "add",
        "--config",
        tokens_only.to_str().unwrap(),
        "--role",
        "viewer",
        "--name",
        "x",
    ]);
    let (ok, out) = host_run(&tokens_only, "0.0.0.0:0");
    assert!(!ok, "{out}");
    assert!(out.contains("without tls_cert + tls_key (TLS):"), "{out}");

    // Loopback keeps working with no configuration (the README's demo run).
    let (ok, out) = host_run(&bare, "127.0.0.1:0");
    assert!(ok, "{out}");
    assert!(out.contains("dashboard on http://127.0.0.1:"), "{out}");
    assert!(out.contains("no tokens: open to this machine"), "{out}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn loopback_without_configuration_is_served_as_before() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let site: site::SiteConfig =
        "[site]\nid = \"s\"\norigin_lat_deg = 47.0\norigin_lon_deg = 8.0\n"
            .parse()
            .unwrap();
    let (handle, addr) = rt.block_on(async {
        let clock: protocol::time::SharedClock = Arc::new(protocol::time::SystemClock);
        let (_host, handle) = host::Host::new(site, host::HostOptions::new(clock)).unwrap();
        let http = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = http.local_addr().unwrap();
        let security = Security::default();
        security.check_bind(addr).expect("loopback needs nothing");
        tokio::spawn(Dashboard::new(handle.clone(), Arc::new(NoCo2)).serve(http));
        (handle, addr)
    });
    let agent = ureq::AgentBuilder::new()
        .timeout(Duration::from_secs(10))
        .build();
    let r = agent
        .get(&format!("http://{addr}/api/tracks"))
        .call()
        .unwrap();
    assert_eq!(r.into_string().unwrap(), "[]");
    let who: serde_json::Value = agent
        .get(&format!("http://{addr}/api/whoami"))
        .call()
        .unwrap()
        .into_json()
        .unwrap();
    assert_eq!(who["via"], "none");
    let r = agent.get(&format!("http://{addr}/")).call().unwrap();
    assert!(r.into_string().unwrap().contains("Site Vision"));
    handle.shutdown();
}

#[test]
fn open_loopback_refuses_rebound_hosts_cross_site_posts_and_public_binds() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let site: site::SiteConfig =
        "[site]\nid = \"s\"\norigin_lat_deg = 47.0\norigin_lon_deg = 8.0\n"
            .parse()
            .unwrap();
    let (handle, addr, public) = rt.block_on(async {
        let clock: protocol::time::SharedClock = Arc::new(protocol::time::SystemClock);
        let (_host, handle) = host::Host::new(site, host::HostOptions::new(clock)).unwrap();
        let http = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = http.local_addr().unwrap();
        tokio::spawn(Dashboard::new(handle.clone(), Arc::new(NoCo2)).serve(http));
        // Plain serving refuses a listener beyond loopback by itself (whoever calls it).
        let wide = tokio::net::TcpListener::bind("0.0.0.0:0").await.unwrap();
        let public = Dashboard::new(handle.clone(), Arc::new(NoCo2))
            .serve(wide)
            .await
            .unwrap_err()
            .to_string();
        (handle, addr, public)
    });
    assert!(
        public.contains("refusing") && public.contains("0.0.0.0"),
        "{public}"
    );
    let agent = ureq::AgentBuilder::new()
        .timeout(Duration::from_secs(10))
        .build();
    let url = |p: &str| format!("http://{addr}{p}");
    let code = |r: Result<ureq::Response, ureq::Error>| status(r).0;
    for ok in [
        format!("127.0.0.1:{}", addr.port()),
        "localhost".into(),
        format!("LOCALHOST:{}", addr.port()),
        "[::1]:8080".into(),
    ] {
        assert_eq!(
            code(agent.get(&url("/api/tracks")).set("Host", &ok).call()),
            200,
            "{ok}"
        );
    }
    for rebound in ["evil.example:8080", "127.0.0.1.evil.example", "192.168.1.5"] {
        assert_eq!(
            code(agent.get(&url("/api/tracks")).set("Host", rebound).call()),
            403,
            "{rebound}"
        );
    }
    let host_hdr = format!("127.0.0.1:{}", addr.port());
    let post = || agent.post(&url("/api/logout")).set("Host", &host_hdr);
    // A cross-site form post (foreign Origin, or none and a form content type): refused.
    assert_eq!(
        code(post().set("Origin", "http://evil.example").call()),
        403
    );
    assert_eq!(code(post().set("Origin", "null").call()), 403);
    assert_eq!(
        code(
            post()
                .set("Content-Type", "application/x-www-form-urlencoded")
                .send_string("a=1")
        ),
        403
    );
    assert_eq!(code(post().call()), 403, "no Origin and no JSON type");
    // Same origin, or a JSON call without Origin (curl, scripts): served.
    assert_eq!(
        code(post().set("Origin", &format!("http://{host_hdr}")).call()),
        204
    );
    assert_eq!(
        code(
            post()
                .set("Content-Type", "application/json")
                .send_string("{}")
        ),
        204
    );
    handle.shutdown();
}
