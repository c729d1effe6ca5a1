//! The console's HTTPS shell: routes, login and CSRF checks on every request, security headers
//! on every response, the live overview pushed as server-sent events, and the operator's
//! actions as `POST /api/action/<name>` calls on the [`SessionHub`] (acting as the logged-in
//! operator, so every change is audited under their name). It decides nothing itself: every
//! rule is the hub's, exactly as for the gRPC service.

use std::collections::{BTreeMap, VecDeque};
use std::convert::Infallible;
use std::future::Future;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use axum::Router;
use axum::body::Bytes;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, Uri, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use serde::Deserialize;
use serde_json::{Value, json};
use surgnav_core::manual::Axis;
use surgnav_core::session::{
    CaptureLandmark, Method, Nudge, PrintScaleSource, StartCalibration, StartCameraCalibration,
    StartPrintScale, StartTimeOffset,
};
use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;
use tonic::transport::server::Connected;
use tracing::{info, warn};

use super::camera::{self, CameraViews};
use super::login::{self, LoginPolicy, Logins, Refusal, RequestFacts};
use super::login_store::LoginStore;
use super::scene;
use super::view::{self, LatestUpdate};
use crate::auth::OperatorToken;
use crate::control_listener::{self, ListenerLimits, OperatorConnection};
use crate::recording::{Recorder, RecorderError};
use crate::session::audit::Actor;
use crate::session::device_step::DeviceStepKind;
use crate::session::state::ErrorClass;
use crate::session::{SessionError, SessionHub};
use crate::stream::StreamHandle;

const INDEX_HTML: &str = include_str!("assets/index.html");
const CONSOLE_JS: &str = include_str!("assets/console.js");
const CONSOLE_CSS: &str = include_str!("assets/console.css");

/// What the page may load and where it may connect: only this server; no inline script, no
/// frames around it.
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; connect-src 'self'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'";

/// How the console runs.
#[derive(Debug, Clone, Copy)]
pub struct ConsoleConfig {
    pub login: LoginPolicy,
    /// Pages are sent the overview at most this often (a burst of changes is one push).
    pub min_push_interval: Duration,
    /// And at least this often, changed or not (headset counters, the page's liveness check).
    pub max_push_interval: Duration,
    pub listener: ListenerLimits,
}

impl Default for ConsoleConfig {
    fn default() -> Self {
        Self {
            login: LoginPolicy::default(),
            // 20 pushes a second at most: faster than a person reads, slow enough that ten open
            // pages cost the server little.
            min_push_interval: Duration::from_millis(50),
            // The page calls the connection lost after 1.5 s without a message.
            max_push_interval: Duration::from_millis(500),
            listener: ListenerLimits::default(),
        }
    }
}

/// Updates kept per headset to measure its update rate.
const RATE_WINDOW: usize = 16;

/// The console of one server; cheap to clone.
#[derive(Clone)]
pub struct Console {
    inner: Arc<Inner>,
}

struct Inner {
    hub: SessionHub,
    streaming: Option<StreamHandle>,
    /// The server's MCAP recorder, for the recording buttons.
    recorder: Option<Recorder>,
    /// The headsets' newest frames, for the live camera view.
    camera: Option<CameraViews>,
    token: OperatorToken,
    logins: Logins,
    /// Where the logins are written down, so that a restart keeps them (`None`: in memory).
    login_store: Option<LoginStore>,
    config: ConsoleConfig,
    /// The newest update of each headset of the default session, with recent arrival times.
    latest: Mutex<BTreeMap<String, (LatestUpdate, VecDeque<i64>)>>,
    /// The application's models as the 3D view draws them (JSON), made on first request.
    models: tokio::sync::OnceCell<Bytes>,
    /// Bumped by every change a page should see.
    changed: watch::Sender<u64>,
    /// Ends the pushes of the running [`serve`], so open pages never hold up its shutdown.
    shutdown: Mutex<CancellationToken>,
}

impl std::fmt::Debug for Console {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Console").finish_non_exhaustive()
    }
}

impl Console {
    /// The console of `hub`'s sessions; operators log in with `token`.
    pub fn new(hub: SessionHub, token: OperatorToken, config: ConsoleConfig) -> Self {
        Self {
            inner: Arc::new(Inner {
                hub,
                streaming: None,
                recorder: None,
                camera: None,
                token,
                logins: Logins::new(config.login),
                login_store: None,
                config,
                latest: Mutex::new(BTreeMap::new()),
                models: tokio::sync::OnceCell::new(),
                changed: watch::channel(0).0,
                shutdown: Mutex::new(CancellationToken::new()),
            }),
        }
    }

    /// Shows the headset endpoint's headsets and counters. Call before [`serve`].
    pub fn with_streaming(mut self, handle: StreamHandle) -> Self {
        if let Some(inner) = Arc::get_mut(&mut self.inner) {
            inner.streaming = Some(handle);
        } else {
            warn!("console: headset endpoint not shown (the console is already shared)");
        }
        self
    }

