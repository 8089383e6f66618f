//! `mdqn judge serve`: people grade a dataset's states in a real browser
//! (headless chromium over WebDriver), the grades land in SQLite, the
//! summary's κ is what a hand computation gives; and the server refuses
//! requests without its token off loopback, path traversal and malformed
//! ids (plain HTTP over loopback).

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};

use mdqn_data::{Dataset, Judgement};

#[path = "../support/mod.rs"]
mod support;

mod http;
mod webdriver;

use support::{mdqn, run_ok};
use webdriver::{Driver, Session, BACKSPACE, ENTER};

/// A one-day run of 14 steps in the simulator: its dataset has real frames
/// and the simulator's judgement of every step.
fn simulated_dataset(dir: &Path) -> PathBuf {
    let run = dir.join("run");
    let mut cmd = mdqn();
    cmd.args([
        "train",
        "--episodes",
        "1",
        "--steps",
        "14",
        "--seed",
        "5",
        "--eval-seeds",
        "0",
    ]);
    for s in [
        "training.minibuffer=4",
        "training.minibatch=2",
        "training.experience_replays=1",
    ] {
        cmd.args(["--set", s]);
    }
    run_ok(cmd.arg("--run").arg(&run));
    run.join("dataset.sqlite")
}

/// `mdqn judge serve` running, with its printed URL; killed when dropped.
struct Server {
    child: Child,
    url: String,
    addr: SocketAddr,
    log: PathBuf,
}

impl Server {
    fn start(dataset: &Path, extra: &[&str]) -> Server {
        let log = dataset.with_extension(format!("serve-{}.log", std::process::id()));
        let mut child = mdqn()
            .args(["judge", "serve"])
            .arg(dataset)
            .args(["--port", "0"])
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .expect("start mdqn judge serve");
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let url = line
            .split(" at ")
            .nth(1)
            .and_then(|r| r.split_whitespace().next())
            .unwrap_or_else(|| {
                panic!(
                    "no URL in {line:?}; log: {}",
                    std::fs::read_to_string(&log).unwrap_or_default()
                )
            })
            .to_string();
        let port: u16 = url
            .split(':')
            .nth(2)
            .and_then(|p| p.split('/').next())
            .and_then(|p| p.parse().ok())
            .unwrap_or_else(|| panic!("no port in {url}"));
        Server {
            child,
            url,
            addr: ([127, 0, 0, 1], port).into(),
            log,
        }
    }

