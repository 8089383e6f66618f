//! `mdqn judge serve DATASET`: people grade a dataset's states in their
//! browser, as the paper's three judges did, one state at a time.
//!
//! The states are those a grading sheet of the same `--states` and `--seed`
//! shows ([`Draw`], one owner for the choice). A judge gives a name, then
//! sees each state's eight grey and eight depth frames, playing and side by
//! side, and nothing of what the robot did; they mark every appropriate
//! action (keys W L H S), and Enter saves the grade into the dataset's
//! `judgements` table, one transaction per grade, and moves on. Each judge
//! has an order of their own (drawn from their name), and a judge who comes
//! back resumes where they stopped. The summary page gives each state's
//! majority (the rule of [`Judgement::majority`]), Fleiss' κ between the
//! people and the simulator's own judge beside them, and the grades as CSV.
//!
//! Nothing from the browser reaches the file system: pictures are made from
//! the dataset's frames, for the served states only, named by numbers that
//! are checked against them. The server holds at most [`MAX_CONNECTIONS`]
//! connections and reads at most [`MAX_BODY_BYTES`] of a request's body.
//! On an address other than loopback every request needs a random token,
//! which the printed URL carries (then a cookie).

mod media;
mod pages;
pub mod stats;

use std::collections::{HashMap, HashSet, VecDeque};
use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, Result};
use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, Path as UrlPath, Query, Request, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{Html, IntoResponse, Redirect, Response};
use axum::routing::{get, post};
use axum::Router;
use clap::Subcommand;
use mdqn_data::{Dataset, Judgement};
use mdqn_env::{Action, ActionSet};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};

use crate::judge::{parse_actions, Draw, GRADES_HEADER, SIMULATOR};
use media::{Cam, Picture};
use pages::{judge_url, JudgeView};

/// The most characters of a judge's name.
pub const MAX_NAME_CHARS: usize = 40;
/// The most characters of a note.
pub const MAX_NOTE_CHARS: usize = 500;
/// The most bytes of a request's body (a grade is a few hundred).
pub const MAX_BODY_BYTES: usize = 16 * 1024;
/// The most connections held at once; more wait to be accepted.
pub const MAX_CONNECTIONS: usize = 64;
/// How long a connection may take to send a request's head.
const HEADER_TIMEOUT: Duration = Duration::from_secs(20);
/// How long a connection is kept, after which it is closed once idle (a
/// browser opens a new one).
const CONNECTION_LIFETIME: Duration = Duration::from_secs(120);
/// Pictures kept made, the most recent first.
const PICTURE_CACHE: usize = 48;

/// `mdqn judge` subcommands.
#[derive(Subcommand)]
pub enum JudgeCommand {
    /// Serve a dataset's states to people who grade them in a browser (the
    /// grades go into the dataset's `judgements` table).
    Serve(ServeArgs),
}

/// `mdqn judge serve`.
#[derive(clap::Args)]
pub struct ServeArgs {
    /// The dataset whose states to grade.
    pub dataset: PathBuf,
    #[command(flatten)]
    pub draw: Draw,
    /// Address to listen on: 127.0.0.1 is this machine only; another one
    /// (0.0.0.0: every address) opens the server to the network, and then
    /// every request needs the token of the printed URL.
    #[arg(long, default_value = "127.0.0.1")]
    pub host: IpAddr,
    /// Port to listen on (0: any free one).
    #[arg(long, default_value_t = 8765)]
    pub port: u16,
}

pub fn run(cmd: JudgeCommand) -> Result<()> {
    match cmd {
        JudgeCommand::Serve(args) => serve(args),
    }
}

/// What every request shares.
struct App {
    ds: Mutex<Dataset>,
    /// The dataset as the command line named it.
    dataset: String,
    /// Why the dataset cannot be written, if it cannot.
    read_only: Option<String>,
    /// The served states, in order.
    states: Vec<(i64, i64)>,
    /// Each served state's place in `states`.
    index: HashMap<(i64, i64), usize>,
    /// How the states were chosen.
    draw: Draw,
    /// The token every request needs, off loopback.
    token: Option<String>,
    /// Name of the cookie that carries the token.
    cookie: String,
    pictures: Mutex<VecDeque<(PictureKey, Arc<Vec<u8>>)>>,
}