    /// Starts and stops `recorder` (the one `surgnav record` drives) and shows its state.
    /// Call before [`serve`].
    pub fn with_recorder(mut self, recorder: Recorder) -> Self {
        if let Some(inner) = Arc::get_mut(&mut self.inner) {
            inner.recorder = Some(recorder);
        } else {
            warn!("console: recorder not shown (the console is already shared)");
        }
        self
    }

    /// Shows the headsets' frames kept by the [`super::camera::CameraTap`] around the
    /// server's processors (the live camera view). Call before [`serve`].
    pub fn with_camera_views(mut self, views: CameraViews) -> Self {
        if let Some(inner) = Arc::get_mut(&mut self.inner) {
            inner.camera = Some(views);
        } else {
            warn!("console: camera view not shown (the console is already shared)");
        }
        self
    }

    /// Keeps the logins in `state_dir` (see [`super::login_store`]) and takes up those a
    /// previous server left there that have not expired, so that open pages go on after a
    /// restart without a new login. Call before [`serve`].
    pub fn with_state_dir(mut self, state_dir: &std::path::Path) -> Self {
        let now_ns = self.now_ns();
        if let Some(inner) = Arc::get_mut(&mut self.inner) {
            let store = LoginStore::new(state_dir);
            let now_unix_ms = u64::try_from(now_ns / 1_000_000).unwrap_or(0);
            inner.logins = store.load(inner.config.login, now_ns, now_unix_ms);
            inner.login_store = Some(store);
        } else {
            warn!("console: logins not kept on disk (the console is already shared)");
        }
        self
    }

    /// Writes the logins down if they changed since last written, off the async threads; the
    /// handle says when it is done. A write that fails is logged: the logins live on in
    /// memory, and only a restart would lose them.
    fn save_logins(&self) -> Option<tokio::task::JoinHandle<()>> {
        let store = self.inner.login_store.as_ref()?;
        if !store.due(&self.inner.logins) {
            return None;
        }
        let console = self.clone();
        Some(tokio::task::spawn_blocking(move || {
            if let Some(store) = &console.inner.login_store
                && let Err(e) = store.save(&console.inner.logins)
            {
                warn!("console: logins not written down (a restart would end them): {e}");
            }
        }))
    }

    /// The overview a page is sent now.
    pub fn overview(&self) -> view::Overview {
        let inner = &self.inner;
        let hub = &inner.hub;
        let now_ns = hub.clock().now_ns();
        let session_id = hub.default_session().to_owned();
        let snapshot = match hub.snapshot(&session_id) {
            Ok(s) => s,
            Err(e) => {
                // The default session always exists; if it ever does not, say so on the page.
                warn!("console: no snapshot of {session_id}: {e}");
                return view::Overview {
                    application: hub.application().name.clone(),
                    server_unix_ms: 0,
                    sessions: Vec::new(),
                    session: view::SessionView {
                        session_id,
                        case_id: None,
                        restored_not_in_force: false,
                        unsaved: false,
                        file: None,
                        calibrations: Vec::new(),
                        landmarks: Vec::new(),
                        stale_landmarks: Vec::new(),
                        registration: None,
                        registration_accepted_unix_ms: None,
                        pending_registration: None,
                        verifications: Vec::new(),
                        active: Vec::new(),
                        landmark_ids: Vec::new(),
                        tool_ids: Vec::new(),
                    },
                    headsets: Vec::new(),
                    bodies: Vec::new(),
                    recording: None,
                    alarms: vec![view::Alarm {
                        severity: view::Severity::Critical,
                        key: "no_session".to_owned(),
                        text: e.to_string(),
                    }],
                };
            }
        };
        let unsaved = hub.unsaved(&session_id).unwrap_or(true);
        let headsets = inner
            .streaming
            .as_ref()
            .map(StreamHandle::headsets)
            .unwrap_or_default();
        let devices = headsets
            .iter()
            .filter_map(|h| {
                let snapshot = hub.device_snapshot(&h.device_id).ok()?;
                let misses = hub.device(&h.device_id).compensation_misses();
                Some((h.device_id.clone(), (snapshot, misses)))
            })
            .collect();
        let latest = self.latest_updates();
        let sessions = match &inner.streaming {
            Some(s) => s.sessions(),
            None => hub
                .session_ids()
                .into_iter()
                .map(|s| (s, Vec::new()))
                .collect(),
        };
        let application = hub.application();
        let recording = inner.recorder.as_ref().map(Recorder::status);
        view::overview(&view::Inputs {
            application: &application.name,
            now_ns,
            sessions,
            snapshot: &snapshot,
            unsaved,
            headsets: &headsets,
            devices: &devices,
            latest: &latest,
            landmark_ids: application
                .landmarks
                .iter()
                .map(|l| l.name.clone())
                .collect(),
            tool_ids: application.tools.iter().map(|t| t.name.clone()).collect(),
            recording: recording.as_ref(),
        })
    }

