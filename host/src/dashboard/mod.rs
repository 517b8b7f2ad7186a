//! The site-office view: a dashboard page (all assets built into the binary), the JSON API
//! behind it, live updates over Server-Sent Events and Prometheus `/metrics`.
//!
//! The API is documented in `host/API.md`. Every route reads the host's [`HostHandle`]; the
//! CO2 figures come from a [`Co2Source`] (the host's live ledger), so the page shows exactly
//! what `/api/co2` returns.
//!
//! Off loopback ([`security`]) every route but the login page needs a token ([`auth`]) and is
//! served over TLS only ([`tls`]); `/api/admin/*` needs the admin role.

pub mod auth;
mod metrics;
pub mod security;
pub mod tls;
mod views;

pub use views::{CameraRow, DashboardSnapshot, SiteView, ZoneOutline};

use crate::retention::Retention;
use crate::HostHandle;
use auth::{Access, Credential, Denied, Principal, Role};
use axum::extract::connect_info::{ConnectInfo, Connected};
use axum::extract::{Request, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Extension, Json, Router};
use std::convert::Infallible;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

/// Period between two live snapshots on `/api/events` (the issue asks for ≥ 2 Hz).
pub const LIVE_PERIOD: Duration = Duration::from_millis(500);

/// Where the dashboard gets the CO2 report from (the host's live ledger).
pub trait Co2Source: Send + Sync + 'static {
    /// The current report (per period, total, baseline, cumulative), or why there is none.
    fn report(&self) -> Result<co2::Report, String>;
}

/// Shared state of the dashboard routes.
#[derive(Clone)]
pub struct Dashboard {
    handle: HostHandle,
    co2: Arc<dyn Co2Source>,
    site: Arc<SiteView>,
    access: Option<Access>,
    retention: Option<Arc<Retention>>,
}

/// The source address of a connection (plain or TLS), for per-source failure limits.
#[derive(Debug, Clone, Copy)]
pub struct PeerAddr(pub SocketAddr);

impl Connected<axum::serve::IncomingStream<'_, tokio::net::TcpListener>> for PeerAddr {
    fn connect_info(stream: axum::serve::IncomingStream<'_, tokio::net::TcpListener>) -> Self {
        PeerAddr(*stream.remote_addr())
    }
}

impl Connected<axum::serve::IncomingStream<'_, tls::TlsListener>> for PeerAddr {
    fn connect_info(stream: axum::serve::IncomingStream<'_, tls::TlsListener>) -> Self {
        PeerAddr(*stream.remote_addr())
    }
}

impl Dashboard {
    /// A dashboard over a running host (open to whoever reaches it: loopback use).
    pub fn new(handle: HostHandle, co2: Arc<dyn Co2Source>) -> Self {
        let site = Arc::new(SiteView::from_site(handle.site()));
        Self {
            handle,
            co2,
            site,
            access: None,
            retention: None,
        }
    }

    /// Requires a token or session on every route but the login page.
    pub fn with_access(mut self, access: Access) -> Self {
        self.access = Some(access);
        self
    }

    /// Enables `POST /api/admin/retention` (run the retention pass now).
    pub fn with_retention(mut self, retention: Arc<Retention>) -> Self {
        self.retention = Some(retention);
        self
    }

    /// The axum router with every route (behind the access layer when tokens are set).
    pub fn router(self) -> Router {
        let access = self.access.clone();
        let routes = self.routes();
        match access {
            Some(access) => routes
                .route("/login", get(login_page))
                .route("/api/login", post(login))
                .layer(axum::middleware::from_fn_with_state(
                    access.clone(),
                    require_access,
                ))
                .layer(Extension(access)),
            // No tokens (loopback): whoever reaches the port may do everything, so only
            // requests naming this machine, and no cross-site POST, are served.
            None => routes.layer(axum::middleware::from_fn(open_loopback_guard)),
        }
    }

