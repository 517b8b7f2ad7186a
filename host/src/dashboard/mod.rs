//! The site-office view: a dashboard page (all assets built into the binary), the JSON API
//! behind it, live updates over Server-Sent Events and Prometheus `/metrics`.
//!
//! The API is documented in `host/API.md`. Every route reads the host's [`HostHandle`]; the
//! CO2 figures come from a [`Co2Source`] (the host's live ledger), so the page shows exactly
//! what `/api/co2` returns.

mod metrics;
mod views;

pub use views::{CameraRow, DashboardSnapshot, SiteView, ZoneOutline};

use crate::HostHandle;
use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use std::convert::Infallible;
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
}

impl Dashboard {
    /// A dashboard over a running host.
    pub fn new(handle: HostHandle, co2: Arc<dyn Co2Source>) -> Self {
        let site = Arc::new(SiteView::from_site(handle.site()));
        Self { handle, co2, site }
    }

    /// The axum router with every route.
    pub fn router(self) -> Router {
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
            .route("/api/snapshot", get(api_snapshot))
            .route("/api/events", get(api_events))
            .route("/metrics", get(prometheus))
            .with_state(self)
    }

    /// Serves on `listener` until the host shuts down.
    pub async fn serve(self, listener: tokio::net::TcpListener) -> std::io::Result<()> {
        let handle = self.handle.clone();
        axum::serve(listener, self.router())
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

async fn api_events(
    State(d): State<Dashboard>,
) -> Sse<impl futures_util::Stream<Item = Result<Event, Infallible>>> {
    let mut interval = tokio::time::interval(LIVE_PERIOD);
    interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let stream = futures_util::stream::unfold((d, interval), |(d, mut interval)| async move {
        interval.tick().await;
        let body = serde_json::to_string(&d.snapshot()).unwrap_or_else(|_| "{}".into());
        Some((
            Ok(Event::default().event("snapshot").data(body)),
            (d, interval),
        ))
    });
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
