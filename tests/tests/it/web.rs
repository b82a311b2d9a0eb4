//! Issue 36: mission control in a real browser. Debian's `chromium`, headless, driven by
//! Playwright for Python with the system browser (`tests/python/web_page.py`; no browser is
//! downloaded), watches a real-time flight and acts on it as a user would: the page loads with no
//! console error, the altitude plot gets ≥ 95 % of the samples, clicking P switches the graph
//! (`althold status` says p within 1 s), a tune to Ny = 2, λ = 0 is refused with its reason
//! shown, a link change appears in the link panel and in the recording, and without the token
//! every command is refused (403) and changes nothing. Then the same with `--drones 3`, drone 2
//! picked. Without chromium the browser tests say "skipped" (CI installs it and sets
//! `ALTHOLD_REQUIRE_BROWSER=1`, which makes a missing browser a failure).

use althold_tests::{Graph, Share, share};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");
const CHROMIUM: &str = "/usr/bin/chromium";

/// The venv with PyPI Playwright (it drives the system chromium; `playwright install` is never run).
fn playwright() -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("pyenv-playwright");
    althold_tests::python_env(&dir, &["playwright==1.65.2"])
}

/// Whether a browser test can run here; a missing browser fails only where CI asks for it.
fn browser_available(test: &str) -> bool {
    if Path::new(CHROMIUM).exists() {
        return true;
    }
    assert!(
        std::env::var_os("ALTHOLD_REQUIRE_BROWSER").is_none(),
        "{test}: {CHROMIUM} is missing (apt-get install chromium) and ALTHOLD_REQUIRE_BROWSER is set"
    );
    eprintln!("{test}: skipped: no {CHROMIUM} (apt-get install chromium)");
    false
}

/// The page's address as `up` printed it (the web process's log line).
fn page_url(g: &Graph) -> String {
    assert!(
        g.wait_for_log("mission control at http://", Duration::from_secs(60)),
        "no mission-control address in the log:\n{}",
        g.log()
    );
    let log = g.log();
    let at = log.find("mission control at http://").unwrap() + "mission control at ".len();
    log[at..]
        .split_whitespace()
        .next()
        .expect("an address")
        .to_string()
}

/// Runs the page script against `g`'s page for drone `drone`; what it saw.
fn drive_page(g: &Graph, drone: u32, screenshot: &Path, watch_s: u32) -> serde_json::Value {
    let url = page_url(g);
    assert!(url.contains("#token="), "{url}");
    let out = g.dir.join("page.json");
    let script = althold_tests::repo_root().join("tests/python/web_page.py");
    let run = std::process::Command::new(playwright())
        .arg(script)
        .args([&url, &g.name, BIN, &drone.to_string()])
        .arg(screenshot)
        .arg(&out)
        .arg(watch_s.to_string())
        .output()
        .expect("run the page script");
    assert!(
        run.status.success(),
        "the page script failed:\n{}\n--- up's log ---\n{}",
        String::from_utf8_lossy(&run.stderr),
        g.log()
    );
    let found: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    eprintln!("the page saw: {found}");
    found
}

/// What every page run must show, whichever drone it watched.
fn check_page(found: &serde_json::Value, watch_s: u32) {
    assert_eq!(
        found["console_errors_before_refusals"],
        serde_json::json!([]),
        "console errors"
    );
    assert_eq!(found["page_errors"], serde_json::json!([]), "page errors");
    let received = found["received"].as_u64().unwrap();
    let span = found["last_k"].as_u64().unwrap() - found["first_k"].as_u64().unwrap() + 1;
    // Over the watch the drone sampled 1000 / 65 per second.
    assert!(
        span as f64 >= 0.9 * f64::from(watch_s) / 0.065,
        "the plot spans only {span} samples in {watch_s} s"
    );
    assert!(
        received as f64 >= 0.95 * span as f64,
        "the plot received {received} of {span} samples"
    );
    let seen = found["switch_seen_s"].as_f64();
    assert!(
        seen.is_some_and(|s| s <= 1.0),
        "no `althold status` started within 1 s of the click said p (first: {seen:?} s after)"
    );
    let tune = found["tune_message"].as_str().unwrap();
    assert!(
        tune.starts_with("refused") && tune.contains("closed-loop check"),
        "{tune}"
    );
    assert_eq!(
        found["tune_shown"], found["tune_message"],
        "the reason is shown"
    );
    assert_eq!(found["tune_after"], 25, "a refused tuning changed Ny");
    assert!(
        found["link_message"].as_str().unwrap().starts_with("ok"),
        "{}",
        found["link_message"]
    );
    assert_eq!(
        found["link_panel"], true,
        "the link panel never showed the spec"
    );
    assert_eq!(found["without_token"], serde_json::json!([403, 403, 403]));
    assert_eq!(found["after_refused"]["controller"], "p");
    assert_eq!(found["after_refused"]["reference_m"], 1.0);
}