    fn routes(self) -> Router {
        Router::new()
            .route("/", get(index))
            .route("/assets/app.js", get(app_js))
            .route("/assets/app.css", get(app_css))
            .route("/api/site", get(api_site))
            .route("/api/cameras", get(api_cameras))
            .route("/api/tracks", get(api_tracks))
            .route("/api/alerts", get(api_alerts))
            .route("/api/heat", get(api_heat))
            .route("/api/inventory", get(api_inventory))
            .route("/api/inventory.geojson", get(api_inventory_geojson))
            .route("/api/inventory.csv", get(api_inventory_csv))
            .route("/api/co2", get(api_co2))
            .route("/api/progress", get(api_progress))
            .route("/api/snapshot", get(api_snapshot))
            .route("/api/events", get(api_events))
            .route("/metrics", get(prometheus))
            .route("/api/whoami", get(whoami))
            .route("/api/logout", post(logout))
            .route("/api/admin/retention", post(admin_retention))
            .with_state(self)
    }

    /// Serves plain HTTP on `listener` until the host shuts down. Loopback only: a listener
    /// on any other address (0.0.0.0 included) is refused here, whoever calls (see
    /// [`security::Security::check_bind`]; beyond loopback use [`Dashboard::serve_tls`]).
    pub async fn serve(self, listener: tokio::net::TcpListener) -> std::io::Result<()> {
        let local = listener.local_addr()?;
        if !local.ip().is_loopback() {
            return Err(std::io::Error::new(
                std::io::ErrorKind::PermissionDenied,
                format!(
                    "refusing to serve the dashboard over plain HTTP on {local} (beyond \
                     loopback): bind 127.0.0.1, or serve TLS with tokens"
                ),
            ));
        }
        let handle = self.handle.clone();
        let app = self
            .router()
            .into_make_service_with_connect_info::<PeerAddr>();
        axum::serve(listener, app)
            .with_graceful_shutdown(async move { handle.stopped().await })
            .await
    }

    /// Serves HTTPS on `listener` with `tls` until the host shuts down; a connection that
    /// does not complete a TLS handshake is closed without a byte of HTTP.
    pub async fn serve_tls(
        self,
        listener: tokio::net::TcpListener,
        tls: Arc<rustls::ServerConfig>,
    ) -> std::io::Result<()> {
        let handle = self.handle.clone();
        let listener = tls::TlsListener::new(listener, tls)?;
        let app = self
            .router()
            .layer(axum::middleware::map_response(strict_transport))
            .into_make_service_with_connect_info::<PeerAddr>();
        axum::serve(listener, app)
            .with_graceful_shutdown(async move { handle.stopped().await })
            .await
    }

    fn snapshot(&self) -> DashboardSnapshot {
        let snap = self.handle.snapshot();
        DashboardSnapshot::build(&snap, self.handle.site(), &self.site, self.co2.report())
    }
}

async fn index() -> Html<&'static str> {
    Html(include_str!("assets/index.html"))
}

async fn app_js() -> Response {
    (
        [(header::CONTENT_TYPE, "text/javascript; charset=utf-8")],
        include_str!("assets/app.js"),
    )
        .into_response()
}

async fn app_css() -> Response {
    (
        [(header::CONTENT_TYPE, "text/css; charset=utf-8")],
        include_str!("assets/app.css"),
    )
        .into_response()
}

async fn api_site(State(d): State<Dashboard>) -> Json<SiteView> {
    Json((*d.site).clone())
}

async fn api_cameras(State(d): State<Dashboard>) -> Json<Vec<CameraRow>> {
    let snap = d.handle.snapshot();
    Json(views::camera_rows(&snap, d.handle.site()))
}

async fn api_tracks(State(d): State<Dashboard>) -> Json<Vec<crate::snapshot::TrackView>> {
    Json(views::confirmed_tracks(&d.handle.snapshot()))
}

async fn api_alerts(State(d): State<Dashboard>) -> Json<Vec<crate::snapshot::Alert>> {
    Json(d.handle.snapshot().alerts)
}

async fn api_heat(State(d): State<Dashboard>) -> Json<Vec<crate::snapshot::HeatSourceView>> {
    Json(d.handle.snapshot().heat_sources)
}

async fn api_inventory(State(d): State<Dashboard>) -> Json<Vec<crate::snapshot::InventoryItem>> {
    Json(d.handle.snapshot().inventory)
}

