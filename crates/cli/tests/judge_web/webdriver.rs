//! A real browser for the tests: Debian's `chromium`, headless, driven by
//! its `chromedriver` over W3C WebDriver (JSON over HTTP on loopback).
//!
//! A client of its own, some 200 lines over [`super::http`], rather than
//! fantoccini or thirtyfour: those bring an async HTTP client, a TLS stack
//! and the `webdriver` crate's types into every build of the workspace's
//! tests, for the dozen commands used here.

use std::net::{SocketAddr, TcpListener};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use serde_json::{json, Value};

use super::http;

/// W3C WebDriver's key for an element reference.
const ELEMENT: &str = "element-6066-11e4-a52e-4f735466cecf";

/// WebDriver's code of the Enter key.
pub const ENTER: char = '\u{E007}';
/// WebDriver's code of the Backspace key.
pub const BACKSPACE: char = '\u{E003}';

fn on_path(names: &[&str]) -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .flat_map(|dir| names.iter().map(move |n| dir.join(n)))
        .find(|p| p.is_file())
}

/// A running chromedriver.
pub struct Driver {
    child: Child,
    addr: SocketAddr,
    chromium: PathBuf,
}

impl Driver {
    /// Starts chromedriver, or `None` (saying why) where chromium or
    /// chromedriver is missing; with `MDQN_REQUIRE_CHROMIUM` set (as CI sets
    /// it) a missing browser fails the test instead.
    pub fn start() -> Option<Driver> {
        let chromium = on_path(&["chromium", "chromium-browser"]);
        let driver = on_path(&["chromedriver"]);
        let (Some(chromium), Some(driver)) = (chromium, driver) else {
            assert!(
                std::env::var_os("MDQN_REQUIRE_CHROMIUM").is_none(),
                "MDQN_REQUIRE_CHROMIUM is set but chromium or chromedriver is not on PATH \
                 (apt-get install chromium chromium-driver)"
            );
            eprintln!("skipping: chromium or chromedriver is not on PATH");
            return None;
        };
        let port = TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let child = Command::new(&driver)
            .arg(format!("--port={port}"))
            .arg("--allowed-ips=127.0.0.1")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("starting {}: {e}", driver.display()));
        let addr: SocketAddr = ([127, 0, 0, 1], port).into();
        let d = Driver {
            child,
            addr,
            chromium,
        };
        // Bounded: 600 tries of 50 ms.
        for _ in 0..600 {
            if std::net::TcpStream::connect(addr).is_ok() {
                let status = d.call("GET", "/status", None);
                if status["ready"] == json!(true) {
                    return Some(d);
                }
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        panic!("chromedriver on {addr} never became ready");
    }

    fn call(&self, method: &str, path: &str, body: Option<Value>) -> Value {
        let body = body.map(|b| b.to_string()).unwrap_or_default();
        let reply = http::request(
            self.addr,
            method,
            path,
            &[("Content-Type", "application/json; charset=utf-8")],
            body.as_bytes(),
        );
        let v: Value = serde_json::from_slice(&reply.body)
            .unwrap_or_else(|e| panic!("chromedriver {method} {path}: {e}: {}", reply.text()));
        if reply.status != 200 {
            panic!("chromedriver {method} {path}: {} {v}", reply.status);
        }
        v["value"].clone()
    }

    /// A new browser (its own fresh profile in `profile`), headless, kept
    /// off the network.
    pub fn session(&self, profile: &Path) -> Session<'_> {
        let args = [
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-dev-shm-usage",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--disable-extensions",
            "--disable-default-apps",
            "--no-first-run",
            "--no-default-browser-check",
            "--hide-scrollbars",
            "--window-size=1280,1000",
            &format!("--user-data-dir={}", profile.display()),
        ];
        let caps = json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "pageLoadStrategy": "normal",
            "goog:chromeOptions": {"binary": self.chromium, "args": args},
        }}});
        let v = self.call("POST", "/session", Some(caps));
        let id = v["sessionId"]
            .as_str()
            .unwrap_or_else(|| panic!("no session id in {v}"))
            .to_string();
        Session { driver: self, id }
    }
}

impl Drop for Driver {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// One browser.
pub struct Session<'a> {
    driver: &'a Driver,
    id: String,
}

