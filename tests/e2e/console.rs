//! `kreisel console` end to end: the real binary serving its page on the simulated rig, driven
//! by Debian's headless Chromium through ChromeDriver (WebDriver over HTTP), and bad requests
//! sent as raw HTTP so that nothing normalises them on the way.
//!
//! The browser test opens each view, runs a short capture (paused and resumed), moves the
//! threshold slider and waits for the mask to change, saves, and finds the setting in the
//! capture folder; it builds the object model from that setting, accepts an alignment, and looks
//! at training curves and a perception overlay. A screenshot of each view is kept in
//! `CARGO_TARGET_TMPDIR/console-screenshots/`. Without chromium and chromedriver it says so
//! and passes, except in CI (`CI` set), where it fails.

use crate::common;

use base64::Engine;
use serde_json::{json, Value};
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The console on a data folder; killed when dropped.
struct Console {
    child: Child,
    addr: String,
}

impl Console {
    fn start(data: &Path) -> Console {
        let mut child = common::kreisel()
            .args(["console", "--data"])
            .arg(data)
            .args(["--port", "0", "--sim", "--still-width", "600"])
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("start kreisel console");
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let addr = line
            .split("http://")
            .nth(1)
            .and_then(|r| r.split('/').next())
            .unwrap_or_else(|| panic!("no URL in the console's first line: {line:?}"))
            .to_string();
        Console { child, addr }
    }

    fn url(&self) -> String {
        format!("http://{}/", self.addr)
    }

    fn alive(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }
}

impl Drop for Console {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// One HTTP/1.1 request on a fresh connection, exactly as given (no normalisation).
fn http(addr: &str, method: &str, target: &str, body: &[u8]) -> (u16, String, Vec<u8>) {
    try_http(addr, method, target, body).unwrap_or_else(|e| panic!("{e}"))
}

/// [`http`], with "no answer" (the connection closed, or nothing within 120 s) as an error.
fn try_http(
    addr: &str,
    method: &str,
    target: &str,
    body: &[u8],
) -> Result<(u16, String, Vec<u8>), String> {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(120))).unwrap();
    let head = format!(
        "{method} {target} HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    );
    s.write_all(head.as_bytes()).unwrap();
    // A server may answer (413) before reading a huge body and close: a failed write is fine.
    let _ = s.write_all(body);
    // Read the head, then the body by its length (ChromeDriver keeps the connection open).
    let mut raw = Vec::new();
    let mut buf = [0u8; 65536];
    let split = loop {
        if let Some(p) = raw.windows(4).position(|w| w == b"\r\n\r\n") {
            break p;
        }
        match s.read(&mut buf) {
            Ok(0) => {
                return Err(format!(
                    "no HTTP answer to {method} {target} (closed): {raw:?}"
                ))
            }
            Err(e) => {
                return Err(format!(
                    "no HTTP answer to {method} {target} ({e}): {raw:?}"
                ))
            }
            Ok(n) => raw.extend_from_slice(&buf[..n]),
        }
    };
    let head = String::from_utf8_lossy(&raw[..split]).to_string();
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap();
    let lower = head.to_ascii_lowercase();
    let length = lower
        .lines()
        .find_map(|l| l.strip_prefix("content-length:"))
        .and_then(|v| v.trim().parse::<usize>().ok());
    let mut body = raw[split + 4..].to_vec();
    match length {
        Some(n) => {
            while body.len() < n {
                match s.read(&mut buf) {
                    Ok(0) | Err(_) => break,
                    Ok(k) => body.extend_from_slice(&buf[..k]),
                }
            }
        }
        None => {
            let _ = s.read_to_end(&mut body);
        }
    }
    if lower.contains("transfer-encoding: chunked") {
        body = dechunk(&body);
    }
    Ok((status, head, body))
}

fn dechunk(mut b: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    loop {
        let Some(eol) = b.windows(2).position(|w| w == b"\r\n") else {
            return out;
        };
        let n = usize::from_str_radix(String::from_utf8_lossy(&b[..eol]).trim(), 16).unwrap_or(0);
        if n == 0 {
            return out;
        }
        out.extend_from_slice(&b[eol + 2..eol + 2 + n]);
        b = &b[eol + 4 + n..];
    }
}

fn http_json(addr: &str, method: &str, target: &str, body: &Value) -> (u16, Value) {
    let (status, _, bytes) = http(addr, method, target, body.to_string().as_bytes());
    (
        status,
        serde_json::from_slice(&bytes).unwrap_or(Value::Null),
    )
}