    /// What the live 3D view draws now (see [`scene`]): the default session's registration and
    /// captures, each headset's newest update and camera pose, in the reference frame.
    /// Each headset's newest update, copied out of the lock.
    fn latest_updates(&self) -> BTreeMap<String, LatestUpdate> {
        self.inner
            .latest
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .iter()
            .map(|(id, (l, _))| (id.clone(), l.clone()))
            .collect()
    }

    pub fn scene(&self) -> scene::Scene {
        let inner = &self.inner;
        let hub = &inner.hub;
        let application = hub.application();
        let snapshot = hub.snapshot(hub.default_session()).ok();
        let latest = self.latest_updates();
        let cameras = inner
            .camera
            .as_ref()
            .map(CameraViews::camera_poses)
            .unwrap_or_default();
        scene::scene(&scene::SceneInputs {
            application,
            registration: snapshot
                .as_ref()
                .and_then(|s| s.record.registration.as_ref()),
            registration_held: snapshot.as_ref().is_some_and(|s| s.held),
            landmarks: snapshot
                .as_ref()
                .map(|s| s.record.landmarks.as_slice())
                .unwrap_or_default(),
            latest: &latest,
            cameras: &cameras,
            now_ns: hub.clock().now_ns(),
        })
    }

    /// Follows the default session: its steps' progress and its headsets' updates.
    fn follow(&self) {
        let hub = &self.inner.hub;
        let session_id = hub.default_session().to_owned();
        let (Ok(mut updates), Ok(mut steps)) = (
            hub.watch_tracking(&session_id),
            hub.watch_steps(&session_id),
        ) else {
            warn!("console: the default session cannot be followed");
            return;
        };
        let console = self.clone();
        tokio::spawn(async move {
            let shutdown = console.shutdown();
            loop {
                tokio::select! {
                    received = updates.recv() => match received {
                        Ok((device_id, update)) => console.keep_update(device_id, update),
                        Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {}
                        Err(tokio::sync::broadcast::error::RecvError::Closed) => return,
                    },
                    changed = steps.changed() => if changed.is_err() { return },
                    () = shutdown.cancelled() => return,
                }
                console.inner.changed.send_modify(|n| *n += 1);
            }
        });
    }

    fn keep_update(&self, device_id: String, update: surgnav_core::update::TrackingUpdate) {
        let received_ns = self.inner.hub.clock().now_ns();
        let mut latest = self
            .inner
            .latest
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        let entry = latest.entry(device_id).or_insert_with(|| {
            (
                LatestUpdate {
                    update: update.clone(),
                    received_ns,
                    rate_hz: None,
                },
                VecDeque::new(),
            )
        });
        let (kept, arrivals) = entry;
        arrivals.push_back(received_ns);
        while arrivals.len() > RATE_WINDOW {
            arrivals.pop_front();
        }
        let rate_hz = match (arrivals.front(), arrivals.back()) {
            (Some(first), Some(last)) if last > first => {
                Some((arrivals.len() - 1) as f64 * 1e9 / (last - first) as f64)
            }
            _ => None,
        };
        *kept = LatestUpdate {
            update,
            received_ns,
            rate_hz,
        };
    }

    fn shutdown(&self) -> CancellationToken {
        self.inner
            .shutdown
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone()
    }

    fn now_ns(&self) -> i64 {
        self.inner.hub.clock().now_ns()
    }

    /// The login a request belongs to, or the response that refuses it.
    fn authorise(
        &self,
        headers: &HeaderMap,
        uri: &Uri,
        changes_state: bool,
    ) -> Result<login::Login, Response> {
        let facts = facts(headers, uri);
        let checked = self
            .inner
            .logins
            .check(&facts, changes_state, self.now_ns())
            .map_err(refused);
        // A use worth writing down, or logins expired: written in the background.
        let _ = self.save_logins();
        checked
    }
}

fn header_str<'a>(headers: &'a HeaderMap, name: &str) -> Option<&'a str> {
    headers.get(name).and_then(|v| v.to_str().ok())
}

fn facts<'a>(headers: &'a HeaderMap, uri: &'a Uri) -> RequestFacts<'a> {
    RequestFacts {
        host: header_str(headers, "host").or_else(|| uri.authority().map(|a| a.as_str())),
        origin: header_str(headers, "origin"),
        sec_fetch_site: header_str(headers, "sec-fetch-site"),
        login_id: header_str(headers, "cookie").and_then(login::login_id_from_cookies),
        csrf: header_str(headers, login::CSRF_HEADER),
    }
}

fn error(status: StatusCode, message: impl Into<String>) -> Response {
    (status, axum::Json(json!({ "error": message.into() }))).into_response()
}