/// Construction progress per design element from the cameras (`null`: no design model).
async fn api_progress(State(d): State<Dashboard>) -> Json<Option<crate::progress::ProgressReport>> {
    Json(d.handle.progress())
}

async fn api_inventory_geojson(State(d): State<Dashboard>) -> Response {
    (
        [(header::CONTENT_TYPE, "application/geo+json")],
        d.handle.inventory_geojson().to_string(),
    )
        .into_response()
}

async fn api_inventory_csv(State(d): State<Dashboard>) -> Response {
    (
        [(header::CONTENT_TYPE, "text/csv; charset=utf-8")],
        d.handle.inventory_csv(),
    )
        .into_response()
}

async fn api_co2(State(d): State<Dashboard>) -> Response {
    match d.co2.report() {
        Ok(report) => Json(report).into_response(),
        Err(e) => (
            StatusCode::SERVICE_UNAVAILABLE,
            format!("CO2 report unavailable: {e}"),
        )
            .into_response(),
    }
}

async fn api_snapshot(State(d): State<Dashboard>) -> Json<DashboardSnapshot> {
    Json(d.snapshot())
}

/// Live snapshots every [`LIVE_PERIOD`]. With tokens, the credential the stream was opened
/// with is checked again on every tick: a removed or changed token, an ended or expired
/// session ends the stream (the client must log in again).
async fn api_events(
    State(d): State<Dashboard>,
    principal: Option<Extension<Principal>>,
    credential: Option<Extension<Credential>>,
) -> Sse<impl futures_util::Stream<Item = Result<Event, Infallible>>> {
    let mut interval = tokio::time::interval(LIVE_PERIOD);
    interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let guard = match (d.access.clone(), principal, credential) {
        (Some(access), Some(Extension(p)), Some(Extension(c))) => Some((access, p, c)),
        _ => None,
    };
    let open = d.access.is_none();
    let stream = futures_util::stream::unfold(
        (d, interval, guard),
        move |(d, mut interval, guard)| async move {
            interval.tick().await;
            match &guard {
                Some((access, p, c)) if access.still_valid(c, p) => {}
                // Tokens are configured but the credential is gone (or was never recorded).
                Some(_) => return None,
                None if !open => return None,
                None => {}
            }
            let body = serde_json::to_string(&d.snapshot()).unwrap_or_else(|_| "{}".into());
            Some((
                Ok(Event::default().event("snapshot").data(body)),
                (d, interval, guard),
            ))
        },
    );
    Sse::new(stream).keep_alive(KeepAlive::default())
}

async fn prometheus(State(d): State<Dashboard>) -> Response {
    let snap = d.handle.snapshot();
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        metrics::render(&snap),
    )
        .into_response()
}

async fn strict_transport(mut res: Response) -> Response {
    res.headers_mut().insert(
        header::STRICT_TRANSPORT_SECURITY,
        HeaderValue::from_static("max-age=31536000"),
    );
    res
}

fn peer_ip(req: &Request) -> std::net::IpAddr {
    req.extensions()
        .get::<ConnectInfo<PeerAddr>>()
        .map(|c| c.0 .0.ip())
        .unwrap_or(std::net::IpAddr::V4(std::net::Ipv4Addr::UNSPECIFIED))
}

fn denied(status: StatusCode, why: &str) -> Response {
    let mut res = (status, Json(serde_json::json!({ "error": why }))).into_response();
    if status == StatusCode::UNAUTHORIZED {
        res.headers_mut().insert(
            header::WWW_AUTHENTICATE,
            HeaderValue::from_static("Bearer realm=\"site-vision\""),
        );
    }
    res
}