type PictureKey = ((i64, i64), Cam, Picture);

/// A request that cannot be answered: its status and what to tell the
/// person (in the page) and the operator (in the log).
#[derive(Debug)]
struct Failure {
    status: StatusCode,
    message: String,
}

impl Failure {
    fn new(status: StatusCode, message: impl Into<String>) -> Failure {
        Failure {
            status,
            message: message.into(),
        }
    }
    fn bad(message: impl Into<String>) -> Failure {
        Failure::new(StatusCode::BAD_REQUEST, message)
    }
    fn not_found(message: impl Into<String>) -> Failure {
        Failure::new(StatusCode::NOT_FOUND, message)
    }
}

impl From<anyhow::Error> for Failure {
    fn from(e: anyhow::Error) -> Failure {
        Failure::new(StatusCode::INTERNAL_SERVER_ERROR, crate::error_text(&e))
    }
}

impl From<mdqn_data::DataError> for Failure {
    fn from(e: mdqn_data::DataError) -> Failure {
        Failure::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string())
    }
}

impl IntoResponse for Failure {
    fn into_response(self) -> Response {
        tracing::warn!("{}: {}", self.status.as_u16(), self.message);
        (self.status, Html(pages::error_page(&self.message))).into_response()
    }
}

type Answer = Result<Response, Failure>;

fn serve(args: ServeArgs) -> Result<()> {
    let path = &args.dataset;
    let (ds, read_only) = match Dataset::open(path) {
        // SQLite opens a file it may not write for reading only, and says
        // so at the first write: say it now.
        Ok(ds) => match std::fs::OpenOptions::new().append(true).open(path) {
            Ok(_) => (ds, None),
            Err(e) => {
                let why = format!(
                    "{}: {e}: grades cannot be saved until the dataset can be written",
                    path.display()
                );
                tracing::warn!("{why}");
                (ds, Some(why))
            }
        },
        Err(write_err) => match Dataset::open_read_only(path) {
            Ok(ds) => {
                let why = format!("{write_err}; grades cannot be saved");
                tracing::warn!("{why}");
                (ds, Some(why))
            }
            // Not readable either: what is wrong is not the permission.
            Err(_) => return Err(write_err.into()),
        },
    };
    let states = args.draw.states_of(&ds)?;
    let index = states.iter().enumerate().map(|(i, &s)| (s, i)).collect();
    let token = (!args.host.is_loopback()).then(|| {
        let bytes: [u8; 24] = rand::rng().random();
        bytes.iter().map(|b| format!("{b:02x}")).collect::<String>()
    });
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .max_blocking_threads(8)
        .build()
        .context("starting the server's runtime")?;
    runtime.block_on(async move {
        let addr = SocketAddr::new(args.host, args.port);
        let listener = tokio::net::TcpListener::bind(addr)
            .await
            .map_err(|e| crate::Usage(format!("--host {} --port {}: {e}", args.host, args.port)))?;
        let bound = listener.local_addr().context("the server's address")?;
        let n = states.len();
        let app = Arc::new(App {
            ds: Mutex::new(ds),
            dataset: path.display().to_string(),
            read_only,
            index,
            draw: args.draw.clone(),
            states,
            cookie: format!("mdqn_judge_{}", bound.port()),
            token,
            pictures: Mutex::new(VecDeque::new()),
        });
        let url = printed_url(bound, app.token.as_deref());
        println!(
            "serving {n} states of {} to judges at {url}\n(open it in a browser; Ctrl-C stops the server, every saved grade is already in the dataset)",
            path.display()
        );
        use std::io::Write as _;
        std::io::stdout().flush().ok();
        accept(listener, router(app)).await;
        Ok(())
    })
}

/// The URL to give the judges: on every address, this machine's name.
fn printed_url(bound: SocketAddr, token: Option<&str>) -> String {
    let host = if bound.ip().is_unspecified() {
        std::fs::read_to_string("/etc/hostname")
            .ok()
            .map(|h| h.trim().to_string())
            .filter(|h| !h.is_empty())
            .unwrap_or_else(|| "localhost".into())
    } else if bound.is_ipv6() {
        format!("[{}]", bound.ip())
    } else {
        bound.ip().to_string()
    };
    match token {
        Some(t) => format!("http://{host}:{}/?token={t}", bound.port()),
        None => format!("http://{host}:{}/", bound.port()),
    }
}

