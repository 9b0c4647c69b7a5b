//! `kreisel console`: one local web page over the data folder of a capture rig and its
//! training — device status, captures (start, pause, resume, the latest frames), background
//! subtraction (a frame with its mask, the threshold and shape options, saved to the capture),
//! the alignment of an object model's sequences (three fixed views, the residual, accept or
//! enter a transform), training curves and the latest perception overlays.
//!
//! # What it may touch
//!
//! Only the data folder it was started on ([`confine::DataRoot`]): every path the page sends
//! is relative to it, and `..`, absolute paths and links out are refused with a 4xx naming the
//! field. It binds 127.0.0.1 unless told otherwise.
//!
//! # No state of its own
//!
//! Everything the page does is a file the CLI reads or writes too, so anything done here can be
//! done (and checked) without it:
//!
//! | the page | the file | the CLI |
//! | --- | --- | --- |
//! | start / resume a capture into `captures/NAME` | the capture folder (`hal/src/capture.rs`) | `kreisel rig capture --sim --object OBJ --out DATA/captures/NAME` (run again to resume) |
//! | pause a capture | the stops on disk; resuming runs it again | interrupting `kreisel rig capture` |
//! | save the mask threshold and shape | `CAPTURE/mask_settings.json` ([`kreisel_trainer::mask::MaskSettings`]) | `kreisel train model CAPTURE …` takes it up; `--threshold`, `--shape` win |
//! | build an object model into `objects/NAME` | the object model folder (`trainer/src/object_model.rs`) | `kreisel train model CAPTURE --out DATA/objects/NAME` |
//! | accept or enter a sequence transform | `CAPTURE/alignment_overrides.json` ([`kreisel_trainer::align::Overrides`]) | `kreisel train model` takes it up; `--alignment` wins |
//! | training curves | `NETS/checkpoint/state.json` while training, `seg_report.json`, `pose_report.json` | `kreisel train seg`, `train pose`, `onboard` write them |
//! | perception overlays | `overlay.png` + `detections.json`, `eval_examples.png` + `eval.json` | `kreisel-perceive`, `kreisel eval` |
//!
//! # The JSON API
//!
//! Errors are `{"error": "…"}` with a 4xx status; bodies are JSON of at most [`MAX_BODY`] bytes.
//!
//! | request | answer |
//! | --- | --- |
//! | `GET /` | the page (`page.html`, in the binary) |
//! | `GET /api/status` | the data folder, the rig (each device: URI, simulated or not, opened or why not), the job |
//! | `GET /api/folders` | captures, object models, nets, perception outputs and evaluations under the data folder |
//! | `GET /api/job` | the running or last job ([`jobs::JobView`]) |
//! | `POST /api/capture` `{name, object, sequences, stops, seed, calibration_stops}` | starts a capture into `captures/NAME` (409 while a job runs, or when the folder exists) |
//! | `POST /api/capture/pause` | the capture stops before its next stop |
//! | `POST /api/capture/resume` `{capture}` | runs an unfinished capture again from its `session.json` |
//! | `POST /api/operator/continue` | a real rig's operator has done what the page asked |
//! | `GET /api/mask/info?capture=` | the automatic threshold, the saved settings, the stops |
//! | `GET /api/mask?capture=&sequence=&stop=&threshold=&shape=` | PNG: the frame with its mask; header `x-kreisel-mask-pixels` |
//! | `PUT /api/mask/settings` `{capture, threshold, shape}` | writes `CAPTURE/mask_settings.json` |
//! | `POST /api/model` `{capture, out?}` | builds the capture's object model (default `objects/OBJECT`) |
//! | `GET /api/alignment?model=` | the model's sequences with status, residual, overlap and transform |
//! | `POST /api/alignment/preview` `{model, sequence, seq0_from_seq?}` | PNG of the three views; headers `x-kreisel-residual-mm`, `x-kreisel-overlap` |
//! | `POST /api/alignment/save` `{model, sequence, seq0_from_seq?}` | adds the transform (default: the automatic one, accepted) to `CAPTURE/alignment_overrides.json` |
//! | `GET /api/training?nets=` | the segmentation and pose curves of a nets folder |
//! | `GET /files/PATH` | a PNG, JPEG, JSON or Markdown file of the data folder |