fn refused(refusal: Refusal) -> Response {
    let status = match refusal {
        Refusal::NotLoggedIn => StatusCode::UNAUTHORIZED,
        Refusal::CrossOrigin { .. }
        | Refusal::CrossSite { .. }
        | Refusal::MissingCsrf
        | Refusal::WrongCsrf => StatusCode::FORBIDDEN,
    };
    error(status, refusal.to_string())
}

/// The one place a session refusal becomes an HTTP status; the message is the refusal's text.
fn session_refused(e: SessionError) -> Response {
    let status = match e.class() {
        ErrorClass::InvalidArgument => StatusCode::BAD_REQUEST,
        ErrorClass::NotFound => StatusCode::NOT_FOUND,
        ErrorClass::FailedPrecondition => StatusCode::CONFLICT,
        ErrorClass::Unavailable => StatusCode::SERVICE_UNAVAILABLE,
        ErrorClass::PermissionDenied => StatusCode::FORBIDDEN,
    };
    error(status, e.to_string())
}

/// Every response: the content-security policy and the headers that keep the page out of
/// frames, caches and other sites' reach.
async fn secure_headers(mut response: Response) -> Response {
    let headers = response.headers_mut();
    let set = [
        (header::CONTENT_SECURITY_POLICY, CONTENT_SECURITY_POLICY),
        (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
        (header::X_FRAME_OPTIONS, "DENY"),
        (header::REFERRER_POLICY, "no-referrer"),
        (header::CACHE_CONTROL, "no-store"),
        (header::STRICT_TRANSPORT_SECURITY, "max-age=31536000"),
    ];
    for (name, value) in set {
        headers.insert(name, HeaderValue::from_static(value));
    }
    headers.insert(
        "cross-origin-opener-policy",
        HeaderValue::from_static("same-origin"),
    );
    headers.insert(
        "cross-origin-resource-policy",
        HeaderValue::from_static("same-origin"),
    );
    response
}

fn asset(content_type: &'static str, body: &'static str) -> Response {
    ([(header::CONTENT_TYPE, content_type)], body).into_response()
}

fn router(console: Console) -> Router {
    Router::new()
        .route(
            "/",
            get(|| async { asset("text/html; charset=utf-8", INDEX_HTML) }),
        )
        .route(
            "/console.js",
            get(|| async { asset("text/javascript; charset=utf-8", CONSOLE_JS) }),
        )
        .route(
            "/console.css",
            get(|| async { asset("text/css; charset=utf-8", CONSOLE_CSS) }),
        )
        .route("/login", post(log_in))
        .route("/logout", post(log_out))
        .route("/api/me", get(me))
        .route("/api/overview", get(overview))
        .route("/api/events", get(events))
        .route("/api/audit", get(audit))
        .route("/api/action/{name}", post(action))
        .route("/api/camera/{device_id}", get(camera_view))
        .route("/api/scene/models", get(scene_models))
        .route("/api/scene/events", get(scene_events))
        .layer(axum::middleware::map_response(secure_headers))
        .with_state(console)
}

#[derive(Deserialize)]
struct LoginRequest {
    name: String,
    token: String,
}

fn parse<T: serde::de::DeserializeOwned>(body: &Bytes) -> Result<T, Response> {
    serde_json::from_slice(body).map_err(|e| {
        error(
            StatusCode::BAD_REQUEST,
            format!("request body: {e} (expected JSON)"),
        )
    })
}

async fn log_in(
    State(console): State<Console>,
    headers: HeaderMap,
    uri: Uri,
    body: Bytes,
) -> Response {
    // A login is a state change too: another site must not log the browser in.
    if let Err(refusal) = login::same_origin(&facts(&headers, &uri), true) {
        return refused(refusal);
    }
    let request: LoginRequest = match parse(&body) {
        Ok(r) => r,
        Err(response) => return response,
    };
    let matches = console.inner.token.matches(request.token.trim());
    match console
        .inner
        .logins
        .log_in(&request.name, matches, console.now_ns())
    {
        Ok((id, login)) => {
            info!(operator = %login.operator, "console: operator logged in");
            // Written down before the page has its cookie: a restart from now on keeps it.
            if let Some(saved) = console.save_logins() {
                let _ = saved.await;
            }
            (
                [(header::SET_COOKIE, login::cookie(Some(&id)))],
                axum::Json(json!({ "operator": login.operator, "csrf": login.csrf })),
            )
                .into_response()
        }
        Err(e @ login::LoginError::WrongToken) => {
            warn!(name = %request.name, "console: login refused: wrong operator token");
            error(StatusCode::UNAUTHORIZED, e.to_string())
        }
        Err(e @ login::LoginError::BadName { .. }) => error(StatusCode::BAD_REQUEST, e.to_string()),
        Err(e @ login::LoginError::Random(_)) => {
            error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string())
        }
    }
}