fn router(app: Arc<App>) -> Router {
    Router::new()
        .route("/", get(home))
        .route("/judge", get(judge))
        .route("/grade", post(grade))
        .route("/state/{episode}/{step}/{file}", get(picture))
        .route("/summary", get(summary))
        .route("/grades.csv", get(grades_csv))
        .fallback(|| async { Failure::not_found("no such page") })
        .layer(DefaultBodyLimit::max(MAX_BODY_BYTES))
        .layer(axum::middleware::from_fn_with_state(app.clone(), guard))
        .with_state(app)
}

/// Accepts connections, at most [`MAX_CONNECTIONS`] at once, each with a
/// bounded time to send a request's head and a bounded life.
async fn accept(listener: tokio::net::TcpListener, app: Router) {
    use hyper_util::rt::{TokioIo, TokioTimer};
    let slots = Arc::new(tokio::sync::Semaphore::new(MAX_CONNECTIONS));
    loop {
        let Ok(slot) = slots.clone().acquire_owned().await else {
            return;
        };
        let stream = match listener.accept().await {
            Ok((stream, _)) => stream,
            Err(e) => {
                // Out of file descriptors, say: wait for some to close.
                tracing::warn!("accepting a connection: {e}");
                tokio::time::sleep(Duration::from_millis(200)).await;
                continue;
            }
        };
        let service = hyper_util::service::TowerToHyperService::new(app.clone());
        tokio::spawn(async move {
            let _slot = slot;
            let mut builder = hyper::server::conn::http1::Builder::new();
            builder
                .timer(TokioTimer::new())
                .header_read_timeout(HEADER_TIMEOUT)
                .max_buf_size(64 * 1024);
            let conn = builder.serve_connection(TokioIo::new(stream), service);
            tokio::pin!(conn);
            tokio::select! {
                done = conn.as_mut() => {
                    if let Err(e) = done {
                        tracing::debug!("connection: {e}");
                    }
                }
                _ = tokio::time::sleep(CONNECTION_LIFETIME) => {
                    conn.as_mut().graceful_shutdown();
                    let _ = conn.await;
                }
            }
        });
    }
}

/// Equal, in a time that does not depend on where they differ.
fn same_secret(a: &str, b: &str) -> bool {
    a.len() == b.len() && a.bytes().zip(b.bytes()).fold(0, |d, (x, y)| d | (x ^ y)) == 0
}

/// The token off loopback, a form posted only from the server's own pages,
/// and headers that keep the pages (and the token) to themselves.
async fn guard(State(app): State<Arc<App>>, req: Request, next: Next) -> Response {
    let mut set_cookie = None;
    if let Some(token) = &app.token {
        let in_query = req
            .uri()
            .query()
            .map(|q| {
                form_urlencoded::parse(q.as_bytes())
                    .any(|(k, v)| k == "token" && same_secret(&v, token))
            })
            .unwrap_or(false);
        let in_cookie = req
            .headers()
            .get_all(header::COOKIE)
            .iter()
            .filter_map(|v| v.to_str().ok())
            .flat_map(|v| v.split(';'))
            .filter_map(|c| c.trim().split_once('='))
            .any(|(k, v)| k == app.cookie && same_secret(v, token));
        if !in_query && !in_cookie {
            tracing::warn!(
                "403: {} {} without the token",
                req.method(),
                req.uri().path()
            );
            return (
                StatusCode::FORBIDDEN,
                Html(pages::error_page(
                    "This server is open to the network and needs its token: open the URL it printed (…/?token=…).",
                )),
            )
                .into_response();
        }
        if in_query {
            set_cookie = Some(format!(
                "{}={token}; Path=/; HttpOnly; SameSite=Strict",
                app.cookie
            ));
        }
    }
    if req.method() == axum::http::Method::POST {
        let host = req
            .headers()
            .get(header::HOST)
            .and_then(|v| v.to_str().ok());
        let origin = req
            .headers()
            .get(header::ORIGIN)
            .and_then(|v| v.to_str().ok());
        if let (Some(origin), Some(host)) = (origin, host) {
            let from = origin.split_once("://").map_or(origin, |(_, rest)| rest);
            if from != host {
                return Failure::new(
                    StatusCode::FORBIDDEN,
                    format!("a grade sent from another site ({origin}) is refused"),
                )
                .into_response();
            }
        }
    }
    let mut resp = next.run(req).await;
    let h = resp.headers_mut();
    if let Some(c) = set_cookie.and_then(|c| HeaderValue::from_str(&c).ok()) {
        h.append(header::SET_COOKIE, c);
    }
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("same-origin"),
    );
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    resp
}