/// The access layer: the login page and `POST /api/login` are open; everything else needs a
/// bearer token or a session cookie; `/api/admin/*` needs the admin role. A browser page
/// without credentials is sent to `/login`; an API call gets 401.
async fn require_access(State(access): State<Access>, mut req: Request, next: Next) -> Response {
    let path = req.uri().path();
    if path == "/login" || path == "/api/login" {
        return next.run(req).await;
    }
    let is_api = path.starts_with("/api/") || path == "/metrics";
    let admin_only = path.starts_with("/api/admin/");
    let ip = peer_ip(&req);
    let bearer = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(auth::bearer)
        .map(str::to_string);
    let session = req
        .headers()
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .find_map(|c| auth::cookie(c, auth::SESSION_COOKIE).map(str::to_string));
    // A live session or a cached token is accepted before the failure limit: an attacker
    // sharing the office's NAT address cannot lock the office screen out. Only attempts that
    // reach argon2 or name an unknown id are limited and counted ([`Access::authenticate`]);
    // a stale session cookie (expired, or from before a host restart) is a 256-bit random
    // id nobody guesses, and counting it would lock the screen out of the login it is sent
    // to.
    let session_ok = session
        .as_deref()
        .and_then(|id| access.session_credential(id).ok());
    let result = match (session_ok, bearer) {
        (Some(ok), _) => Ok(ok),
        (None, Some(token)) => access.authenticate(&token, ip).await,
        (None, None) if session.is_some() => Err(Denied::Invalid),
        (None, None) => Err(Denied::Missing),
    };
    match result {
        Ok((principal, credential)) => {
            if admin_only && principal.role != Role::Admin {
                return denied(StatusCode::FORBIDDEN, "this route needs the admin role");
            }
            req.extensions_mut().insert(principal);
            req.extensions_mut().insert(credential);
            next.run(req).await
        }
        Err(Denied::RateLimited) => rate_limited(),
        Err(Denied::Busy) => busy(),
        Err(_) => {
            if is_api {
                denied(
                    StatusCode::UNAUTHORIZED,
                    "a valid bearer token or session is required",
                )
            } else {
                (StatusCode::SEE_OTHER, [(header::LOCATION, "/login")]).into_response()
            }
        }
    }
}

fn rate_limited() -> Response {
    denied(
        StatusCode::TOO_MANY_REQUESTS,
        "too many failed attempts from this address; retry in a minute",
    )
}

fn busy() -> Response {
    let mut res = denied(
        StatusCode::SERVICE_UNAVAILABLE,
        "a token is being verified; retry in a second",
    );
    res.headers_mut()
        .insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
    res
}

/// The host part of a `Host` header value (`name`, `1.2.3.4`, `[::1]`; the port dropped).
fn host_name(host: &str) -> &str {
    let host = host.trim();
    if let Some(rest) = host.strip_prefix('[') {
        return match rest.split_once(']') {
            Some((inner, _)) => inner,
            None => host,
        };
    }
    host.split_once(':').map_or(host, |(name, _)| name)
}

/// Whether a `Host` header names this machine by its loopback name or address.
fn is_loopback_host(host: &str) -> bool {
    let name = host_name(host);
    name.eq_ignore_ascii_case("localhost") || name == "127.0.0.1" || name == "::1"
}

/// Open mode (no tokens, loopback): a page of another site must not reach the dashboard
/// through the user's browser. DNS rebinding (an attacker's name resolving to 127.0.0.1)
/// is refused by the `Host` check (only `localhost`, `127.0.0.1`, `[::1]`, any port); a
/// cross-site POST by requiring a same-origin `Origin`, or no `Origin` and a JSON content
/// type (which a cross-site form cannot send without a CORS preflight, which is never
/// answered).
async fn open_loopback_guard(req: Request, next: Next) -> Response {
    let host = req
        .headers()
        .get(header::HOST)
        .and_then(|v| v.to_str().ok())
        .map(str::to_string)
        .or_else(|| req.uri().authority().map(|a| a.to_string()));
    let Some(host) = host.filter(|h| is_loopback_host(h)) else {
        return denied(
            StatusCode::FORBIDDEN,
            "without tokens the dashboard answers only to localhost, 127.0.0.1 or [::1]",
        );
    };
    if req.method() == axum::http::Method::POST {
        let origin = req
            .headers()
            .get(header::ORIGIN)
            .map(|v| v.to_str().unwrap_or("invalid"));
        let allowed = match origin {
            Some(o) => {
                let rest = o
                    .strip_prefix("http://")
                    .or_else(|| o.strip_prefix("https://"));
                rest.is_some_and(|r| r.eq_ignore_ascii_case(&host))
            }
            None => req
                .headers()
                .get(header::CONTENT_TYPE)
                .and_then(|v| v.to_str().ok())
                .and_then(|v| v.split(';').next())
                .is_some_and(|t| t.trim().eq_ignore_ascii_case("application/json")),
        };
        if !allowed {
            return denied(
                StatusCode::FORBIDDEN,
                "a POST needs a same-origin Origin header, or no Origin and \
                 Content-Type: application/json",
            );
        }
    }
    next.run(req).await
}