pub mod confine;
pub mod jobs;
pub mod scan;
pub mod views;

use crate::workstation::RigChoice;
use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, Path as UrlPath, Query, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post, put};
use axum::{Json, Router};
use confine::DataRoot;
use jobs::{CaptureJob, Jobs};
use kreisel_capture::calibration::rotation::RotationConfig;
use kreisel_capture::session::{CalibrationSource, CaptureConfig};
use kreisel_hal::board::BoardLayout;
use kreisel_hal::capture::{CaptureFolder, SessionRecord};
use kreisel_hal::geometry::PoseRecord;
use kreisel_sim::rig::SimRigConfig;
use kreisel_trainer::align::Overrides;
use kreisel_trainer::mask::{MaskSettings, MaskShape};
use kreisel_trainer::object_model::{OPERATOR_ALIGNMENT, OPERATOR_MASK_SETTINGS};
use serde::{Deserialize, Serialize};
use serde_json::json;
use std::collections::HashMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// Largest request body, bytes.
pub const MAX_BODY: usize = 64 * 1024;

/// The page, served from the binary.
const PAGE: &str = include_str!("page.html");

/// How the console was started.
#[derive(Debug, Clone)]
pub struct ConsoleOptions {
    /// The data folder: the only one reachable.
    pub data: PathBuf,
    /// Where to listen (127.0.0.1 by default; port 0 picks a free one).
    pub addr: SocketAddr,
    /// The rig captures run on.
    pub rig: RigChoice,
}

/// An error the page gets: a 4xx status and a message naming the field or file at fault.
#[derive(Debug)]
pub struct ApiError {
    pub status: StatusCode,
    pub message: String,
}

impl ApiError {
    fn new(status: StatusCode, message: impl Into<String>) -> Self {
        ApiError {
            status,
            message: message.into(),
        }
    }
    pub fn bad_request(m: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, m)
    }
    pub fn forbidden(m: impl Into<String>) -> Self {
        Self::new(StatusCode::FORBIDDEN, m)
    }
    pub fn not_found(m: impl Into<String>) -> Self {
        Self::new(StatusCode::NOT_FOUND, m)
    }
    pub fn conflict(m: impl Into<String>) -> Self {
        Self::new(StatusCode::CONFLICT, m)
    }
    pub fn unprocessable(m: impl Into<String>) -> Self {
        Self::new(StatusCode::UNPROCESSABLE_ENTITY, m)
    }
    /// A library error on data the page pointed at (a broken capture, a bad file): 422 with
    /// the whole chain.
    pub fn from_chain(e: &(dyn std::error::Error + 'static)) -> Self {
        Self::unprocessable(kreisel_hal::error::chain(e))
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        (self.status, Json(json!({ "error": self.message }))).into_response()
    }
}

type ApiResult<T> = Result<T, ApiError>;

/// What the handlers share.
pub struct App {
    root: DataRoot,
    rig: RigChoice,
    devices: Vec<DeviceStatus>,
    jobs: Jobs,
    masks: views::MaskViews,
    align: views::AlignViews,
}

/// One device of the rig as `GET /api/status` reports it.
#[derive(Debug, Clone, Serialize)]
pub struct DeviceStatus {
    /// `rgbd`, `still`, `turntable`.
    pub role: &'static str,
    pub uri: String,
    pub simulated: bool,
    /// Whether it opened when the console started.
    pub ok: bool,
    /// Model, serial and firmware when it opened; why not otherwise.
    pub detail: String,
}