/// A 4xx whose JSON body says what is wrong, mentioning `word`.
fn assert_refused(answer: (u16, String, Vec<u8>), status: u16, word: &str, what: &str) {
    let (got, head, body) = answer;
    let text = String::from_utf8_lossy(&body).to_string();
    assert_eq!(got, status, "{what}: {head}\n{text}");
    let message = serde_json::from_str::<Value>(&text)
        .ok()
        .and_then(|v| v["error"].as_str().map(String::from))
        .unwrap_or(text);
    assert!(!message.is_empty(), "{what}: no message");
    assert!(
        message.to_lowercase().contains(&word.to_lowercase()),
        "{what}: {message:?} does not mention {word:?}"
    );
}

#[test]
fn bad_requests_get_a_4xx_with_a_message_and_never_crash_the_console() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    std::fs::create_dir_all(data.join("captures")).unwrap();
    let outside = dir.path().join("secret");
    std::fs::create_dir_all(&outside).unwrap();
    std::fs::write(outside.join("notes.json"), b"{}").unwrap();
    std::os::unix::fs::symlink(&outside, data.join("link")).unwrap();
    let mut console = Console::start(&data);
    let a = console.addr.clone();

    // Unknown capture, model, nets.
    assert_refused(
        http(&a, "GET", "/api/mask/info?capture=captures/nope", b""),
        404,
        "captures/nope",
        "unknown capture",
    );
    assert_refused(
        http(
            &a,
            "POST",
            "/api/capture/resume",
            br#"{"capture": "captures/nope"}"#,
        ),
        404,
        "captures/nope",
        "resuming an unknown capture",
    );
    assert_refused(
        http(&a, "GET", "/api/alignment?model=objects/none", b""),
        404,
        "objects/none",
        "unknown model",
    );
    // Malformed and wrong JSON.
    assert_refused(
        http(&a, "POST", "/api/capture", b"{\"name\": "),
        400,
        "body",
        "malformed JSON",
    );
    assert_refused(
        http(
            &a,
            "POST",
            "/api/capture",
            br#"{"name": "x", "stops": "many"}"#,
        ),
        400,
        "stops",
        "a string for a number",
    );
    assert_refused(
        http(&a, "POST", "/api/capture", br#"{"name": "x", "colour": 3}"#),
        400,
        "colour",
        "an unknown field",
    );
    assert_refused(
        http(&a, "POST", "/api/capture", br#"{"name": "../x"}"#),
        400,
        "name",
        "a capture name that is a path",
    );
    assert_refused(
        http(
            &a,
            "POST",
            "/api/capture",
            br#"{"name": "x", "object": "no_such_thing"}"#,
        ),
        404,
        "object",
        "an unknown object",
    );
    assert_refused(
        http(
            &a,
            "POST",
            "/api/capture",
            br#"{"name": "x", "sequences": 0}"#,
        ),
        400,
        "sequences",
        "zero sequences",
    );
    assert_refused(
        http(
            &a,
            "PUT",
            "/api/mask/settings",
            br#"{"capture": "captures/nope", "threshold": 3, "shape": "round"}"#,
        ),
        400,
        "round",
        "an unknown shape",
    );
    // Paths with `..`, absolute, encoded, or through a link out of the folder.
    for (target, word) in [
        ("/files/../../etc/passwd", ".."),
        ("/files/%2e%2e/%2e%2e/etc/passwd", ".."),
        ("/files/captures/../../secret/notes.json", ".."),
        ("/files//etc/passwd", "absolute"),
        ("/api/mask/info?capture=../secret", ".."),
        ("/api/mask/info?capture=/etc", "absolute"),
        ("/api/training?nets=%2Fetc", "absolute"),
        ("/api/alignment?model=captures%2F..%2F..", ".."),
    ] {
        assert_refused(http(&a, "GET", target, b""), 400, word, target);
    }
    assert_refused(
        http(&a, "GET", "/files/link/notes.json", b""),
        403,
        "outside",
        "a link out of the data folder",
    );
    assert_refused(
        http(&a, "POST", "/api/capture/resume", br#"{"capture": "/etc"}"#),
        400,
        "absolute",
        "an absolute capture in a body",
    );
    // Query parameters.
    assert_refused(
        http(&a, "GET", "/api/mask?capture=captures/nope", b""),
        404,
        "nope",
        "mask of an unknown capture",
    );
    // A huge body.
    let huge = vec![b' '; 8 << 20];
    let (status, _, _) = http(&a, "POST", "/api/capture", &huge);
    assert_eq!(status, 413, "an 8 MiB body");
    // Nothing to pause, nobody to answer, unknown routes and methods, a folder through a link.
    for (method, target, status, word) in [
        ("POST", "/api/capture/pause", 409, "no capture"),
        ("POST", "/api/operator/continue", 409, "operator"),
        ("GET", "/api/nothing", 404, "route"),
        ("DELETE", "/api/status", 405, "method"),
        ("GET", "/files/link", 403, "outside"),
    ] {
        assert_refused(http(&a, method, target, b""), status, word, target);
    }

    // Still serving, and nothing was written outside or inside.
    assert!(console.alive(), "the console died");
    let (status, v) = http_json(&a, "GET", "/api/status", &Value::Null);
    assert_eq!(status, 200);
    assert_eq!(v["simulated"], true);
    assert_eq!(v["devices"].as_array().unwrap().len(), 3);
    assert!(v["devices"]
        .as_array()
        .unwrap()
        .iter()
        .all(|d| d["simulated"] == true && d["ok"] == true));
    assert_eq!(std::fs::read_dir(data.join("captures")).unwrap().count(), 0);
    assert_eq!(std::fs::read_dir(&outside).unwrap().count(), 1);
}

/// ChromeDriver's WebDriver session.
struct Browser {
    driver: Child,
    addr: String,
    session: String,
    shots: PathBuf,
}

const CHROMEDRIVER: &str = "/usr/bin/chromedriver";
const CHROMIUM: &str = "/usr/bin/chromium";

impl Browser {
    /// `None` (and a note) when the browser is not installed outside CI; in CI a missing
    /// browser fails the test.
    fn start(shots: PathBuf) -> Option<Browser> {
        if !Path::new(CHROMEDRIVER).exists() || !Path::new(CHROMIUM).exists() {
            let msg = format!(
                "{CHROMIUM} and {CHROMEDRIVER} are needed (Debian: apt-get install chromium chromium-driver; .ci/run installs them)"
            );
            assert!(std::env::var_os("CI").is_none(), "{msg}");
            eprintln!("SKIPPED the browser test: {msg}");
            return None;
        }
        // A browser that starts too slowly on a loaded machine (both cores busy with the other
        // tests) can leave the session request unanswered: one retry with a fresh ChromeDriver.
        let mut last = String::new();
        for attempt in 1..=2 {
            let port = std::net::TcpListener::bind("127.0.0.1:0")
                .unwrap()
                .local_addr()
                .unwrap()
                .port();
            let mut driver = Command::new(CHROMEDRIVER)
                .arg(format!("--port={port}"))
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .expect("start chromedriver");
            let addr = format!("127.0.0.1:{port}");
            let t = Instant::now();
            while TcpStream::connect(&addr).is_err() {
                assert!(
                    t.elapsed() < Duration::from_secs(30),
                    "chromedriver never listened"
                );
                std::thread::sleep(Duration::from_millis(100));
            }
            let caps = json!({"capabilities": {"alwaysMatch": {
                "browserName": "chrome",
                "goog:chromeOptions": {
                    "binary": CHROMIUM,
                    "args": ["--headless=new", "--no-sandbox", "--disable-gpu",
                             "--disable-dev-shm-usage", "--window-size=1400,1000"]
                }
            }}});
            match try_http(&addr, "POST", "/session", caps.to_string().as_bytes()) {
                Ok((200, _, bytes)) => {
                    let v: Value = serde_json::from_slice(&bytes).unwrap_or(Value::Null);
                    let session = v["value"]["sessionId"]
                        .as_str()
                        .expect("a session id")
                        .to_string();
                    let b = Browser {
                        driver,
                        addr,
                        session,
                        shots,
                    };
                    std::fs::create_dir_all(&b.shots).unwrap();
                    return Some(b);
                }
                Ok((status, _, bytes)) => {
                    last = format!(
                        "WebDriver POST /session: {status} {}",
                        String::from_utf8_lossy(&bytes)
                    )
                }
                Err(e) => last = e,
            }
            eprintln!("browser session, attempt {attempt}: {last}");
            let _ = driver.kill();
            let _ = driver.wait();
        }
        panic!("{last}");
    }

    fn call(&self, method: &str, path: &str, body: Value) -> Value {
        let body = if body.is_null() { json!({}) } else { body };
        let (status, v) = http_json(&self.addr, method, path, &body);
        assert_eq!(status, 200, "WebDriver {method} {path}: {v}");
        v["value"].clone()
    }

    fn s(&self, rest: &str) -> String {
        format!("/session/{}{rest}", self.session)
    }

    fn go(&self, url: &str) {
        self.call("POST", &self.s("/url"), json!({ "url": url }));
    }

    fn element(&self, css: &str) -> String {
        let v = self.call(
            "POST",
            &self.s("/element"),
            json!({"using": "css selector", "value": css}),
        );
        v.as_object()
            .and_then(|o| o.values().next())
            .and_then(Value::as_str)
            .unwrap_or_else(|| panic!("no element {css}"))
            .to_string()
    }

    fn click(&self, css: &str) {
        let e = self.element(css);
        self.call("POST", &self.s(&format!("/element/{e}/click")), json!({}));
    }

    fn type_into(&self, css: &str, text: &str) {
        let e = self.element(css);
        self.call("POST", &self.s(&format!("/element/{e}/clear")), json!({}));
        self.keys(css, text);
    }

    fn keys(&self, css: &str, text: &str) {
        let e = self.element(css);
        self.call(
            "POST",
            &self.s(&format!("/element/{e}/value")),
            json!({ "text": text }),
        );
    }

    fn js(&self, script: &str) -> Value {
        self.call(
            "POST",
            &self.s("/execute/sync"),
            json!({"script": script, "args": []}),
        )
    }

    /// Waits until `script` returns something truthy; returns it.
    fn wait(&self, what: &str, script: &str, timeout_s: u64) -> Value {
        let t = Instant::now();
        loop {
            let v = self.js(script);
            let truthy =
                !matches!(&v, Value::Null | Value::Bool(false)) && v != json!("") && v != json!(0);
            if truthy {
                return v;
            }
            if t.elapsed() > Duration::from_secs(timeout_s) {
                self.screenshot("failure");
                let errors = self.js(
                    "return Array.from(document.querySelectorAll('.error')).map(e => e.textContent).join(' | ')",
                );
                panic!("waited {timeout_s} s for {what}; errors on the page: {errors}");
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    fn screenshot(&self, name: &str) -> PathBuf {
        let v = self.call("GET", &self.s("/screenshot"), Value::Null);
        let png = base64::engine::general_purpose::STANDARD
            .decode(v.as_str().unwrap())
            .unwrap();
        assert!(png.starts_with(b"\x89PNG"), "{name}: not a PNG");
        let path = self.shots.join(format!("{name}.png"));
        std::fs::write(&path, png).unwrap();
        path
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        if !self.session.is_empty() {
            let _ = http(&self.addr, "DELETE", &self.s(""), b"");
        }
        let _ = self.driver.kill();
        let _ = self.driver.wait();
    }
}

#[test]
fn the_page_drives_a_capture_masks_alignment_training_and_perception_on_the_simulated_rig() {
    let shots = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("console-screenshots");
    let Some(browser) = Browser::start(shots.clone()) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    std::fs::create_dir_all(&data).unwrap();
    // What the trainer and the runtime wrote elsewhere: the shipped nets (their reports hold the
    // training curves) and an evaluation of them with its overlays.
    let zoo = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/zoo");
    let nets = data.join("nets/zoo");
    std::fs::create_dir_all(&nets).unwrap();
    for f in [
        "seg_report.json",
        "pose_report.json",
        "seg_net.json",
        "seg_curves.png",
    ] {
        std::fs::copy(zoo.join(f), nets.join(f)).unwrap();
    }
    let eval = data.join("eval");
    common::run_ok(&[
        "eval",
        "--models",
        zoo.to_str().unwrap(),
        "--objects",
        "spray_bottle,paper_roll",
        "--bins",
        "1",
        "--seed",
        "5",
        "--out",
        eval.to_str().unwrap(),
    ]);
    let console = Console::start(&data);
    let url = console.url();

    // Devices: three simulated devices, clearly marked.
    browser.go(&format!("{url}#devices"));
    browser.wait(
        "three device rows",
        "return document.querySelectorAll('#devices tbody tr').length === 3",
        30,
    );
    let marked = browser.js(
        "return Array.from(document.querySelectorAll('#devices tbody tr')).every(r => r.dataset.simulated === 'true' && r.textContent.includes('simulated'))",
    );
    assert_eq!(marked, json!(true));
    assert_eq!(
        browser.js("return document.getElementById('rigmode').textContent"),
        json!("SIMULATED RIG")
    );
    browser.screenshot("devices");

    // Capture: start, pause (during the calibration turn: it stops before the first stop),
    // resume from the list, finish.
    browser.click("#nav-capture");
    browser.type_into("#cap-name", "salts");
    browser.type_into("#cap-object", "epsom_salts");
    browser.type_into("#cap-sequences", "2");
    browser.type_into("#cap-stops", "6");
    browser.type_into("#cap-calib-stops", "12");
    browser.click("#cap-start");
    browser.wait(
        "the capture to run",
        "return document.body.dataset.jobState === 'running'",
        30,
    );
    browser.click("#cap-pause");
    browser.wait(
        "the capture to pause",
        "return document.body.dataset.jobState === 'paused' || document.body.dataset.jobState === 'failed'",
        120,
    );
    assert_eq!(
        browser.js("return document.body.dataset.jobState"),
        json!("paused"),
        "{}",
        browser.js("return document.querySelector('.job-error').textContent")
    );
    let capture = data.join("captures/salts");
    assert!(capture.join("session.json").is_file());
    assert!(
        !capture.join("capture.json").exists(),
        "a paused capture is not complete"
    );
    browser.screenshot("capture-paused");
    browser.wait(
        "the resume button",
        "return document.querySelector('.cap-resume[data-capture=\"captures/salts\"]') !== null",
        30,
    );
    browser.click(".cap-resume[data-capture=\"captures/salts\"]");
    browser.wait(
        "the capture to finish",
        "return document.body.dataset.jobState === 'done' || document.body.dataset.jobState === 'failed'",
        300,
    );
    assert_eq!(
        browser.js("return document.body.dataset.jobState"),
        json!("done")
    );
    assert!(capture.join("capture.json").is_file());
    browser.wait(
        "the latest frame",
        "const i = document.getElementById('latest-frame'); return i.complete && i.naturalWidth > 0",
        30,
    );
    browser.wait(
        "the five earlier frames beside it (the job lists its last six, however seldom the page polls)",
        "return Array.from(document.querySelectorAll('#recent-frames img')).filter(i => i.complete && i.naturalWidth > 0).length === 5",
        30,
    );
    browser.screenshot("capture");

    // Masks: the automatic threshold first, then the slider moved with the keyboard.
    browser.click("#nav-masks");
    let first = browser.wait(
        "the first mask",
        "const i = document.getElementById('mask-image'); return i.dataset.threshold && [i.dataset.threshold, document.getElementById('mask-pixels').dataset.pixels]",
        120,
    );
    let (t0, px0) = (first[0].as_str().unwrap().to_string(), first[1].clone());
    browser.keys("#mask-threshold", &"\u{E014}".repeat(40)); // ArrowRight × 40 = +20
    let moved = browser.wait(
        "the mask at the moved threshold",
        &format!(
            "const s = document.getElementById('mask-threshold').value, i = document.getElementById('mask-image');
             return s !== '{t0}' && i.dataset.threshold === s && [s, document.getElementById('mask-pixels').dataset.pixels]"
        ),
        60,
    );
    let t1: f64 = moved[0].as_str().unwrap().parse().unwrap();
    let t0: f64 = t0.parse().unwrap();
    assert!((t1 - t0 - 20.0).abs() < 0.6 || t1 == 255.0, "{t0} → {t1}");
    assert_ne!(
        moved[1], px0,
        "the mask did not change when the threshold went {t0} → {t1}"
    );
    browser.screenshot("masks");
    browser.click("#mask-save");
    browser.wait(
        "the settings to be saved",
        "return document.getElementById('mask-saved').dataset.written",
        30,
    );
    let saved = common::json(&capture.join("mask_settings.json"));
    assert!(
        (saved["threshold"].as_f64().unwrap() - t1).abs() < 1e-3,
        "{saved}"
    );
    assert_eq!(saved["shape"], "holes");

    // The object model takes the saved threshold up.
    browser.click("#model-build");
    browser.wait(
        "the object model",
        "return document.body.dataset.jobKind === 'model' && (document.body.dataset.jobState === 'done' || document.body.dataset.jobState === 'failed')",
        600,
    );
    assert_eq!(
        browser.js("return document.body.dataset.jobState"),
        json!("done")
    );
    let model = data.join("objects/salts");
    let record = common::json(&model.join("masks/settings.json"));
    assert_eq!(record["rgbd_threshold"]["source"], "operator", "{record}");
    assert!((record["rgbd_threshold"]["value"].as_f64().unwrap() - t1).abs() < 1e-3);

    // Alignment: the automatic result with its residual; accepted into the capture.
    browser.click("#nav-alignment");
    let residual = browser.wait(
        "the alignment preview",
        "const i = document.getElementById('align-image'); const r = document.getElementById('align-residual').textContent; return i.complete && i.naturalWidth > 0 && r",
        120,
    );
    let residual: f64 = residual
        .as_str()
        .unwrap()
        .parse()
        .expect("a residual in mm");
    assert!(
        residual.is_finite() && residual < 5.0,
        "residual {residual} mm"
    );
    browser.screenshot("alignment");
    // An entered transform, 2 cm off the automatic one, fits worse.
    let t = browser.js("return document.getElementById('align-t').value");
    let mut t: Vec<f64> = t
        .as_str()
        .unwrap()
        .split(',')
        .map(|v| v.trim().parse().unwrap())
        .collect();
    t[0] += 0.02;
    browser.type_into(
        "#align-t",
        &t.iter()
            .map(|v| format!("{v:.5}"))
            .collect::<Vec<_>>()
            .join(", "),
    );
    browser.click("#align-preview");
    let worse = browser.wait(
        "the entered transform's residual",
        &format!("const r = document.getElementById('align-residual').textContent; return r !== '{residual:.3}' && r"),
        60,
    );
    let worse: f64 = worse.as_str().unwrap().parse().unwrap_or(f64::INFINITY);
    assert!(
        worse > residual,
        "2 cm off: residual {worse} mm, automatic {residual} mm"
    );
    browser.screenshot("alignment-entered");
    browser.click("#align-accept");
    browser.wait(
        "the accepted transform",
        "return document.getElementById('align-saved').textContent.includes('alignment_overrides.json')",
        60,
    );
    let overrides = common::json(&capture.join("alignment_overrides.json"));
    let automatic = common::json(&model.join("alignment.json"));
    assert_eq!(
        overrides["seq0_from_seq"]["1"], automatic["sequences"][1]["seq0_from_seq"],
        "the accepted transform is the automatic one"
    );

    // Training curves of the shipped nets' reports.
    browser.click("#nav-training");
    let points = browser.wait(
        "the training curves",
        "return +document.getElementById('train-summary').dataset.points",
        30,
    );
    assert!(points.as_f64().unwrap() >= 2.0, "{points}");
    browser.screenshot("training");

    // Perception: the evaluation's overlays.
    browser.click("#nav-perception");
    browser.wait(
        "an overlay",
        "const i = document.querySelector('img.perception'); return i && i.complete && i.naturalWidth > 0",
        30,
    );
    browser.screenshot("perception");
    for view in [
        "devices",
        "capture-paused",
        "capture",
        "masks",
        "alignment",
        "alignment-entered",
        "training",
        "perception",
    ] {
        assert!(shots.join(format!("{view}.png")).is_file(), "{view}");
    }
    eprintln!("screenshots in {}", shots.display());
}

#[test]
fn without_sim_the_console_reports_the_real_devices_it_cannot_open_and_refuses_to_capture() {
    let dir = tempfile::tempdir().unwrap();
    let mut child = common::kreisel()
        .args(["console", "--data"])
        .arg(dir.path())
        .args([
            "--port",
            "0",
            "--turntable",
            "serial:/dev/kreisel-no-such-port",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let console = Console {
        addr: line
            .split("http://")
            .nth(1)
            .and_then(|r| r.split('/').next())
            .unwrap()
            .to_string(),
        child,
    };
    let (status, v) = http_json(&console.addr, "GET", "/api/status", &Value::Null);
    assert_eq!(status, 200);
    assert_eq!(v["simulated"], false);
    let devices = v["devices"].as_array().unwrap();
    assert_eq!(devices.len(), 3);
    for d in devices {
        assert_eq!(d["simulated"], false, "{d}");
        assert_eq!(d["ok"], false, "{d}");
        let uri = d["uri"].as_str().unwrap();
        assert!(
            d["detail"].as_str().unwrap().contains(uri),
            "the reason names the device: {d}"
        );
    }
    // A real rig captures only with a calibration of the data folder.
    let (status, _, body) = http(&console.addr, "POST", "/api/capture", br#"{"name": "cup"}"#);
    assert_eq!(status, 409);
    assert!(String::from_utf8_lossy(&body).contains("calibrate"));
}
