//! The watcher's HTTP side, read-only: the page, `/api/snapshot`, `/events` (server-sent
//! events) and `/frame/SPACE/{world,agent}.png`. A bad request gets a 4xx and a sentence.

use std::collections::BTreeMap;
use std::convert::Infallible;
use std::sync::{Arc, Mutex};

use axum::Router;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderValue, Method, StatusCode, Uri, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::get;
use coin_env::ObservationSpace;
use futures_util::stream::{self, Stream, StreamExt};
use tokio::sync::watch;

use crate::frames::{Frames, Which};
use crate::model::Model;

const PAGE: &str = include_str!("page.html");

/// What every client is sent on each read of the graph: the snapshot, and the curves with
/// their version (sent to a client only when they changed since it was last sent them).
#[derive(Clone, Default)]
pub struct Tick {
    pub snapshot: Arc<String>,
    pub runs_version: u64,
    pub runs: Arc<String>,
}

pub struct Shared {
    pub graph: String,
    pub model: Arc<Mutex<Model>>,
    pub frames: Mutex<Frames>,
    pub tick: watch::Sender<Tick>,
}

impl Shared {
    fn model(&self) -> std::sync::MutexGuard<'_, Model> {
        self.model.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Sends the clients the model as it is now; nothing when none is connected.
    pub fn publish(&self) {
        if self.tick.receiver_count() == 0 {
            return;
        }
        let m = self.model();
        let snapshot = Arc::new(serde_json::to_string(&m.snapshot()).expect("a snapshot serializes"));
        let old = self.tick.borrow().clone();
        let (runs_version, runs) = if old.runs_version == m.runs_version && !old.runs.is_empty() {
            (old.runs_version, old.runs)
        } else {
            (m.runs_version, Arc::new(serde_json::to_string(&m.curves()).expect("curves serialize")))
        };
        drop(m);
        self.tick.send_replace(Tick { snapshot, runs_version, runs });
    }

    /// The snapshot with the whole steps/s history and every run's curves.
    fn full(&self) -> serde_json::Value {
        let m = self.model();
        let mut v = serde_json::to_value(m.snapshot()).expect("a snapshot serializes");
        v["rate"] = serde_json::to_value(m.rate_history()).expect("numbers serialize");
        v["runs"] = serde_json::to_value(m.curves()).expect("curves serialize");
        v
    }
}

/// A refused request: its status and the sentence that says why.
pub struct Refusal(StatusCode, String);

impl IntoResponse for Refusal {
    fn into_response(self) -> Response {
        (self.0, [(header::CONTENT_TYPE, "text/plain; charset=utf-8")], format!("{}\n", self.1)).into_response()
    }
}

/// Refuses query parameters other than `allowed`, and a `graph` other than the watched one.
fn check_query(q: &BTreeMap<String, String>, allowed: &[&str], shared: &Shared, path: &str) -> Result<(), Refusal> {
    if let Some(k) = q.keys().find(|k| !allowed.contains(&k.as_str())) {
        return Err(Refusal(StatusCode::BAD_REQUEST, format!("unknown query parameter '{k}': {path} takes {}", allowed.join(", "))));
    }
    match q.get("graph") {
        Some(g) if *g != shared.graph => {
            Err(Refusal(StatusCode::NOT_FOUND, format!("this watcher shows graph '{}', not '{g}'; watch that one with `coin watch --graph {g}`", shared.graph)))
        }
        _ => Ok(()),
    }
}

pub fn router(shared: Arc<Shared>) -> Router {
    Router::new()
        .route("/", get(page))
        .route("/api/snapshot", get(snapshot))
        .route("/events", get(events))
        .route("/frame/{space}/{which}", get(frame))
        .fallback(not_found)
        .method_not_allowed_fallback(read_only)
        .with_state(shared)
}

async fn page() -> Html<&'static str> {
    Html(PAGE)
}

async fn snapshot(State(shared): State<Arc<Shared>>, Query(q): Query<BTreeMap<String, String>>) -> Result<Response, Refusal> {
    check_query(&q, &["graph"], &shared, "/api/snapshot")?;
    Ok(([(header::CONTENT_TYPE, "application/json"), (header::CACHE_CONTROL, "no-store")], shared.full().to_string()).into_response())
}

async fn events(
    State(shared): State<Arc<Shared>>,
    Query(q): Query<BTreeMap<String, String>>,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, Refusal> {
    check_query(&q, &["graph"], &shared, "/events")?;
    let rx = shared.tick.subscribe();
    let first = Event::default().event("snapshot").data(shared.full().to_string());
    // The whole snapshot first, then a tick per read of the graph, and the curves when they change.
    let stream = stream::unfold((rx, Some(first), u64::MAX), |(mut rx, first, sent)| async move {
        if let Some(f) = first {
            let version = rx.borrow_and_update().runs_version;
            return Some((vec![f], (rx, None, version)));
        }
        rx.changed().await.ok()?;
        let t = rx.borrow_and_update().clone();
        let mut out = vec![Event::default().event("tick").data(t.snapshot.as_str())];
        if t.runs_version != sent && !t.runs.is_empty() {
            out.push(Event::default().event("runs").data(t.runs.as_str()));
        }
        Some((out, (rx, None, t.runs_version)))
    })
    .flat_map(stream::iter)
    .map(Ok);
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()))
}

async fn frame(
    State(shared): State<Arc<Shared>>,
    Path((space, which)): Path<(String, String)>,
    Query(q): Query<BTreeMap<String, String>>,
) -> Result<Response, Refusal> {
    let path = format!("/frame/{space}/{which}");
    check_query(&q, &["graph", "env", "step"], &shared, &path)?;
    let space: ObservationSpace = space.parse().map_err(|e| Refusal(StatusCode::BAD_REQUEST, format!("{path}: {e}")))?;
    let which: Which = which.parse().map_err(|e| Refusal(StatusCode::NOT_FOUND, format!("{path}: {e}")))?;
    let (live, image_size) = {
        let m = shared.model();
        (m.live(space), m.image_size())
    };
    let Some((_, l, state)) = live else {
        return Err(Refusal(StatusCode::NOT_FOUND, format!("graph '{}' has no running episode of {space} now", shared.graph)));
    };
    let png = shared
        .frames
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .png(space, which, (l.env, l.step), &state, image_size.unwrap_or(64))
        .map_err(|e| Refusal(StatusCode::INTERNAL_SERVER_ERROR, format!("{path}: {e:#}")))?;
    let mut r = png.into_response();
    r.headers_mut().insert(header::CONTENT_TYPE, HeaderValue::from_static("image/png"));
    r.headers_mut().insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    Ok(r)
}

async fn not_found(uri: Uri) -> Refusal {
    Refusal(StatusCode::NOT_FOUND, format!("nothing at '{}': the watcher serves /, /api/snapshot, /events and /frame/SPACE/world.png or agent.png", uri.path()))
}

async fn read_only(method: Method, uri: Uri) -> Refusal {
    Refusal(StatusCode::METHOD_NOT_ALLOWED, format!("the watcher is read-only: {method} {} is not served, only GET", uri.path()))
}