async fn login_page() -> Html<&'static str> {
    Html(include_str!("assets/login.html"))
}

/// Body of `POST /api/login`.
#[derive(serde::Deserialize)]
struct LoginBody {
    token: String,
}

fn session_cookie(value: &str, max_age_s: u64) -> String {
    format!(
        "{}={value}; Path=/; HttpOnly; Secure; SameSite=Strict; Max-Age={max_age_s}",
        auth::SESSION_COOKIE
    )
}

async fn login(Extension(access): Extension<Access>, req: Request) -> Response {
    let ip = peer_ip(&req);
    // Small body: a token is ~80 bytes.
    let bytes = match axum::body::to_bytes(req.into_body(), 4096).await {
        Ok(b) => b,
        Err(_) => return denied(StatusCode::PAYLOAD_TOO_LARGE, "login body too large"),
    };
    let Ok(body) = serde_json::from_slice::<LoginBody>(&bytes) else {
        return denied(StatusCode::BAD_REQUEST, "expected {\"token\": \"sv1.…\"}");
    };
    // A cached token logs in before the failure limit applies; anything else is limited
    // and counted before argon2 runs ([`Access::authenticate`]).
    match access.authenticate(body.token.trim(), ip).await {
        Ok((principal, _)) => {
            // The token's line may have changed since it verified: no session then.
            let Ok(id) = access.start_session(principal.clone()) else {
                return denied(StatusCode::UNAUTHORIZED, "token not accepted");
            };
            let cookie = session_cookie(&id, access.session_ttl().as_secs());
            (
                [(header::SET_COOKIE, cookie)],
                Json(serde_json::json!({ "name": principal.name, "role": principal.role })),
            )
                .into_response()
        }
        Err(Denied::RateLimited) => rate_limited(),
        Err(Denied::Busy) => busy(),
        Err(_) => denied(StatusCode::UNAUTHORIZED, "token not accepted"),
    }
}

async fn logout(access: Option<Extension<Access>>, req: Request) -> Response {
    if let Some(Extension(access)) = access {
        for c in req.headers().get_all(header::COOKIE) {
            if let Some(id) = c
                .to_str()
                .ok()
                .and_then(|c| auth::cookie(c, auth::SESSION_COOKIE))
            {
                access.end_session(id);
            }
        }
    }
    (
        [(header::SET_COOKIE, session_cookie("", 0))],
        StatusCode::NO_CONTENT,
    )
        .into_response()
}

async fn whoami(principal: Option<Extension<Principal>>) -> Json<Principal> {
    Json(match principal {
        Some(Extension(p)) => p,
        // No tokens configured (loopback): whoever reaches the port may do everything.
        None => Principal {
            id: String::new(),
            name: "loopback".into(),
            role: Role::Admin,
            via: "none",
        },
    })
}

async fn admin_retention(State(d): State<Dashboard>) -> Response {
    let Some(retention) = d.retention.clone() else {
        return denied(
            StatusCode::NOT_FOUND,
            "retention is not scheduled by this host",
        );
    };
    match tokio::task::spawn_blocking(move || retention.run_now()).await {
        Ok(Ok(report)) => Json(report).into_response(),
        Ok(Err(e)) => denied(StatusCode::INTERNAL_SERVER_ERROR, &e.to_string()),
        Err(e) => denied(StatusCode::INTERNAL_SERVER_ERROR, &e.to_string()),
    }
}