/// Opens each device once to say what the rig is (and closes it again).
fn probe_devices(rig: &RigChoice) -> Vec<DeviceStatus> {
    let describe = |i: &kreisel_hal::device::DeviceInfo| {
        let mut s = i.model.clone();
        if let Some(serial) = &i.serial {
            s.push_str(&format!(", {serial}"));
        }
        if let Some(f) = &i.firmware {
            s.push_str(&format!(", firmware {f}"));
        }
        s
    };
    match rig {
        RigChoice::Sim(_) => match rig.open() {
            Ok(open) => vec![
                ("rgbd", open.rig.rgbd.info()),
                ("still", open.rig.still.info()),
                ("turntable", open.rig.turntable.info()),
            ]
            .into_iter()
            .map(|(role, info)| DeviceStatus {
                role,
                uri: info.uri.clone(),
                simulated: true,
                ok: true,
                detail: format!("simulated {}", describe(&info)),
            })
            .collect(),
            Err(e) => ["rgbd", "still", "turntable"]
                .into_iter()
                .map(|role| DeviceStatus {
                    role,
                    uri: format!("sim:{role}"),
                    simulated: true,
                    ok: false,
                    detail: kreisel_hal::error::chain(&e),
                })
                .collect(),
        },
        RigChoice::Real {
            rgbd,
            still,
            turntable,
        } => {
            let status =
                |role, uri: &str, r: kreisel_hal::Result<kreisel_hal::device::DeviceInfo>| match r {
                    Ok(info) => DeviceStatus {
                        role,
                        uri: uri.into(),
                        simulated: false,
                        ok: true,
                        detail: describe(&info),
                    },
                    Err(e) => DeviceStatus {
                        role,
                        uri: uri.into(),
                        simulated: false,
                        ok: false,
                        detail: kreisel_hal::error::chain(&e),
                    },
                };
            use kreisel_hal::uri;
            vec![
                status("rgbd", rgbd, uri::open_rgbd_camera(rgbd).map(|d| d.info())),
                status(
                    "still",
                    still,
                    uri::open_still_camera(still).map(|d| d.info()),
                ),
                status(
                    "turntable",
                    turntable,
                    uri::open_turntable(turntable).map(|d| d.info()),
                ),
            ]
        }
    }
}

/// The router over `app` (what [`serve`] listens with; tests call it too).
pub fn router(app: Arc<App>) -> Router {
    Router::new()
        .route("/", get(page))
        .route("/api/status", get(status))
        .route("/api/folders", get(folders))
        .route("/api/job", get(job))
        .route("/api/capture", post(start_capture))
        .route("/api/capture/pause", post(pause_capture))
        .route("/api/capture/resume", post(resume_capture))
        .route("/api/operator/continue", post(operator_continue))
        .route("/api/mask/info", get(mask_info))
        .route("/api/mask", get(mask_image))
        .route("/api/mask/settings", put(save_mask_settings))
        .route("/api/model", post(build_model))
        .route("/api/alignment", get(alignment))
        .route("/api/alignment/preview", post(alignment_preview))
        .route("/api/alignment/save", post(alignment_save))
        .route("/api/training", get(training))
        .route("/files/{*path}", get(file))
        .fallback(|| async { ApiError::not_found("no such page or API route") })
        .method_not_allowed_fallback(|| async {
            ApiError::new(
                StatusCode::METHOD_NOT_ALLOWED,
                "this route does not take that method",
            )
        })
        .layer(DefaultBodyLimit::max(MAX_BODY))
        .with_state(app)
}

/// Serves the console until the process is stopped; prints the URL once listening.
pub fn serve(options: ConsoleOptions) -> anyhow::Result<()> {
    let root = DataRoot::open(&options.data)?;
    let devices = probe_devices(&options.rig);
    let app = Arc::new(App {
        root,
        rig: options.rig,
        devices,
        jobs: Jobs::default(),
        masks: views::MaskViews::default(),
        align: views::AlignViews::default(),
    });
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    runtime.block_on(async move {
        let listener = tokio::net::TcpListener::bind(options.addr)
            .await
            .map_err(|e| anyhow::anyhow!("listening on {}: {e}", options.addr))?;
        let addr = listener.local_addr()?;
        if !addr.ip().is_loopback() {
            eprintln!(
                "warning: listening on {addr}, not a loopback address: anyone who reaches it can drive the rig and read the data folder"
            );
        }
        println!(
            "kreisel console: http://{addr}/ (data folder {})",
            app.root.path().display()
        );
        use std::io::Write;
        let _ = std::io::stdout().flush();
        axum::serve(listener, router(app))
            .with_graceful_shutdown(async {
                let _ = tokio::signal::ctrl_c().await;
            })
            .await?;
        Ok(())
    })
}