    /// The base URL on loopback, without the token.
    fn base(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Kills it as a crash would (SIGKILL) and returns what it logged.
    fn crash(mut self) -> String {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
        std::fs::read_to_string(&self.log).unwrap()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The grades of two judges, by state: which key letters they press.
fn letters_of(judge: &str, step: i64) -> &'static str {
    let k = step as usize;
    match judge {
        "ann" => ["w", "l", "h", "s", "lh"][k % 5],
        // Agrees with ann on some states, not on others.
        _ => ["w", "l", "hs", "s", "h", "wl", "l"][k % 7],
    }
}

fn mask_of(letters: &str) -> u8 {
    letters.chars().fold(0, |m, c| {
        m | match c {
            'w' => 1,
            'l' => 2,
            'h' => 4,
            's' => 8,
            _ => unreachable!(),
        }
    })
}

/// The state the page shows: (episode, step) from the form.
fn shown_state(s: &Session) -> (i64, i64) {
    let v = s.eval(
        "return [document.querySelector('input[name=episode]').value, document.querySelector('input[name=step]').value];",
    );
    let n = |i: usize| v[i].as_str().unwrap().parse::<i64>().unwrap();
    (n(0), n(1))
}

fn position(s: &Session) -> String {
    s.text("#position")
}

fn wait_position(s: &Session, k: usize, n: usize) {
    let want = format!("state {k} of {n}");
    s.wait_for(&want, |s| position(s) == want);
}

/// Which toggles are on.
fn marked(s: &Session) -> u8 {
    let v = s.eval(
        "return ['wait','look','wave','handshake'].map(function (a) { return document.getElementById('a-' + a).checked; });",
    );
    (0..4).fold(0, |m, i| m | ((v[i] == serde_json::json!(true)) as u8) << i)
}

/// Grades the states at positions `from..=to` with the keyboard, as
/// `judge`, and returns what was graded.
fn grade_with_keys(
    s: &Session,
    judge: &str,
    from: usize,
    to: usize,
    n: usize,
    graded: &mut BTreeMap<(i64, i64), u8>,
) {
    for k in from..=to {
        wait_position(s, k, n);
        let state = shown_state(s);
        let letters = letters_of(judge, state.1);
        s.keys(letters);
        assert_eq!(marked(s), mask_of(letters), "{judge} at {k}: the toggles");
        s.keys(&ENTER.to_string());
        graded.insert(state, mask_of(letters));
    }
}

/// Waits until every picture of the page has loaded.
fn pictures_loaded(s: &Session) {
    s.wait_for("its pictures", |s| {
        s.eval("return Array.from(document.images).every(function (i) { return i.complete && i.naturalWidth > 0; });")
            == serde_json::json!(true)
    });
}

/// Starts at the name page and gives the name.
fn sign_in(s: &Session, base: &str, name: &str) {
    s.goto(&format!("{base}/"));
    s.type_into("#name", name);
    s.keys(&ENTER.to_string());
}

/// The PNG's size, checking it decodes.
fn png_size(bytes: &[u8]) -> (u32, u32) {
    let r = png::Decoder::new(std::io::Cursor::new(bytes))
        .read_info()
        .expect("a PNG");
    (r.info().width, r.info().height)
}

/// Fleiss' κ by hand for states each graded by the same number of judges,
/// the whole set of actions as the category: P_i = (Σ_j n_ij² − n) / (n(n − 1)),
/// P̄ their mean, p_j the share of category j, P̄e = Σ p_j².
fn kappa_by_hand(per_state: &[Vec<u8>]) -> f64 {
    let mut totals = [0f64; 16];
    let mut sum_p = 0.0;
    let mut ratings = 0.0;
    for grades in per_state {
        let n = grades.len() as f64;
        let mut counts = [0f64; 16];
        for &g in grades {
            counts[g as usize] += 1.0;
        }
        sum_p += (counts.iter().map(|c| c * c).sum::<f64>() - n) / (n * (n - 1.0));
        for (t, c) in totals.iter_mut().zip(counts) {
            *t += c;
        }
        ratings += n;
    }
    let p_bar = sum_p / per_state.len() as f64;
    let p_e: f64 = totals.iter().map(|t| (t / ratings).powi(2)).sum();
    (p_bar - p_e) / (1.0 - p_e)
}

/// Where the screenshots go: `MDQN_SCREENSHOTS` or the target's scratch.
fn screenshot_dir() -> PathBuf {
    let dir = std::env::var_os("MDQN_SCREENSHOTS")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_TARGET_TMPDIR")).join("judge-web"));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn two_judges_grade_in_a_real_browser_and_the_summary_agrees() {
    let Some(driver) = Driver::start() else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let dataset = simulated_dataset(tmp.path());
    let server = Server::start(&dataset, &["--states", "10", "--seed", "3"]);
    assert!(
        server.url.starts_with("http://127.0.0.1:") && !server.url.contains("token"),
        "{}",
        server.url
    );
    let base = server.base();
    let n = 10;
    let shots = screenshot_dir();

    let (ann, bob) = std::thread::scope(|scope| {
        let ann = scope.spawn(|| {
            let profile = tempfile::tempdir().unwrap();
            let s = driver.session(profile.path());
            let mut graded = BTreeMap::new();
            sign_in(&s, &base, "ann");
            grade_with_keys(&s, "ann", 1, 5, n, &mut graded);
            wait_position(&s, 6, n);
            assert_eq!(s.text("#graded"), "5 graded");

            // A reload shows the same state; nothing is lost.
            s.refresh();
            wait_position(&s, 6, n);
            assert_eq!(s.text("#graded"), "5 graded");

            // Backspace goes back to the state graded last, with its grade.
            s.keys(&BACKSPACE.to_string());
            wait_position(&s, 5, n);
            let fifth = shown_state(&s);
            assert_eq!(marked(&s), graded[&fifth], "the earlier grade is shown");
            // Enter saves it again and moves on to the first ungraded.
            s.keys(&ENTER.to_string());
            wait_position(&s, 6, n);

            // Coming back under the same name resumes there.
            sign_in(&s, &base, "ann");
            wait_position(&s, 6, n);

            // The judging page, with two toggles on, before saving.
            let state = shown_state(&s);
            s.keys(letters_of("ann", state.1));
            pictures_loaded(&s);
            let shot = s.screenshot();
            std::fs::write(shots.join("judge-page.png"), &shot).unwrap();
            assert_eq!(png_size(&shot).0, 1280);
            s.keys(&ENTER.to_string());
            graded.insert(state, mask_of(letters_of("ann", state.1)));

            grade_with_keys(&s, "ann", 7, n, n, &mut graded);
            s.wait_for("the end", |s| !s.text("#done").is_empty());
            assert!(
                s.text("#done").contains("all 10 states"),
                "{}",
                s.text("#done")
            );
            graded
        });
        let bob = scope.spawn(|| {
            let profile = tempfile::tempdir().unwrap();
            let s = driver.session(profile.path());
            let mut graded = BTreeMap::new();
            sign_in(&s, &base, "bob");
            grade_with_keys(&s, "bob", 1, 3, n, &mut graded);
            // A note: its letters (s, h, w, l) type, they do not toggle.
            wait_position(&s, 4, n);
            let state = shown_state(&s);
            let letters = letters_of("bob", state.1);
            s.keys(letters);
            s.click("#note");
            s.keys("she waves hello, lol");
            assert_eq!(
                marked(&s),
                mask_of(letters),
                "typing a note toggles nothing"
            );
            s.keys(&ENTER.to_string());
            graded.insert(state, mask_of(letters));
            grade_with_keys(&s, "bob", 5, n, n, &mut graded);
            s.wait_for("the end", |s| !s.text("#done").is_empty());
            (graded, state)
        });
        (ann.join().unwrap(), bob.join().unwrap())
    });
    let (bob, noted) = bob;
    assert_eq!(ann.len(), n);
    assert_eq!(bob.len(), n);
    let ann_states: Vec<_> = ann.keys().collect();
    assert_eq!(
        ann_states,
        bob.keys().collect::<Vec<_>>(),
        "the same states"
    );

    // The summary: every state by two people, κ as by hand.
    let profile = tempfile::tempdir().unwrap();
    let s = driver.session(profile.path());
    s.goto(&format!("{base}/summary"));
    assert_eq!(s.text("#by-people-2"), "10");
    let per_state: Vec<Vec<u8>> = ann.keys().map(|k| vec![ann[k], bob[k]]).collect();
    let kappa = kappa_by_hand(&per_state);
    assert_eq!(
        s.text("#kappa-set"),
        format!("{kappa:.3}"),
        "κ over the sets"
    );
    let sim_inside = s.text("#sim-inside");
    // The whole page in the window.
    let height = s.eval("return document.documentElement.scrollHeight;");
    s.resize(1280, height.as_u64().unwrap() as u32 + 140);
    let shot = s.screenshot();
    std::fs::write(shots.join("summary-page.png"), &shot).unwrap();
    png_size(&shot);
    drop(s);

    // Killed as in a crash: every grade is in SQLite, each its own commit.
    let log = server.crash();
    assert!(log.contains("ann graded day"), "the log: {log}");
    let ds = Dataset::open_read_only(&dataset).unwrap();
    let mut stored: BTreeMap<&str, BTreeMap<(i64, i64), Judgement>> = BTreeMap::new();
    let all = ds.judgements().unwrap();
    for (e, st, j) in &all {
        stored
            .entry(j.judge.as_str())
            .or_default()
            .insert((*e, *st), j.clone());
    }
    for (name, graded) in [("ann", &ann), ("bob", &bob)] {
        let theirs = &stored[name];
        assert_eq!(theirs.len(), n, "{name}");
        for (k, mask) in graded {
            assert_eq!(theirs[k].appropriate, *mask, "{name} on {k:?}");
        }
    }
    assert_eq!(stored["bob"][&noted].note, "she waves hello, lol");

    // The simulator beside the people, as the summary said: its set inside
    // the majority of two (each action one of them accepts).
    let inside = ann
        .keys()
        .filter(|k| {
            let sim = stored["simulator"][*k].appropriate;
            sim & !(ann[*k] | bob[*k]) == 0
        })
        .count();
    assert_eq!(
        sim_inside,
        inside.to_string(),
        "the simulator inside the majority"
    );

    // And `mdqn eval --test` scores a checkpoint against the judged states:
    // every judge of a step counts there, the simulator too, and a step
    // whose judges share no action is left out.
    let mut by_step: BTreeMap<(i64, i64), Vec<Judgement>> = BTreeMap::new();
    for (e, st, j) in all {
        by_step.entry((e, st)).or_default().push(j);
    }
    let left_out = by_step
        .values()
        .filter(|js| Judgement::majority(js.iter()) == 0)
        .count();
    let ckpt = dataset
        .with_file_name("checkpoints")
        .join("latest.safetensors");
    let out = run_ok(
        mdqn()
            .args(["eval", "--checkpoint"])
            .arg(&ckpt)
            .arg("--test")
            .arg(&dataset),
    );
    let judged = format!("{} judged states", by_step.len() - left_out);
    assert!(out.contains(&judged), "{judged:?} in {out}");
}

#[test]
fn off_loopback_every_request_needs_the_token() {
    let tmp = tempfile::tempdir().unwrap();
    let dataset = simulated_dataset(tmp.path());
    // Every address of this machine; the test speaks to it on loopback only.
    let server = Server::start(&dataset, &["--host", "0.0.0.0", "--states", "4"]);
    let token = server
        .url
        .split("?token=")
        .nth(1)
        .unwrap_or_else(|| panic!("no token in {}", server.url))
        .to_string();
    assert!(token.len() >= 32, "{token}");
    let a = server.addr;
    for target in [
        "/",
        "/summary",
        "/grades.csv",
        "/judge?name=ann",
        "/state/1/1/gray.gif",
    ] {
        assert_eq!(http::get(a, target, &[]).status, 403, "{target}");
        let flipped = if token.starts_with('0') { '1' } else { '0' };
        let sep = if target.contains('?') { '&' } else { '?' };
        let wrong = format!("{target}{sep}token={flipped}{}", &token[1..]);
        assert_eq!(http::get(a, &wrong, &[]).status, 403, "{wrong}");
    }
    let post = http::post_form(a, "/grade", &[], "name=ann&episode=1&step=1&action=wait");
    assert_eq!(post.status, 403);
    let home = http::get(a, &format!("/?token={token}"), &[]);
    assert_eq!(home.status, 200);
    let cookie = home.header("set-cookie").expect("a cookie").to_string();
    assert!(
        cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"),
        "{cookie}"
    );
    let pair = cookie.split(';').next().unwrap().to_string();
    let summary = http::get(a, "/summary", &[("Cookie", &pair)]);
    assert_eq!(summary.status, 200);
    assert!(summary.text().contains("Fleiss"));
    assert_eq!(home.header("referrer-policy"), Some("same-origin"));
    let log = server.crash();
    assert!(log.contains("403"), "{log}");
}

#[test]
fn nothing_from_the_browser_reaches_the_file_system_unchecked() {
    let tmp = tempfile::tempdir().unwrap();
    let dataset = simulated_dataset(tmp.path());
    let server = Server::start(&dataset, &["--states", "14"]);
    let a = server.addr;
    // A served state's picture is there…
    let gif = http::get(a, "/state/1/3/gray.gif", &[]);
    assert_eq!(gif.status, 200);
    assert!(gif.body.starts_with(b"GIF89a"));
    assert_eq!(gif.header("content-type"), Some("image/gif"));
    let strip = http::get(a, "/state/1/3/depth-strip.png", &[]);
    assert_eq!(strip.status, 200);
    let (w, h) = png_size(&strip.body);
    assert_eq!((w, h), (8 * 320 + 7 * 4, 240));
    // …and nothing else is.
    for target in [
        "/state/1/3/../../../../etc/passwd",
        "/../../../../etc/passwd",
        "/%2e%2e/%2e%2e/etc/passwd",
        "/state/1/3/..%2F..%2F..%2F..%2Fetc%2Fpasswd",
        "/state/..%2F..%2Fetc/passwd/gray.gif",
        "/state/1/3/gray.gif%00.png",
        "/state/1/3/gray.gif/..",
        "/state/1/3/%2Fetc%2Fpasswd",
        "/state/1/3/Cargo.toml",
        "/state/-1/3/gray.gif",
        "/state/1e0/3/gray.gif",
        "/state/0x1/3/gray.gif",
        "/state/1/3;rm/gray.gif",
        "/state/99999999999999999999/3/gray.gif",
        "/state/1/99/gray.gif",
        "/state/2/1/gray.gif",
        "/grades.csv/../../../etc/passwd",
        "/static/../../etc/passwd",
        "/judge/../../etc/passwd",
    ] {
        let r = http::get(a, target, &[]);
        assert!(
            r.status == 400 || r.status == 404,
            "{target}: {} {}",
            r.status,
            r.text()
        );
        let t = r.text();
        assert!(
            !t.contains("root:") && !t.contains("[package]"),
            "{target}: {t}"
        );
    }

    // Grades that cannot be stored are refused with a message in the page.
    let posts = [
        ("name=ann&k=1&episode=1&step=3&action=dance", 400, "\"dance\" is not an action"),
        ("name=ann&k=1&episode=1&step=3", 400, "mark at least one action"),
        ("name=ann&k=1&episode=1&step=99&action=wait", 404, "is not one of the 14 states"),
        ("name=ann&k=1&episode=1%20OR%201%3D1&step=3&action=wait", 400, "is not a number"),
        ("name=ann&k=1&episode=..%2F..&step=3&action=wait", 400, "is not a number"),
        ("name=simulator&k=1&episode=1&step=3&action=wait", 400, "simulator"),
        ("name=%3Cscript%3Ealert(1)%3C/script%3E&k=1&episode=1&step=3&action=wait", 400, "cannot be in a name"),
        ("name=ann&k=1&episode=1&step=3&action=dance&note=%22%3E%3Cscript%3Ealert(1)%3C/script%3E", 400, "is not an action"),
        ("name=&episode=1&step=3&action=wait", 400, "give your name"),
    ];
    for (form, status, message) in posts {
        let r = http::post_form(a, "/grade", &[], form);
        assert_eq!(r.status, status, "{form}: {}", r.text());
        assert!(
            r.text().contains(&pages_escape(message)),
            "{form}: {}",
            r.text()
        );
        assert!(!r.text().contains("<script>alert"), "{form}: markup echoed");
    }
    // A body past the bound is refused before it is read.
    let big = format!(
        "name=ann&episode=1&step=3&action=wait&note={}",
        "x".repeat(100_000)
    );
    assert_eq!(http::post_form(a, "/grade", &[], &big).status, 413);
    // A form from another site is refused.
    let r = http::post_form(
        a,
        "/grade",
        &[("Origin", "http://evil.example")],
        "name=ann&k=1&episode=1&step=3&action=wait",
    );
    assert_eq!(r.status, 403);
    // A bad name on the way in is said on the name page.
    let r = http::get(a, "/judge?name=..%2F..%2Fetc", &[]);
    assert_eq!(r.status, 400);
    assert!(r.text().contains("cannot be in a name"));
    let r = http::get(a, "/judge?name=ann&k=15", &[]);
    assert_eq!(r.status, 400);
    assert!(r.text().contains("numbered 1 to 14"));

    // A good grade goes in and moves on.
    let r = http::post_form(
        a,
        "/grade",
        &[],
        "name=ann&k=1&episode=1&step=3&action=wave&action=look&note=ok%2C+fine",
    );
    assert_eq!(r.status, 303, "{}", r.text());
    assert!(r
        .header("location")
        .unwrap()
        .starts_with("/judge?name=ann&k="));

    // The grades as CSV: all, and one judge's as `mdqn dataset judge` reads them.
    let all = http::get(a, "/grades.csv", &[]);
    assert_eq!(all.status, 200);
    assert_eq!(
        all.text(),
        "episode,step,judge,actions,note\n1,3,ann,look|wave,\"ok, fine\"\n"
    );
    let ann = http::get(a, "/grades.csv?judge=ann", &[]);
    assert_eq!(
        ann.text(),
        "episode,step,actions,note\n1,3,look|wave,ok, fine\n"
    );
    assert_eq!(http::get(a, "/grades.csv?judge=..%2Fx", &[]).status, 400);

    // The log says what was refused.
    let log = server.crash();
    for m in [
        "\"dance\" is not an action",
        "is not one of the 14 states",
        "ann graded day 1, step 3: LH",
    ] {
        assert!(log.contains(m), "{m:?} not in the log: {log}");
    }
    let ds = Dataset::open_read_only(&dataset).unwrap();
    let people: Vec<_> = ds
        .judgements()
        .unwrap()
        .into_iter()
        .filter(|(_, _, j)| j.judge != "simulator")
        .collect();
    assert_eq!(people.len(), 1, "only the good grade: {people:?}");
    assert_eq!(
        (people[0].0, people[0].1, people[0].2.appropriate),
        (1, 3, 6)
    );
    drop(ds);

    // One judge's CSV goes back in with `mdqn dataset judge`, unchanged.
    let csv = tmp.path().join("ann.csv");
    std::fs::write(&csv, &ann.body).unwrap();
    run_ok(
        mdqn()
            .args(["dataset", "judge"])
            .arg(&dataset)
            .args(["--judge", "ann_again", "--grades"])
            .arg(&csv),
    );
    let ds = Dataset::open_read_only(&dataset).unwrap();
    let again: Vec<_> = ds
        .judgements()
        .unwrap()
        .into_iter()
        .filter(|(_, _, j)| j.judge == "ann_again")
        .map(|(e, s, j)| (e, s, j.appropriate, j.note))
        .collect();
    assert_eq!(again, vec![(1, 3, 6, "ok, fine".to_string())]);
}

/// A message as the page writes it (HTML-escaped quotes).
fn pages_escape(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('"', "&quot;")
        .replace('\'', "&#39;")
}

#[test]
fn a_dataset_that_cannot_be_written_loses_the_grade_and_says_so() {
    let tmp = tempfile::tempdir().unwrap();
    let dataset = simulated_dataset(tmp.path());
    let server = Server::start(&dataset, &["--states", "14"]);
    // Another program holds the dataset's write lock (a long import, say)
    // for longer than a writer waits (10 s).
    let holder = rusqlite::Connection::open(&dataset).unwrap();
    holder.execute_batch("BEGIN EXCLUSIVE").unwrap();
    let r = http::post_form(
        server.addr,
        "/grade",
        &[],
        "name=ann&k=1&episode=1&step=3&action=wait",
    );
    assert_eq!(r.status, 503, "{}", r.text());
    assert!(r.text().contains("not saved"), "{}", r.text());
    assert!(r.text().contains("locked"), "{}", r.text());
    // What was marked is still marked, to save again.
    assert!(r.text().contains("id=\"a-wait\" checked"), "{}", r.text());
    holder.execute_batch("ROLLBACK").unwrap();
    let r = http::post_form(
        server.addr,
        "/grade",
        &[],
        "name=ann&k=1&episode=1&step=3&action=wait",
    );
    assert_eq!(r.status, 303, "{}", r.text());
    let log = server.crash();
    assert!(log.contains("locked"), "{log}");
}