async fn log_out(State(console): State<Console>, headers: HeaderMap, uri: Uri) -> Response {
    if let Err(response) = console.authorise(&headers, &uri, true) {
        return response;
    }
    if let Some(id) = header_str(&headers, "cookie").and_then(login::login_id_from_cookies) {
        console.inner.logins.log_out(id);
        if let Some(saved) = console.save_logins() {
            let _ = saved.await;
        }
    }
    (
        [(header::SET_COOKIE, login::cookie(None))],
        axum::Json(json!({})),
    )
        .into_response()
}

async fn me(State(console): State<Console>, headers: HeaderMap, uri: Uri) -> Response {
    match console.authorise(&headers, &uri, false) {
        Ok(login) => {
            axum::Json(json!({ "operator": login.operator, "csrf": login.csrf })).into_response()
        }
        Err(response) => response,
    }
}

async fn overview(State(console): State<Console>, headers: HeaderMap, uri: Uri) -> Response {
    match console.authorise(&headers, &uri, false) {
        Ok(_) => axum::Json(console.overview()).into_response(),
        Err(response) => response,
    }
}

/// How long the camera view waits for a headset's next frame before it shows the last one.
const CAMERA_WAIT: Duration = Duration::from_secs(1);

/// A headset's newest frame with its overlay (see [`camera::encode_view`]); the page asks again
/// for each frame it shows, so a closed view costs the pipeline nothing.
async fn camera_view(
    State(console): State<Console>,
    Path(device_id): Path<String>,
    headers: HeaderMap,
    uri: Uri,
) -> Response {
    if let Err(response) = console.authorise(&headers, &uri, false) {
        return response;
    }
    let Some(views) = console.inner.camera.clone() else {
        return error(
            StatusCode::SERVICE_UNAVAILABLE,
            "this server keeps no camera frames for the console",
        );
    };
    let Some(viewed) = views.newest(&device_id, CAMERA_WAIT).await else {
        return error(
            StatusCode::NOT_FOUND,
            format!("no frame from headset {device_id:?} yet"),
        );
    };
    // Decoding or converting a frame to grey: off the async threads.
    let frame = Arc::clone(&viewed);
    let pixels = tokio::task::spawn_blocking(move || camera::pixels(&frame.frame)).await;
    let encoded = match pixels {
        Ok(Ok((encoding, pixels))) => {
            let overlay = camera::overlay(console.inner.hub.application(), &viewed, encoding);
            Ok(camera::encode_view(&overlay, &pixels).map_err(|e| e.to_string()))
        }
        Ok(Err(message)) => Ok(Err(message)),
        Err(e) => Err(e),
    };
    match encoded {
        Ok(Ok(body)) => {
            ([(header::CONTENT_TYPE, "application/octet-stream")], body).into_response()
        }
        Ok(Err(message)) => error(
            StatusCode::UNPROCESSABLE_ENTITY,
            format!("headset {device_id}'s frame cannot be shown: {message}"),
        ),
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
}

#[derive(Deserialize)]
struct AuditQuery {
    #[serde(default)]
    session_id: String,
}

async fn audit(
    State(console): State<Console>,
    headers: HeaderMap,
    uri: Uri,
    query: Query<AuditQuery>,
) -> Response {
    if let Err(response) = console.authorise(&headers, &uri, false) {
        return response;
    }
    match console.inner.hub.audit(&query.session_id) {
        Ok(entries) => axum::Json(
            entries
                .iter()
                .map(|e| {
                    json!({
                        "seq": e.seq,
                        "unix_ms": e.unix_ms,
                        "actor": e.actor.to_string(),
                        "action": e.action,
                        "before_sha256": e.before_sha256,
                        "after_sha256": e.after_sha256,
                    })
                })
                .collect::<Vec<_>>(),
        )
        .into_response(),
        Err(e) => session_refused(e),
    }
}

/// The overview, pushed on every change (at most every `min_push_interval`) and at least every
/// `max_push_interval`; a page that hears nothing for longer knows the connection is gone.
async fn events(State(console): State<Console>, headers: HeaderMap, uri: Uri) -> Response {
    if let Err(response) = console.authorise(&headers, &uri, false) {
        return response;
    }
    push(console, "overview", Console::overview)
}

/// What the live 3D view draws, pushed as the overview is (only to a page whose view is open:
/// it opens this stream while it shows the view).
async fn scene_events(State(console): State<Console>, headers: HeaderMap, uri: Uri) -> Response {
    if let Err(response) = console.authorise(&headers, &uri, false) {
        return response;
    }
    push(console, "scene", Console::scene)
}

/// Server-sent events named `name`, each `make`'s value as JSON, on every change (at most every
/// `min_push_interval`) and at least every `max_push_interval`.
fn push<T: serde::Serialize + 'static>(
    console: Console,
    name: &'static str,
    make: fn(&Console) -> T,
) -> Response {
    let (send, receive) = tokio::sync::mpsc::channel::<Result<Event, Infallible>>(4);
    let mut changed = console.inner.changed.subscribe();
    let shutdown = console.shutdown();
    let config = console.inner.config;
    tokio::spawn(async move {
        loop {
            changed.mark_unchanged();
            let data = match serde_json::to_string(&make(&console)) {
                Ok(data) => data,
                Err(e) => {
                    warn!("console: {name} not serialised: {e}");
                    return;
                }
            };
            let event = Event::default()
                .event(name)
                .retry(Duration::from_millis(500))
                .data(data);
            if send.send(Ok(event)).await.is_err() {
                return;
            }
            tokio::select! {
                () = tokio::time::sleep(config.min_push_interval) => {}
                () = shutdown.cancelled() => return,
            }
            tokio::select! {
                c = changed.changed() => if c.is_err() { return },
                () = tokio::time::sleep(config.max_push_interval) => {}
                () = shutdown.cancelled() => return,
            }
        }
    });
    Sse::new(tokio_stream::wrappers::ReceiverStream::new(receive))
        .keep_alive(KeepAlive::default())
        .into_response()
}