/// Runs blocking work (images, files, clouds) off the async threads.
async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> ApiResult<T> + Send + 'static,
) -> ApiResult<T> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| ApiError::unprocessable(format!("the request's work failed: {e}")))?
}

fn parse_body<T: serde::de::DeserializeOwned>(body: &Bytes) -> ApiResult<T> {
    let mut de = serde_json::Deserializer::from_slice(body);
    serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let path = e.path().to_string();
        let field = if path == "." {
            String::new()
        } else {
            format!(" at `{path}`")
        };
        ApiError::bad_request(format!(
            "the request body is not what this route takes{field}: {}",
            e.into_inner()
        ))
    })
}

fn param<'a>(q: &'a HashMap<String, String>, name: &str) -> ApiResult<&'a str> {
    q.get(name)
        .map(String::as_str)
        .ok_or_else(|| ApiError::bad_request(format!("missing query parameter `{name}`")))
}

fn number<T: std::str::FromStr>(q: &HashMap<String, String>, name: &str) -> ApiResult<T> {
    let v = param(q, name)?;
    v.parse()
        .map_err(|_| ApiError::bad_request(format!("`{name}` = {v:?} is not a number")))
}

fn png_response(bytes: Vec<u8>, headers: &[(&'static str, String)]) -> Response {
    let mut r = (StatusCode::OK, bytes).into_response();
    let h = r.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static("image/png"));
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    for (k, v) in headers {
        if let Ok(v) = HeaderValue::from_str(v) {
            h.insert(*k, v);
        }
    }
    r
}

async fn page() -> Response {
    ([(header::CONTENT_TYPE, "text/html; charset=utf-8")], PAGE).into_response()
}

async fn status(State(app): State<Arc<App>>) -> Json<serde_json::Value> {
    Json(json!({
        "data": app.root.path(),
        "simulated": matches!(app.rig, RigChoice::Sim(_)),
        "devices": app.devices,
        "procedural_objects": kreisel_sim::objects::procedural_names(),
        "job": app.jobs.current(),
    }))
}

async fn folders(State(app): State<Arc<App>>) -> ApiResult<Json<scan::Folders>> {
    blocking(move || Ok(Json(scan::scan(&app.root)))).await
}

async fn job(State(app): State<Arc<App>>) -> Json<serde_json::Value> {
    Json(json!({ "job": app.jobs.current() }))
}

/// `POST /api/capture`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CaptureRequest {
    /// The capture folder's name under `captures/` (and the object's class name).
    name: String,
    /// On the simulated rig: a procedural object's name, or an object file / OBJ mesh inside
    /// the data folder. On a real rig: ignored (`name` is the class).
    #[serde(default)]
    object: Option<String>,
    #[serde(default = "default_sequences")]
    sequences: u32,
    #[serde(default = "default_stops")]
    stops: u32,
    #[serde(default)]
    seed: u64,
    /// Stops of the calibration turn a simulated capture starts with when the data folder
    /// has no `calibration/calibration.json`.
    #[serde(default = "default_calibration_stops")]
    calibration_stops: u32,
}

fn default_sequences() -> u32 {
    2
}
fn default_stops() -> u32 {
    12
}
fn default_calibration_stops() -> u32 {
    24
}

/// A name that is one folder: letters, digits, `_`, `-`, `.`, not starting with a dot.
fn check_name(field: &str, name: &str) -> ApiResult<()> {
    let ok = !name.is_empty()
        && name.len() <= 64
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'));
    if ok {
        Ok(())
    } else {
        Err(ApiError::bad_request(format!(
            "`{field}` = {name:?}: 1 to 64 letters, digits, `_`, `-` or `.`, not starting with `.`"
        )))
    }
}