#[test]
fn mission_control_in_chromium_watches_switches_refuses_a_tune_and_sets_the_link() {
    if !browser_available("mission_control_in_chromium") {
        return;
    }
    // Made before the flight's share is taken: installing can take a minute.
    playwright();
    // One of the longest flights (about 40 s): ahead of the others, not last.
    let _share = althold_tests::share_first(Share::Flight);
    let mut g = Graph::start(
        Path::new(BIN),
        "web",
        &["--duration", "45s", "--web", "--web-control"],
    );
    let screenshot = Path::new(env!("CARGO_TARGET_TMPDIR")).join("web-switch.png");
    let found = drive_page(&g, 0, &screenshot, 20);
    check_page(&found, 20);
    assert!(
        std::fs::metadata(&screenshot).is_ok_and(|m| m.len() > 10_000),
        "no screenshot at {}",
        screenshot.display()
    );
    eprintln!(
        "screenshot of the page during the switch: {}",
        screenshot.display()
    );
    let status = g.wait(Duration::from_secs(90)).expect("up ended");
    assert!(status.success(), "{}", g.log());
    // It stops within the launcher's grace, whatever its threads were doing.
    assert!(!g.log().contains("web did not stop"), "{}", g.log());
    // The page's actions are in the recording as the CLI's are.
    let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
    assert!(
        rec.link_events
            .iter()
            .any(|(_, e)| e.spec.as_str() == "delay 195ms loss random 20%"
                && e.cause == althold_wire::sample::link_cause::CHANGE_FROM_WEB),
        "the page's link change is not in the recording as the page's"
    );
    assert!(
        rec.events
            .iter()
            .any(|(_, e)| e.kind == althold_wire::sample::event_kind::SWITCH
                && e.controller == althold_wire::sample::ControllerKind::P as u32
                && e.origin == althold_wire::sample::origin::WEB),
        "the page's switch is not in the recording as the page's"
    );
    let (code, report, err) =
        althold_tests::cli(Path::new(BIN), &["report", g.run_dir().to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    assert!(
        report.contains("switch gmvss -> p (from the web page)"),
        "{report}"
    );
    assert!(g.log().contains("[web"), "{}", g.log());
}

#[test]
fn mission_control_with_three_drones_switches_only_the_one_picked() {
    if !browser_available("mission_control_with_three_drones") {
        return;
    }
    playwright();
    let _share = share(Share::Flight);
    let g = Graph::start(
        Path::new(BIN),
        "web3",
        &[
            "--duration",
            "40s",
            "--drones",
            "3",
            "--web",
            "--web-control",
        ],
    );
    let screenshot = g.dir.join("switch-drone-2.png");
    let found = drive_page(&g, 2, &screenshot, 8);
    check_page(&found, 8);
    assert_eq!(
        found["other_drones"],
        serde_json::json!({"0": "gmvss", "1": "gmvss"}),
        "a switch of drone 2 moved another drone"
    );
}

/// A plain HTTP request to `addr`: (status code, body).
fn http(
    addr: &str,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &str,
) -> (u16, String) {
    let mut s = std::net::TcpStream::connect(addr).expect("connect to the page's server");
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let mut req = format!("{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n");
    for (k, v) in headers {
        req.push_str(&format!("{k}: {v}\r\n"));
    }
    req.push_str(&format!("Content-Length: {}\r\n\r\n{body}", body.len()));
    s.write_all(req.as_bytes()).unwrap();
    let mut out = String::new();
    let _ = s.read_to_string(&mut out);
    let code = out
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let body = out
        .split_once("\r\n\r\n")
        .map_or("", |(_, b)| b)
        .to_string();
    (code, body)
}

/// Without `--web-control` the page only watches: every command is refused, whatever it carries;
/// with it, a wrong token, another origin, a form post or another Host name are refused too.
#[test]
fn the_page_refuses_commands_without_control_the_token_or_its_origin() {
    let _share = share(Share::Flight);
    let g = Graph::start(Path::new(BIN), "webro", &["--duration", "30s", "--web"]);
    let url = page_url(&g);
    assert!(
        !url.contains("token"),
        "a read-only page has no token: {url}"
    );
    let addr = url
        .trim_start_matches("http://")
        .trim_end_matches('/')
        .to_string();
    let (code, info) = http(&addr, "GET", "/api/info", &[], "");
    assert_eq!(code, 200, "{info}");
    assert!(info.contains("\"control\":false"), "{info}");
    let json = [("Content-Type", "application/json")];
    let (code, body) = http(&addr, "POST", "/api/switch", &json, r#"{"controller":"p"}"#);
    assert_eq!(code, 403, "{body}");
    assert!(body.contains("read-only"), "{body}");
    for page in [
        "/",
        "/app.js",
        "/uplot.js",
        "/uplot.css",
        "/app.css",
        "/licenses",
    ] {
        let (code, _) = http(&addr, "GET", page, &[], "");
        assert_eq!(code, 200, "{page}");
    }
    let (code, _) = http(&addr, "GET", "/nothing", &[], "");
    assert_eq!(code, 404);
    // A DNS-rebinding page reaches the server under another name: refused.
    let mut s = std::net::TcpStream::connect(&addr).unwrap();
    s.write_all(b"GET /api/info HTTP/1.1\r\nHost: evil.example:80\r\nConnection: close\r\n\r\n")
        .unwrap();
    let mut out = String::new();
    let _ = s.read_to_string(&mut out);
    assert!(out.starts_with("HTTP/1.1 403"), "{out}");
    drop(g);

    // With control: the token, JSON and this origin are each required.
    let g = Graph::start(
        Path::new(BIN),
        "webctl",
        &["--duration", "30s", "--web", "--web-control"],
    );
    let url = page_url(&g);
    let (base, token) = url.split_once("/#token=").expect("a token in the address");
    let addr = base.trim_start_matches("http://").to_string();
    let good = [
        ("Content-Type", "application/json"),
        ("X-Althold-Token", token),
    ];
    let cases: [(&[(&str, &str)], u16); 4] = [
        (&[("Content-Type", "application/json")], 403),
        (
            &[
                ("Content-Type", "application/json"),
                ("X-Althold-Token", "00"),
            ],
            403,
        ),
        (
            &[
                ("Content-Type", "application/json"),
                ("X-Althold-Token", token),
                ("Origin", "http://evil.example"),
            ],
            403,
        ),
        (
            &[
                ("Content-Type", "application/x-www-form-urlencoded"),
                ("X-Althold-Token", token),
            ],
            415,
        ),
    ];
    for (headers, want) in cases {
        let (code, body) = http(&addr, "POST", "/api/ref", headers, r#"{"y_r_m":1.4}"#);
        assert_eq!(code, want, "{headers:?}: {body}");
    }
    let ask = || {
        let (code, out, err) =
            althold_tests::cli(Path::new(BIN), &["status", "--name", &g.name, "--json"]);
        assert_eq!(code, 0, "{err}");
        serde_json::from_str::<serde_json::Value>(&out).unwrap()["reference_m"].clone()
    };
    assert_eq!(ask(), 1.0, "a refused request moved the reference");
    let (code, body) = http(&addr, "POST", "/api/ref", &good, r#"{"y_r_m":1.4}"#);
    assert_eq!(code, 200, "{body}");
    assert!(body.contains("\"ok\":true"), "{body}");
    // The reference acts from the controller's next sample ("from sample k = …"): a status
    // asked before that sample still has the old one.
    assert!(
        althold_tests::wait_until(Duration::from_secs(5), || ask() == 1.4),
        "the reference is {}",
        ask()
    );
    // A bad spec gets `link set`'s own error, and changes nothing.
    let (code, body) = http(
        &addr,
        "POST",
        "/api/link",
        &good,
        r#"{"uplink":"delay -5ms"}"#,
    );
    assert_eq!(code, 200, "{body}");
    assert!(
        body.contains("\"ok\":false") && body.contains("uplink"),
        "{body}"
    );
}