/// Runs `f` off the server's thread (SQLite, decoding, encoding).
async fn blocking(app: Arc<App>, f: impl FnOnce(&App) -> Answer + Send + 'static) -> Answer {
    tokio::task::spawn_blocking(move || f(&app))
        .await
        .unwrap_or_else(|e| Err(Failure::from(anyhow::anyhow!("the request failed: {e}"))))
}

/// A judge's name as typed, checked: letters, digits, spaces and `-_.'`,
/// at most [`MAX_NAME_CHARS`], not the simulator's.
fn judge_name(raw: &str) -> Result<String, String> {
    let name = raw.trim();
    if name.is_empty() {
        return Err("give your name to start".into());
    }
    if name.chars().count() > MAX_NAME_CHARS {
        return Err(format!(
            "a name of at most {MAX_NAME_CHARS} characters, please"
        ));
    }
    if let Some(c) = name
        .chars()
        .find(|c| !(c.is_alphanumeric() || " -_.'".contains(*c)))
    {
        return Err(format!(
            "{c:?} cannot be in a name: use letters, digits, spaces and - _ . '"
        ));
    }
    if name.eq_ignore_ascii_case(SIMULATOR) {
        return Err(format!(
            "\"{SIMULATOR}\" is the simulator's own judge: give your name"
        ));
    }
    Ok(name.to_string())
}

/// A judge's order of the `n` states: a permutation drawn from their name.
fn order_of(name: &str, n: usize) -> Vec<usize> {
    // FNV-1a of the name, mixed as every seed of mdqn is.
    let h = name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    });
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(mdqn_env::mix_seed(h, n as u64));
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut rng);
    order
}

/// A number of the URL or the form, as the page writes it.
fn number(text: &str, what: &str) -> Result<i64, Failure> {
    let ok = !text.is_empty() && text.len() <= 18 && text.bytes().all(|b| b.is_ascii_digit());
    ok.then(|| text.parse().ok())
        .flatten()
        .ok_or_else(|| Failure::bad(format!("{what} {:?} is not a number", clip(text))))
}

/// At most 40 characters of what a browser sent, for a message.
fn clip(text: &str) -> String {
    let mut out: String = text.chars().take(40).collect();
    if out.len() < text.len() {
        out.push('…');
    }
    out
}

impl App {
    fn n(&self) -> usize {
        self.states.len()
    }

    /// The served state of (episode, step) as the browser named it.
    fn state(&self, episode: &str, step: &str) -> Result<(i64, i64), Failure> {
        let key = (number(episode, "day")?, number(step, "step")?);
        if self.index.contains_key(&key) {
            Ok(key)
        } else {
            Err(Failure::not_found(format!(
                "day {}, step {} is not one of the {} states graded here",
                key.0,
                key.1,
                self.n()
            )))
        }
    }