/// The application's models for the 3D view, in image space (see [`scene::model_meshes`]):
/// made once, off the async threads, and sent as they are to every page that asks.
async fn scene_models(State(console): State<Console>, headers: HeaderMap, uri: Uri) -> Response {
    if let Err(response) = console.authorise(&headers, &uri, false) {
        return response;
    }
    let maker = console.clone();
    let made = console
        .inner
        .models
        .get_or_try_init(|| async move {
            tokio::task::spawn_blocking(move || {
                let application = maker.inner.hub.application();
                let models = scene::model_meshes(application, scene::MAX_MODEL_TRIANGLES);
                #[derive(serde::Serialize)]
                struct Models {
                    models: Vec<scene::ModelMesh>,
                }
                serde_json::to_vec(&Models { models })
                    .map(Bytes::from)
                    .map_err(|e| e.to_string())
            })
            .await
            .map_err(|e| e.to_string())?
        })
        .await;
    match made {
        Ok(body) => ([(header::CONTENT_TYPE, "application/json")], body.clone()).into_response(),
        Err(message) => error(
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("the models: {message}"),
        ),
    }
}

/// The body of an action: every field optional, each action reads what it needs.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct ActionRequest {
    #[serde(default)]
    session_id: String,
    tool_id: Option<String>,
    method: Option<String>,
    hole: Option<String>,
    duration_s: Option<f64>,
    device_id: Option<String>,
    #[serde(default)]
    review: bool,
    step_id: Option<String>,
    landmark_id: Option<String>,
    registration_id: Option<String>,
    case_id: Option<String>,
    axis: Option<String>,
    distance_mm: Option<f64>,
    angle_deg: Option<f64>,
    camera_id: Option<u32>,
    body_id: Option<String>,
    kind: Option<String>,
}

fn required<'a>(value: &'a Option<String>, field: &'static str) -> Result<&'a str, SessionError> {
    value
        .as_deref()
        .filter(|v| !v.is_empty())
        .ok_or_else(|| SessionError::field(field, "missing"))
}

fn method(name: &str) -> Result<Method, SessionError> {
    match name {
        "pivot" => Ok(Method::Pivot),
        "spin" => Ok(Method::Spin),
        "calibrator" => Ok(Method::Calibrator),
        "marker-to-marker" => Ok(Method::MarkerToMarker),
        other => Err(SessionError::field(
            "method",
            format!("{other:?}: not pivot, spin, calibrator or marker-to-marker"),
        )),
    }
}

fn axis(name: &str) -> Result<Axis, SessionError> {
    match name {
        "x" => Ok(Axis::X),
        "y" => Ok(Axis::Y),
        "z" => Ok(Axis::Z),
        other => Err(SessionError::field(
            "axis",
            format!("{other:?}: not x, y or z"),
        )),
    }
}

fn device_step_kind(name: &str) -> Result<DeviceStepKind, SessionError> {
    match name {
        "camera_calibration" => Ok(DeviceStepKind::CameraCalibration),
        "time_offset" => Ok(DeviceStepKind::TimeOffset),
        "print_scale" => Ok(DeviceStepKind::PrintScale),
        other => Err(SessionError::field(
            "kind",
            format!("{other:?}: not camera_calibration, time_offset or print_scale"),
        )),
    }
}

fn to_json<T: serde::Serialize>(value: &T) -> Value {
    serde_json::to_value(value).unwrap_or(Value::Null)
}