/// Where a capture's poses come from: the data folder's calibration, else (simulated rig) a
/// calibration turn first.
fn calibration_for(app: &App, stops: u32) -> ApiResult<CalibrationSource> {
    let file = app.root.path().join("calibration").join("calibration.json");
    if file.is_file() {
        return Ok(CalibrationSource::File(file));
    }
    match app.rig {
        RigChoice::Sim(_) => {
            if !(4..=360).contains(&stops) {
                return Err(ApiError::bad_request(format!(
                    "`calibration_stops` = {stops}: not in 4..=360"
                )));
            }
            Ok(CalibrationSource::Turn {
                board: BoardLayout::default(),
                rotation: RotationConfig {
                    stops,
                    ..RotationConfig::default()
                },
            })
        }
        RigChoice::Real { .. } => Err(ApiError::conflict(
            "the data folder has no calibration/calibration.json: run `kreisel rig calibrate --out DATA/calibration` after the cameras were last moved",
        )),
    }
}

/// The rig a capture of `object` (simulated: what to load) runs on.
fn rig_for(app: &App, object: &str, seed: u64) -> RigChoice {
    match &app.rig {
        RigChoice::Sim(base) => RigChoice::Sim(Box::new(SimRigConfig {
            object: object.to_string(),
            seed,
            ..base.as_ref().clone()
        })),
        real => real.clone(),
    }
}

/// What a simulated capture loads: a procedural name, or a file inside the data folder.
fn sim_object(app: &App, object: &str) -> ApiResult<String> {
    if kreisel_sim::objects::procedural_names().contains(&object) {
        return Ok(object.to_string());
    }
    let path = app.root.existing("object", object)?;
    Ok(path.display().to_string())
}

async fn start_capture(State(app): State<Arc<App>>, body: Bytes) -> ApiResult<Response> {
    let r: CaptureRequest = parse_body(&body)?;
    check_name("name", &r.name)?;
    let target = format!("captures/{}", r.name);
    let out = app.root.resolve("name", &target)?;
    if out.exists() {
        return Err(ApiError::conflict(format!(
            "{target} exists already: resume it (POST /api/capture/resume) or choose another name"
        )));
    }
    let simulated = matches!(app.rig, RigChoice::Sim(_));
    let mut config = CaptureConfig {
        object: r.name.clone(),
        sequences: r.sequences,
        stops: r.stops,
        seed: simulated.then_some(r.seed),
        ..CaptureConfig::default()
    };
    check_sizes(&config)?;
    let loaded = if simulated {
        sim_object(&app, r.object.as_deref().unwrap_or(&r.name))?
    } else {
        r.name.clone()
    };
    config.calibration = calibration_for(&app, r.calibration_stops)?;
    start_capture_job(&app, &loaded, r.seed, config, out, target)
}

/// Starts a capture job: 202 with the job.
fn start_capture_job(
    app: &App,
    loaded: &str,
    seed: u64,
    config: CaptureConfig,
    out: PathBuf,
    target: String,
) -> ApiResult<Response> {
    let view = app.jobs.capture(CaptureJob {
        rig: rig_for(app, loaded, seed),
        config,
        out,
        target,
        data: app.root.clone(),
    })?;
    Ok(accepted(view))
}

/// 202 with the job just started.
fn accepted(view: jobs::JobView) -> Response {
    (StatusCode::ACCEPTED, Json(json!({ "job": view }))).into_response()
}

fn check_sizes(config: &CaptureConfig) -> ApiResult<()> {
    if !(1..=99).contains(&config.sequences) {
        return Err(ApiError::bad_request(format!(
            "`sequences` = {}: not in 1..=99",
            config.sequences
        )));
    }
    if !(1..=999).contains(&config.stops) {
        return Err(ApiError::bad_request(format!(
            "`stops` = {}: not in 1..=999",
            config.stops
        )));
    }
    Ok(())
}

async fn pause_capture(State(app): State<Arc<App>>) -> ApiResult<Json<serde_json::Value>> {
    Ok(Json(json!({ "job": app.jobs.pause()? })))
}