impl Session<'_> {
    fn call(&self, method: &str, path: &str, body: Option<Value>) -> Value {
        self.driver
            .call(method, &format!("/session/{}{path}", self.id), body)
    }

    /// Opens a URL and waits for the page to load.
    pub fn goto(&self, url: &str) {
        self.call("POST", "/url", Some(json!({ "url": url })));
    }

    /// Reloads the page.
    pub fn refresh(&self) {
        self.call("POST", "/refresh", Some(json!({})));
    }

    /// The URL of the page.
    pub fn url(&self) -> String {
        self.call("GET", "/url", None).as_str().unwrap_or("").into()
    }

    /// Runs `script` (a function body) in the page and returns its value.
    pub fn eval(&self, script: &str) -> Value {
        self.call(
            "POST",
            "/execute/sync",
            Some(json!({"script": script, "args": []})),
        )
    }

    /// The element `css` selects.
    pub fn find(&self, css: &str) -> String {
        let v = self.call(
            "POST",
            "/element",
            Some(json!({"using": "css selector", "value": css})),
        );
        v[ELEMENT]
            .as_str()
            .unwrap_or_else(|| panic!("no element {css}: {v}"))
            .into()
    }

    /// The text of the element `css` selects ("" where there is none).
    pub fn text(&self, css: &str) -> String {
        let script = format!(
            "var e = document.querySelector({}); return e ? e.textContent : '';",
            json!(css)
        );
        self.eval(&script).as_str().unwrap_or("").trim().to_string()
    }

    /// Clicks the element `css` selects.
    pub fn click(&self, css: &str) {
        let el = self.find(css);
        self.call("POST", &format!("/element/{el}/click"), Some(json!({})));
    }

    /// Types `text` into the element `css` selects.
    pub fn type_into(&self, css: &str, text: &str) {
        let el = self.find(css);
        self.call(
            "POST",
            &format!("/element/{el}/value"),
            Some(json!({ "text": text })),
        );
    }

    /// Presses and releases each key of `keys` in turn, as a person at the
    /// keyboard would, into whatever has the focus.
    pub fn keys(&self, keys: &str) {
        let mut actions = Vec::new();
        for k in keys.chars() {
            actions.push(json!({"type": "keyDown", "value": k.to_string()}));
            actions.push(json!({"type": "keyUp", "value": k.to_string()}));
        }
        self.call(
            "POST",
            "/actions",
            Some(json!({"actions": [{"type": "key", "id": "keyboard", "actions": actions}]})),
        );
    }

    /// Waits (a bounded number of polls) until `check` holds of the page,
    /// and fails saying `what` otherwise.
    pub fn wait_for(&self, what: &str, check: impl Fn(&Self) -> bool) {
        for _ in 0..1200 {
            if check(self) {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let text = self.eval("return document.body ? document.body.innerText : '';");
        panic!(
            "the page never showed {what}; it is at {} and says:\n{}",
            self.url(),
            text.as_str().unwrap_or("")
        );
    }

    /// A PNG of what the window shows.
    pub fn screenshot(&self) -> Vec<u8> {
        let v = self.call("GET", "/screenshot", None);
        base64_decode(v.as_str().expect("a screenshot as base64"))
    }

    /// Sets the window's size.
    pub fn resize(&self, width: u32, height: u32) {
        self.call(
            "POST",
            "/window/rect",
            Some(json!({"width": width, "height": height})),
        );
    }
}

impl Drop for Session<'_> {
    fn drop(&mut self) {
        let _ = http::request(
            self.driver.addr,
            "DELETE",
            &format!("/session/{}", self.id),
            &[],
            &[],
        );
    }
}

/// Standard base64 (as WebDriver sends screenshots).
fn base64_decode(text: &str) -> Vec<u8> {
    let value = |c: u8| -> u32 {
        match c {
            b'A'..=b'Z' => (c - b'A') as u32,
            b'a'..=b'z' => (c - b'a' + 26) as u32,
            b'0'..=b'9' => (c - b'0' + 52) as u32,
            b'+' => 62,
            b'/' => 63,
            _ => panic!("{c:?} is not base64"),
        }
    };
    let bytes: Vec<u8> = text
        .bytes()
        .filter(|c| !c.is_ascii_whitespace() && *c != b'=')
        .collect();
    let mut out = Vec::with_capacity(bytes.len() * 3 / 4);
    for chunk in bytes.chunks(4) {
        let n = chunk.iter().fold(0u32, |acc, &c| (acc << 6) | value(c)) << (6 * (4 - chunk.len()));
        let b = n.to_be_bytes();
        out.extend_from_slice(&b[1..chunk.len()]);
    }
    out
}

#[test]
fn base64_decodes() {
    assert_eq!(base64_decode("TWFu"), b"Man");
    assert_eq!(base64_decode("TWE="), b"Ma");
    assert_eq!(base64_decode("TQ=="), b"M");
    assert_eq!(base64_decode("aGVsbG8gd29ybGQ="), b"hello world");
}