async fn action(
    State(console): State<Console>,
    Path(name): Path<String>,
    headers: HeaderMap,
    uri: Uri,
    body: Bytes,
) -> Response {
    let login = match console.authorise(&headers, &uri, true) {
        Ok(login) => login,
        Err(response) => return response,
    };
    let request: ActionRequest = if body.is_empty() {
        ActionRequest::default()
    } else {
        match parse(&body) {
            Ok(r) => r,
            Err(response) => return response,
        }
    };
    let hub = console.inner.hub.acting(Actor::Console(login.operator));
    let outcome = match name.as_str() {
        "start_recording" | "stop_recording" => {
            recording_action(
                console.inner.recorder.clone(),
                hub,
                name == "start_recording",
            )
            .await
        }
        _ => run_action(&hub, &name, request).await,
    };
    match outcome {
        Ok(value) => {
            console.inner.changed.send_modify(|n| *n += 1);
            axum::Json(value).into_response()
        }
        Err(ActionError::Unknown) => {
            error(StatusCode::NOT_FOUND, format!("no console action {name:?}"))
        }
        Err(ActionError::Session(e)) => session_refused(e),
        Err(ActionError::Recorder(e)) => recorder_refused(&e),
        Err(ActionError::Internal(message)) => error(StatusCode::INTERNAL_SERVER_ERROR, message),
        Err(ActionError::NoRecorder) => error(
            StatusCode::SERVICE_UNAVAILABLE,
            "this server has no recorder",
        ),
    }
}

enum ActionError {
    Unknown,
    Session(SessionError),
    Recorder(RecorderError),
    NoRecorder,
    Internal(String),
}

/// The one place a recorder refusal becomes an HTTP status (as `control.rs` maps it to gRPC).
fn recorder_refused(e: &RecorderError) -> Response {
    let status = match e {
        RecorderError::AlreadyRecording { .. } | RecorderError::NotRecording => {
            StatusCode::CONFLICT
        }
        RecorderError::Io { .. } | RecorderError::Recording { .. } => {
            StatusCode::SERVICE_UNAVAILABLE
        }
        RecorderError::WriterPanicked => StatusCode::INTERNAL_SERVER_ERROR,
    };
    error(status, e.to_string())
}

/// Starts or stops the recorder as `surgnav record start|stop` does, audited as `hub`'s
/// actor; off the async threads (creating a file and finishing one touch the disk).
async fn recording_action(
    recorder: Option<Recorder>,
    hub: SessionHub,
    start: bool,
) -> Result<Value, ActionError> {
    let recorder = recorder.ok_or(ActionError::NoRecorder)?;
    let status = tokio::task::spawn_blocking(move || {
        if start {
            recorder.start_audited(&hub)?;
            Ok(recorder.status())
        } else {
            recorder.stop_audited(&hub)
        }
    })
    .await
    .map_err(|e| ActionError::Internal(format!("the recording command did not finish: {e}")))?
    .map_err(ActionError::Recorder)?;
    Ok(to_json(&view::recording_view(&status)))
}

impl From<SessionError> for ActionError {
    fn from(e: SessionError) -> Self {
        Self::Session(e)
    }
}