async fn operator_continue(State(app): State<Arc<App>>) -> ApiResult<Json<serde_json::Value>> {
    Ok(Json(json!({ "job": app.jobs.answer()? })))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CaptureRef {
    capture: String,
}

async fn resume_capture(State(app): State<Arc<App>>, body: Bytes) -> ApiResult<Response> {
    let r: CaptureRef = parse_body(&body)?;
    let out = app.root.existing("capture", &r.capture)?;
    let session_path = out.join("session.json");
    let session: SessionRecord =
        kreisel_hal::fsutil::read_json(&session_path).map_err(|e| ApiError::from_chain(&e))?;
    if out.join("capture.json").is_file() {
        return Err(ApiError::conflict(format!(
            "{}: the capture is complete (capture.json); nothing to resume",
            r.capture
        )));
    }
    let simulated = matches!(app.rig, RigChoice::Sim(_));
    if session.simulated != simulated {
        return Err(ApiError::conflict(format!(
            "{}: captured on a {} rig, and this console drives a {} one",
            r.capture,
            if session.simulated {
                "simulated"
            } else {
                "real"
            },
            if simulated { "simulated" } else { "real" }
        )));
    }
    let loaded = session
        .object_source
        .clone()
        .unwrap_or_else(|| session.object.clone());
    let seed = session.seed.unwrap_or(0);
    let calibration = if out.join("calibration").join("calibration.json").is_file() {
        CalibrationSource::None
    } else {
        calibration_for(&app, default_calibration_stops())?
    };
    let config = CaptureConfig {
        object: session.object.clone(),
        object_source: session.object_source.clone(),
        sequences: session.sequences,
        stops: session.stops,
        max_dt: Duration::from_secs_f64(session.max_dt_ms / 1e3),
        seed: session.seed,
        calibration,
        ..CaptureConfig::default()
    };
    let target = app.root.relative(&out).unwrap_or_else(|| r.capture.clone());
    app.masks.forget(&out);
    start_capture_job(&app, &loaded, seed, config, out, target)
}

/// A folder named by the page in the request field `field`: inside the data folder, holding
/// `marker` (what makes it a `kind`).
fn folder_with(app: &App, field: &str, rel: &str, marker: &str, kind: &str) -> ApiResult<PathBuf> {
    let dir = app.root.existing(field, rel)?;
    if !dir.join(marker).is_file() {
        return Err(ApiError::not_found(format!(
            "`{field}` = {rel:?}: not {kind} (no {marker})"
        )));
    }
    Ok(dir)
}

/// A capture folder named by the page.
fn capture_dir(app: &App, rel: &str) -> ApiResult<PathBuf> {
    folder_with(app, "capture", rel, "session.json", "a capture folder")
}

fn parse_shape(s: &str) -> ApiResult<MaskShape> {
    match s {
        "holes" => Ok(MaskShape::Holes),
        "convex" => Ok(MaskShape::Convex),
        "fill" => Ok(MaskShape::Fill),
        _ => Err(ApiError::bad_request(format!(
            "`shape` = {s:?}: one of holes, convex, fill"
        ))),
    }
}

async fn mask_info(
    State(app): State<Arc<App>>,
    Query(q): Query<HashMap<String, String>>,
) -> ApiResult<Json<views::MaskInfo>> {
    let dir = capture_dir(&app, param(&q, "capture")?)?;
    blocking(move || {
        let frames = views::frames_of(&dir)?;
        if frames.is_empty() {
            return Err(ApiError::conflict("the capture has no stops on disk yet"));
        }
        let m = app.masks.capture(&dir)?;
        let saved_path = dir.join(OPERATOR_MASK_SETTINGS);
        let saved = if saved_path.is_file() {
            Some(MaskSettings::load(&saved_path).map_err(|e| ApiError::from_chain(&e))?)
        } else {
            None
        };
        Ok(Json(views::MaskInfo {
            automatic: m.automatic.clone(),
            saved,
            frames,
        }))
    })
    .await
}

async fn mask_image(
    State(app): State<Arc<App>>,
    Query(q): Query<HashMap<String, String>>,
) -> ApiResult<Response> {
    let dir = capture_dir(&app, param(&q, "capture")?)?;
    let sequence: u32 = number(&q, "sequence")?;
    let stop: u32 = number(&q, "stop")?;
    let threshold: f32 = number(&q, "threshold")?;
    let shape = parse_shape(q.get("shape").map(String::as_str).unwrap_or("holes"))?;
    blocking(move || {
        let t = std::time::Instant::now();
        let m = app.masks.capture(&dir)?;
        let (img, pixels) = m.overlay(&dir, sequence, stop, threshold, shape)?;
        let bytes = views::png(&img)?;
        Ok(png_response(
            bytes,
            &[
                ("x-kreisel-mask-pixels", pixels.to_string()),
                (
                    "x-kreisel-ms",
                    format!("{:.0}", t.elapsed().as_secs_f64() * 1e3),
                ),
            ],
        ))
    })
    .await
}

/// `PUT /api/mask/settings`: the capture and the operator's choices.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct MaskSettingsRequest {
    capture: String,
    /// `null`: automatic.
    threshold: Option<f32>,
    shape: MaskShape,
}