    /// A judge's grades of the served states.
    fn grades_of(
        &self,
        ds: &Dataset,
        name: &str,
    ) -> Result<HashMap<(i64, i64), Judgement>, Failure> {
        Ok(ds
            .judgements()?
            .into_iter()
            .filter(|(e, s, j)| j.judge == name && self.index.contains_key(&(*e, *s)))
            .map(|(e, s, j)| ((e, s), j))
            .collect())
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Dataset> {
        self.ds.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The position (from 0) of the first state after `from` in `order`,
    /// wrapping round, that is not graded.
    fn next_ungraded(
        &self,
        order: &[usize],
        graded: &HashSet<(i64, i64)>,
        from: usize,
    ) -> Option<usize> {
        (0..order.len())
            .map(|i| (from + i) % order.len())
            .find(|&p| !graded.contains(&self.states[order[p]]))
    }

    /// The judging page of position `k` (from 1).
    #[allow(clippy::too_many_arguments)]
    fn judge_view(
        &self,
        ds: &Dataset,
        name: &str,
        k: usize,
        order: &[usize],
        mine: &HashMap<(i64, i64), Judgement>,
        sent: Option<(u8, &str)>,
        error: Option<&str>,
        status: StatusCode,
    ) -> Answer {
        let state = self.states[order[k - 1]];
        let has = |cam: Cam| -> Result<bool, Failure> {
            Ok(!ds.load_encoded(state.0, state.1, cam.name())?.is_empty())
        };
        let cameras = (has(Cam::Gray)?, has(Cam::Depth)?);
        let earlier = mine.get(&state);
        let (marked, note) = match sent {
            Some((m, note)) => (m, note.to_string()),
            None => earlier.map_or((0, String::new()), |j| (j.appropriate, j.note.clone())),
        };
        let error = error.or(self.read_only.as_deref());
        let page = pages::judge_page(&JudgeView {
            name,
            k,
            n: self.n(),
            graded: mine.len(),
            state,
            cameras,
            marked,
            note: &note,
            next: order.get(k).map(|&i| self.states[i]),
            error,
        });
        Ok((status, Html(page)).into_response())
    }
}

async fn home(State(app): State<Arc<App>>) -> Response {
    Html(pages::home(
        &app.dataset,
        app.n(),
        app.read_only.as_deref(),
        "",
    ))
    .into_response()
}

async fn judge(State(app): State<Arc<App>>, Query(q): Query<HashMap<String, String>>) -> Answer {
    blocking(app, move |app| {
        let raw = q.get("name").map(String::as_str).unwrap_or("");
        let name = match judge_name(raw) {
            Ok(n) => n,
            Err(m) => {
                tracing::warn!("400: name {:?}: {m}", clip(raw));
                let page = pages::home(&app.dataset, app.n(), Some(&m), raw);
                return Ok((StatusCode::BAD_REQUEST, Html(page)).into_response());
            }
        };
        let order = order_of(&name, app.n());
        let ds = app.lock();
        let mine = app.grades_of(&ds, &name)?;
        let k = match q.get("k") {
            None => {
                let graded: HashSet<(i64, i64)> = mine.keys().copied().collect();
                return Ok(match app.next_ungraded(&order, &graded, 0) {
                    Some(p) => Redirect::to(&judge_url(&name, p + 1)).into_response(),
                    None => Html(pages::done_page(&name, app.n())).into_response(),
                });
            }
            Some(k) => number(k, "position")
                .ok()
                .map(|k| k as usize)
                .filter(|k| (1..=app.n()).contains(k))
                .ok_or_else(|| {
                    Failure::bad(format!(
                        "position {:?}: the states are numbered 1 to {}",
                        clip(k),
                        app.n()
                    ))
                })?,
        };
        app.judge_view(&ds, &name, k, &order, &mine, None, None, StatusCode::OK)
    })
    .await
}

/// Stores one grade (its own transaction) and moves on to the judge's next
/// ungraded state.
async fn grade(State(app): State<Arc<App>>, body: Bytes) -> Answer {
    blocking(app, move |app| {
        let mut fields: HashMap<String, String> = HashMap::new();
        let mut actions: Vec<String> = Vec::new();
        for (k, v) in form_urlencoded::parse(&body) {
            if k == "action" {
                actions.push(v.into_owned());
            } else {
                fields.insert(k.into_owned(), v.into_owned());
            }
        }
        let field = |k: &str| fields.get(k).map(String::as_str).unwrap_or("");
        let name = judge_name(field("name")).map_err(Failure::bad)?;
        let state = app.state(field("episode"), field("step"))?;
        let order = order_of(&name, app.n());
        // The position the grade was given at; a wrong one is the state's own.
        let at = number(field("k"), "position")
            .ok()
            .map(|k| k as usize)
            .filter(|k| (1..=app.n()).contains(k) && app.states[order[k - 1]] == state)
            .unwrap_or_else(|| {
                1 + order
                    .iter()
                    .position(|&i| app.states[i] == state)
                    .expect("a served state")
            });
        let note: String = field("note")
            .chars()
            .filter(|c| !c.is_control())
            .take(MAX_NOTE_CHARS)
            .collect();
        let note = note.trim();
        let joined = actions.join("|");
        let problem = match parse_actions(&joined) {
            Err(m) => Some((StatusCode::BAD_REQUEST, m, 0)),
            Ok(None) => Some((
                StatusCode::BAD_REQUEST,
                "mark at least one action (W, L, H or S) before saving".to_string(),
                0,
            )),
            Ok(Some(m)) => app
                .read_only
                .as_ref()
                .map(|why| (StatusCode::SERVICE_UNAVAILABLE, why.clone(), m)),
        };
        let mut ds = app.lock();
        let (status, message, marked) = match problem {
            Some(p) => p,
            None => {
                let appropriate = parse_actions(&joined).ok().flatten().unwrap_or(0);
                let judgement = Judgement {
                    judge: name.clone(),
                    appropriate,
                    note: note.to_string(),
                };
                match ds.add_judgements(&[(state.0, state.1, judgement)]) {
                    Ok(_) => {
                        tracing::info!(
                            "{name} graded day {}, step {}: {}",
                            state.0,
                            state.1,
                            ActionSet(appropriate).letters()
                        );
                        let mine = app.grades_of(&ds, &name)?;
                        let graded: HashSet<(i64, i64)> = mine.keys().copied().collect();
                        return Ok(match app.next_ungraded(&order, &graded, at % app.n()) {
                            Some(p) => Redirect::to(&judge_url(&name, p + 1)).into_response(),
                            None => Html(pages::done_page(&name, app.n())).into_response(),
                        });
                    }
                    Err(e) => (
                        StatusCode::SERVICE_UNAVAILABLE,
                        format!("{e}: your grade was not saved (Enter tries again)"),
                        appropriate,
                    ),
                }
            }
        };
        tracing::warn!(
            "{}: {name}'s grade of day {}, step {}: {message}",
            status.as_u16(),
            state.0,
            state.1
        );
        let mine = app.grades_of(&ds, &name)?;
        app.judge_view(
            &ds,
            &name,
            at,
            &order,
            &mine,
            Some((marked, note)),
            Some(&message),
            status,
        )
    })
    .await
}

/// A state's picture, made from its frames in the dataset.
async fn picture(
    State(app): State<Arc<App>>,
    UrlPath((episode, step, file)): UrlPath<(String, String, String)>,
) -> Answer {
    blocking(app, move |app| {
        let state = app.state(&episode, &step)?;
        let (cam, picture) = media::parse_file(&file)
            .ok_or_else(|| Failure::not_found(format!("no picture named {:?}", clip(&file))))?;
        let key = (state, cam, picture);
        let cached = {
            let cache = app.pictures.lock().unwrap_or_else(|p| p.into_inner());
            cache
                .iter()
                .find(|(k, _)| *k == key)
                .map(|(_, v)| v.clone())
        };
        let bytes = match cached {
            Some(b) => b,
            None => {
                let frames = app.lock().load_frames(state.0, state.1, cam.name())?;
                if frames.is_empty() {
                    return Err(Failure::not_found(format!(
                        "day {}, step {} has no {} frames",
                        state.0,
                        state.1,
                        cam.name()
                    )));
                }
                let bytes = Arc::new(media::render(cam, picture, &frames).map_err(|e| {
                    Failure::from(anyhow::anyhow!(
                        "day {}, step {}, {} frames: {e}",
                        state.0,
                        state.1,
                        cam.name()
                    ))
                })?);
                let mut cache = app.pictures.lock().unwrap_or_else(|p| p.into_inner());
                cache.push_front((key, bytes.clone()));
                cache.truncate(PICTURE_CACHE);
                bytes
            }
        };
        let kind = match picture {
            Picture::Animation => "image/gif",
            Picture::Strip => "image/png",
        };
        Ok((
            [
                (header::CONTENT_TYPE, kind),
                (header::CACHE_CONTROL, "private, max-age=86400, immutable"),
            ],
            bytes.as_ref().clone(),
        )
            .into_response())
    })
    .await
}

async fn summary(State(app): State<Arc<App>>) -> Answer {
    blocking(app, |app| {
        let judgements = app.lock().judgements()?;
        let s = stats::summarise(&app.states, &judgements);
        Ok(Html(pages::summary_page(&app.dataset, &app.draw, &s)).into_response())
    })
    .await
}

/// A CSV field, quoted where it needs to be.
fn csv_field(text: &str) -> String {
    if text.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_string()
    }
}

/// The people's grades of the served states: `episode,step,judge,actions,note`,
/// the actions as `mdqn dataset judge` reads them (`wave|look`); with
/// `?judge=NAME`, one judge's in the format of `mdqn dataset judge`
/// (`episode,step,actions,note`).
async fn grades_csv(
    State(app): State<Arc<App>>,
    Query(q): Query<HashMap<String, String>>,
) -> Answer {
    blocking(app, move |app| {
        let one = match q.get("judge") {
            Some(raw) => Some(judge_name(raw).map_err(Failure::bad)?),
            None => None,
        };
        let mut csv = match one {
            Some(_) => format!("{GRADES_HEADER}\n"),
            None => String::from("episode,step,judge,actions,note\n"),
        };
        for (e, s, j) in app.lock().judgements()? {
            if j.judge == SIMULATOR || !app.index.contains_key(&(e, s)) {
                continue;
            }
            let actions: Vec<&str> = Action::ALL
                .iter()
                .filter(|a| j.appropriate & (1 << a.index()) != 0)
                .map(|a| a.name())
                .collect();
            let actions = actions.join("|");
            match &one {
                // `mdqn dataset judge` reads all after the third comma as
                // the note.
                Some(name) if *name == j.judge => {
                    csv.push_str(&format!("{e},{s},{actions},{}\n", j.note))
                }
                Some(_) => {}
                None => csv.push_str(&format!(
                    "{e},{s},{},{actions},{}\n",
                    csv_field(&j.judge),
                    csv_field(&j.note)
                )),
            }
        }
        Ok((
            [
                (header::CONTENT_TYPE, "text/csv; charset=utf-8"),
                (
                    header::CONTENT_DISPOSITION,
                    "attachment; filename=\"grades.csv\"",
                ),
            ],
            csv,
        )
            .into_response())
    })
    .await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_checked() {
        assert_eq!(judge_name("  Ann Lee ").unwrap(), "Ann Lee");
        assert_eq!(judge_name("Zoë O'Neil-2").unwrap(), "Zoë O'Neil-2");
        for bad in [
            "",
            "   ",
            "a/b",
            "../etc",
            "<b>",
            "simulator",
            "Simulator",
            "a\nb",
        ] {
            assert!(judge_name(bad).is_err(), "{bad:?}");
        }
        assert!(judge_name(&"x".repeat(MAX_NAME_CHARS + 1)).is_err());
    }

    #[test]
    fn each_judge_has_an_order_of_their_own() {
        let a = order_of("ann", 50);
        assert_eq!(a, order_of("ann", 50), "the same name, the same order");
        assert_ne!(a, order_of("bob", 50));
        let mut sorted = a.clone();
        sorted.sort();
        assert_eq!(sorted, (0..50).collect::<Vec<_>>());
    }

    #[test]
    fn numbers_from_the_browser_are_digits_only() {
        assert_eq!(number("42", "step").unwrap(), 42);
        for bad in [
            "",
            "-1",
            "+1",
            "1e3",
            "0x10",
            " 1",
            "1;",
            "..",
            "99999999999999999999",
        ] {
            assert!(number(bad, "step").is_err(), "{bad:?}");
        }
    }

    #[test]
    fn csv_fields_are_quoted_where_needed() {
        assert_eq!(csv_field("plain"), "plain");
        assert_eq!(csv_field("a, \"b\""), "\"a, \"\"b\"\"\"");
    }
}