/// One action through the hub: the same calls the gRPC service makes.
async fn run_action(hub: &SessionHub, name: &str, r: ActionRequest) -> Result<Value, ActionError> {
    let session = r.session_id.as_str();
    let capture = |r: &ActionRequest| -> Result<CaptureLandmark, SessionError> {
        Ok(CaptureLandmark {
            session_id: r.session_id.clone(),
            landmark_id: required(&r.landmark_id, "landmark_id")?.to_owned(),
            tool_id: r.tool_id.clone(),
            duration_s: r.duration_s,
            device_id: r.device_id.clone(),
        })
    };
    let step_id = |r: &ActionRequest| required(&r.step_id, "step_id").map(str::to_owned);
    Ok(match name {
        "start_calibration" => {
            let request = StartCalibration {
                session_id: r.session_id.clone(),
                tool_id: required(&r.tool_id, "tool_id")?.to_owned(),
                method: method(required(&r.method, "method")?)?,
                hole: r.hole.clone().filter(|h| !h.is_empty()),
                duration_s: r.duration_s,
                device_id: r.device_id.clone().filter(|d| !d.is_empty()),
                review: r.review,
            };
            to_json(&view::step_view(&hub.start_calibration(&request)?))
        }
        "accept_step" => to_json(&view::step_view(&hub.accept_step(session, &step_id(&r)?)?)),
        "reject_step" => to_json(&view::step_view(&hub.reject_step(session, &step_id(&r)?)?)),
        "cancel_step" => to_json(&view::step_view(&hub.cancel_step(session, &step_id(&r)?)?)),
        "capture_landmark" => to_json(&hub.capture_landmark(&capture(&r)?).await?),
        "undo_landmark" => {
            let landmark = r.landmark_id.as_deref().filter(|l| !l.is_empty());
            json!({ "undone": hub.undo_landmark(session, landmark)? })
        }
        "compute_registration" => to_json(&hub.compute_registration(session)?),
        "accept_registration" => to_json(
            &hub.accept_registration(session, required(&r.registration_id, "registration_id")?)?,
        ),
        "reject_registration" => {
            hub.reject_registration(session, required(&r.registration_id, "registration_id")?)?;
            json!({})
        }
        "nudge" => {
            let axis = axis(required(&r.axis, "axis")?)?;
            let nudge = match (r.distance_mm, r.angle_deg) {
                (Some(distance_mm), None) => Nudge::Translate { axis, distance_mm },
                (None, Some(angle_deg)) => Nudge::Rotate { axis, angle_deg },
                _ => {
                    return Err(SessionError::field(
                        "distance_mm",
                        "give distance_mm (translate) or angle_deg (rotate), one of them",
                    )
                    .into());
                }
            };
            to_json(&hub.nudge(session, nudge)?)
        }
        "verify_landmark" => to_json(&hub.verify_landmark(&capture(&r)?).await?),
        "save_session" => {
            json!({ "saved": hub.save(session)?.file.map(|f| f.display().to_string()) })
        }
        "load_session" => {
            hub.load(session)?;
            json!({})
        }
        "start_case" => {
            hub.start_case(session, required(&r.case_id, "case_id")?)?;
            json!({})
        }
        "resume_session" => {
            hub.resume(session, required(&r.case_id, "case_id")?)?;
            json!({})
        }
        "start_camera_calibration" => {
            let request = StartCameraCalibration {
                device_id: Some(required(&r.device_id, "device_id")?.to_owned()),
                camera_id: r.camera_id,
                duration_s: r.duration_s,
            };
            json!({ "phase": hub.start_camera_calibration(&request)?.phase().name() })
        }
        "start_time_offset" => {
            let request = StartTimeOffset {
                device_id: Some(required(&r.device_id, "device_id")?.to_owned()),
                body_id: r.body_id.clone().filter(|b| !b.is_empty()),
                duration_s: r.duration_s,
            };
            json!({ "phase": hub.start_time_offset(&request)?.phase().name() })
        }
        "start_print_scale" => {
            let request = StartPrintScale {
                session_id: r.session_id.clone(),
                device_id: required(&r.device_id, "device_id")?.to_owned(),
                source: PrintScaleSource::BodyGeometry {
                    body_id: r.body_id.clone().filter(|b| !b.is_empty()),
                    frames: None,
                },
            };
            json!({ "phase": hub.start_print_scale(&request)?.phase().name() })
        }
        "finish_device_step" | "cancel_device_step" | "accept_device_step"
        | "reject_device_step" => {
            let device_id = required(&r.device_id, "device_id")?;
            let kind = device_step_kind(required(&r.kind, "kind")?)?;
            let status = match name {
                "finish_device_step" => hub.finish_device_step(device_id, kind)?,
                "cancel_device_step" => hub.cancel_device_step(device_id, kind)?,
                "accept_device_step" => hub.accept_device_step(device_id, kind)?,
                _ => hub.reject_device_step(device_id, kind)?,
            };
            json!({ "phase": status.phase().name() })
        }
        _ => return Err(ActionError::Unknown),
    })
}

/// Accepted connections, as axum takes them.
struct Connections(
    tokio::sync::mpsc::Receiver<std::io::Result<OperatorConnection>>,
    SocketAddr,
);

impl axum::serve::Listener for Connections {
    type Io = OperatorConnection;
    type Addr = SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        loop {
            match self.0.recv().await {
                Some(Ok(connection)) => {
                    let peer = connection.connect_info().remote_addr().unwrap_or(self.1);
                    return (connection, peer);
                }
                Some(Err(e)) => warn!("console: a connection failed: {e}"),
                // The accept loop ends only with the receiver: never while serving.
                None => std::future::pending::<()>().await,
            }
        }
    }

    fn local_addr(&self) -> std::io::Result<Self::Addr> {
        Ok(self.1)
    }
}

/// Serves the console on `listener` over TLS 1.3 with the server's certificate (`tls`, ALPN
/// set here to HTTP/2 and HTTP/1.1) until `shutdown` resolves; open pages are told nothing
/// more and their connections close. The listener's limits are the operator listener's
/// ([`crate::control_listener`]).
pub async fn serve(
    listener: TcpListener,
    console: Console,
    tls: &rustls::ServerConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let address = listener.local_addr()?;
    let mut tls = tls.clone();
    tls.alpn_protocols = vec![b"h2".to_vec(), b"http/1.1".to_vec()];
    let connections =
        control_listener::accept(listener, Arc::new(tls), console.inner.config.listener);
    // A console served again (after a stop) pushes again.
    let stop = CancellationToken::new();
    *console
        .inner
        .shutdown
        .lock()
        .unwrap_or_else(PoisonError::into_inner) = stop.clone();
    console.follow();
    let app = router(console);
    axum::serve(Connections(connections, address), app)
        .with_graceful_shutdown(async move {
            shutdown.await;
            stop.cancel();
        })
        .await
}