async fn save_mask_settings(State(app): State<Arc<App>>, body: Bytes) -> ApiResult<Response> {
    let r: MaskSettingsRequest = parse_body(&body)?;
    let dir = capture_dir(&app, &r.capture)?;
    blocking(move || {
        let path = dir.join(OPERATOR_MASK_SETTINGS);
        // Whatever else a hand-written file holds is kept.
        let mut settings = if path.is_file() {
            MaskSettings::load(&path).map_err(|e| ApiError::from_chain(&e))?
        } else {
            MaskSettings::default()
        };
        settings.threshold = r.threshold;
        settings.shape = r.shape;
        settings
            .validate()
            .map_err(|e| ApiError::bad_request(kreisel_trainer::error::chain(&e)))?;
        settings.save(&path).map_err(|e| ApiError::from_chain(&e))?;
        app.masks.forget(&dir);
        let written = app.root.relative(&path);
        Ok(Json(json!({ "written": written, "settings": settings })).into_response())
    })
    .await
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ModelRequest {
    capture: String,
    /// Default: `objects/OBJECT`.
    #[serde(default)]
    out: Option<String>,
}

async fn build_model(State(app): State<Arc<App>>, body: Bytes) -> ApiResult<Response> {
    let r: ModelRequest = parse_body(&body)?;
    let capture = capture_dir(&app, &r.capture)?;
    let folder = CaptureFolder::open(&capture).map_err(|e| ApiError::from_chain(&e))?;
    if !folder.is_complete() {
        return Err(ApiError::conflict(format!(
            "{}: the capture is not finished (no capture.json); resume it first",
            r.capture
        )));
    }
    let target = match r.out {
        Some(o) => o,
        None => format!("objects/{}", folder.session.object),
    };
    let out = app.root.resolve("out", &target)?;
    if out.exists()
        && !out.join("model.json").is_file()
        && out.read_dir().is_ok_and(|mut d| d.next().is_some())
    {
        return Err(ApiError::conflict(format!(
            "`out` = {target:?} holds something that is not an object model; choose another folder"
        )));
    }
    app.align.forget(&out);
    Ok(accepted(app.jobs.model(capture, out, target)?))
}

/// An object model folder named by the page.
fn model_dir(app: &App, rel: &str) -> ApiResult<PathBuf> {
    folder_with(app, "model", rel, "model.json", "an object model")
}

/// The capture a model records, confined to the data folder.
fn confined_capture(root: &DataRoot, recorded: &Path) -> ApiResult<PathBuf> {
    let rel = if recorded.is_absolute() {
        root.relative(recorded)
    } else {
        // Relative records are relative to where the command ran; look for it in the folder.
        Some(recorded.to_string_lossy().into_owned())
    };
    let rel = rel.ok_or_else(|| {
        ApiError::forbidden(format!(
            "the model's capture {} is outside the data folder",
            recorded.display()
        ))
    })?;
    root.existing("capture", &rel)
}

fn clouds_of(app: &App, dir: &Path) -> ApiResult<Arc<views::ModelClouds>> {
    let root = app.root.clone();
    app.align.model(dir, move |p| confined_capture(&root, p))
}

async fn alignment(
    State(app): State<Arc<App>>,
    Query(q): Query<HashMap<String, String>>,
) -> ApiResult<Json<serde_json::Value>> {
    let dir = model_dir(&app, param(&q, "model")?)?;
    blocking(move || {
        let m = clouds_of(&app, &dir)?;
        let overrides = m.capture.join(OPERATOR_ALIGNMENT);
        let saved = if overrides.is_file() {
            Some(Overrides::load(&overrides).map_err(|e| ApiError::from_chain(&e))?)
        } else {
            None
        };
        Ok(Json(json!({
            "capture": app.root.relative(&m.capture),
            "sequences": m.automatic,
            "saved": saved,
        })))
    })
    .await
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct AlignRequest {
    model: String,
    sequence: u32,
    #[serde(default)]
    seq0_from_seq: Option<PoseRecord>,
}

async fn alignment_preview(State(app): State<Arc<App>>, body: Bytes) -> ApiResult<Response> {
    let r: AlignRequest = parse_body(&body)?;
    let dir = model_dir(&app, &r.model)?;
    blocking(move || {
        let m = clouds_of(&app, &dir)?;
        let (fit, img) = m.preview(r.sequence, r.seq0_from_seq.as_ref())?;
        Ok(png_response(
            views::png(&img)?,
            &[
                (
                    "x-kreisel-residual-mm",
                    fit.residual_rms_mm
                        .map(|v| format!("{v:.3}"))
                        .unwrap_or_else(|| "none".into()),
                ),
                ("x-kreisel-overlap", format!("{:.3}", fit.overlap)),
            ],
        ))
    })
    .await
}

async fn alignment_save(State(app): State<Arc<App>>, body: Bytes) -> ApiResult<Response> {
    let r: AlignRequest = parse_body(&body)?;
    let dir = model_dir(&app, &r.model)?;
    blocking(move || {
        let m = clouds_of(&app, &dir)?;
        if r.sequence == 0 || r.sequence >= m.sequences() {
            return Err(ApiError::bad_request(format!(
                "`sequence` = {}: sequence 0 is the reference; the model has 1..{}",
                r.sequence,
                m.sequences()
            )));
        }
        let (fit, _) = m.fit(r.sequence, r.seq0_from_seq.as_ref())?;
        let path = m.capture.join(OPERATOR_ALIGNMENT);
        let mut overrides = if path.is_file() {
            Overrides::load(&path).map_err(|e| ApiError::from_chain(&e))?
        } else {
            Overrides::default()
        };
        overrides
            .seq0_from_seq
            .insert(r.sequence, fit.seq0_from_seq);
        kreisel_hal::fsutil::write_json_atomic(&path, &overrides)
            .map_err(|e| ApiError::from_chain(&e))?;
        Ok(Json(json!({ "written": app.root.relative(&path), "fit": fit })).into_response())
    })
    .await
}

async fn training(
    State(app): State<Arc<App>>,
    Query(q): Query<HashMap<String, String>>,
) -> ApiResult<Json<serde_json::Value>> {
    let dir = app.root.existing("nets", param(&q, "nets")?)?;
    blocking(move || Ok(Json(scan::training(&dir)))).await
}

async fn file(State(app): State<Arc<App>>, UrlPath(rel): UrlPath<String>) -> ApiResult<Response> {
    let path = app.root.existing("path", &rel)?;
    let kind = match path.extension().and_then(|e| e.to_str()).unwrap_or("") {
        "png" => "image/png",
        "jpg" | "jpeg" => "image/jpeg",
        "json" => "application/json",
        "md" => "text/markdown; charset=utf-8",
        other => {
            return Err(ApiError::forbidden(format!(
            "`path` = {rel:?}: files of type {other:?} are not served (PNG, JPEG, JSON, Markdown)"
        )))
        }
    };
    if !path.is_file() {
        return Err(ApiError::not_found(format!("`path` = {rel:?}: not a file")));
    }
    let bytes = tokio::fs::read(&path)
        .await
        .map_err(|e| ApiError::unprocessable(format!("{}: {e}", path.display())))?;
    Ok((
        [
            (header::CONTENT_TYPE, kind),
            (header::CACHE_CONTROL, "no-store"),
        ],
        bytes,
    )
        .into_response())
}
