//! The server's pages, rendered as HTML on the server: the name form, the
//! judging page (one state at a time), the summary. A little plain
//! JavaScript gives the judging page its keys; everything also works with
//! the mouse alone.

use std::fmt::Write as _;

use mdqn_env::{Action, ActionSet};

use super::media::{file_name, Cam, Picture};
use super::stats::{Kappa, Summary};
use crate::judge::Draw;

/// `text` with `&`, `<`, `>`, `"` and `'` escaped, for HTML text and
/// attribute values alike.
pub fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// `text` percent-encoded for a URL's query.
pub fn query_value(text: &str) -> String {
    form_urlencoded::byte_serialize(text.as_bytes()).collect()
}

/// The judging page of position `k` (from 1) of `name`'s order.
pub fn judge_url(name: &str, k: usize) -> String {
    format!("/judge?name={}&k={k}", query_value(name))
}

/// The URL of a state's picture.
pub fn picture_url(state: (i64, i64), cam: Cam, picture: Picture) -> String {
    format!("/state/{}/{}/{}", state.0, state.1, file_name(cam, picture))
}

const STYLE: &str = r#"
:root { --ink: #1d2330; --muted: #5b6475; --line: #d8dce4; --accent: #1f5fd1; --bad: #b42318; }
* { box-sizing: border-box; }
body { margin: 0; font: 16px/1.45 system-ui, -apple-system, "Segoe UI", sans-serif; color: var(--ink); background: #f6f7f9; }
header { display: flex; gap: 1.5em; align-items: baseline; padding: .6em 1.2em; background: #fff; border-bottom: 1px solid var(--line); }
header b { font-size: 1.05em; }
a { color: var(--accent); }
main { max-width: 1100px; margin: 0 auto; padding: 1em 1.2em 2em; }
h1 { font-size: 1.35em; margin: .2em 0 .6em; }
h2 { font-size: 1.1em; margin: 1.4em 0 .5em; }
.muted { color: var(--muted); }
.error { background: #fdecea; color: var(--bad); border: 1px solid #f5c2bc; padding: .6em .9em; border-radius: 6px; margin: .6em 0; }
.progress { display: flex; align-items: center; gap: .8em; margin: .2em 0 .8em; }
.progress progress { flex: 1; height: 1em; accent-color: var(--accent); }
.stage { display: grid; grid-template-columns: 1fr 1fr 17em; gap: .7em .9em; align-items: start; }
.stage form.grade { grid-column: 3; grid-row: 1 / span 3; }
.stage .strip { grid-column: 1 / span 2; }
figure { margin: 0; background: #fff; border: 1px solid var(--line); border-radius: 6px; padding: .45em; }
figure img { display: block; width: 100%; height: auto; background: #000; }
figcaption { font-size: .82em; color: var(--muted); margin-top: .25em; }
.none { display: flex; align-items: center; justify-content: center; aspect-ratio: 4 / 3; background: #eceef2; color: var(--muted); }
.strip .none { aspect-ratio: auto; height: 4em; }
form.grade { background: #fff; border: 1px solid var(--line); border-radius: 6px; padding: .7em .8em; }
fieldset { border: 0; padding: 0; margin: 0; }
legend { font-weight: 600; margin-bottom: .5em; line-height: 1.3; }
.toggles { display: grid; gap: .45em; }
.toggle { position: relative; cursor: pointer; }
.toggle input { position: absolute; opacity: 0; }
.toggle span { display: block; padding: .5em .8em; border: 2px solid var(--line); border-radius: 8px; background: #fff; }
.toggle input:checked + span { background: var(--accent); border-color: var(--accent); color: #fff; }
.toggle input:focus-visible + span { outline: 3px solid #9ec0ff; }
kbd { font: 600 .85em ui-monospace, monospace; border: 1px solid currentColor; border-radius: 4px; padding: 0 .35em; margin-right: .4em; }
form.grade input[type=text] { width: 100%; margin-top: .7em; padding: .45em .6em; border: 1px solid var(--line); border-radius: 6px; font: inherit; }
.row { display: flex; gap: .8em; align-items: center; justify-content: space-between; margin-top: .7em; flex-wrap: wrap; }
button { font: inherit; padding: .5em 1em; border: 0; border-radius: 6px; background: var(--accent); color: #fff; cursor: pointer; }
a.back { color: var(--accent); }
.keys { font-size: .8em; color: var(--muted); margin: .7em 0 0; line-height: 1.7; }
table { border-collapse: collapse; background: #fff; }
th, td { border: 1px solid var(--line); padding: .3em .7em; text-align: left; }
td.num, th.num { text-align: right; font-variant-numeric: tabular-nums; }
.name { display: flex; gap: .6em; margin: 1em 0; }
.name input { padding: .5em .7em; font: inherit; border: 1px solid var(--line); border-radius: 6px; min-width: 16em; }
"#;

/// A whole page.
pub fn layout(title: &str, header: &str, body: &str) -> String {
    format!(
        "<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><meta name=\"viewport\" content=\"width=device-width, initial-scale=1\"><title>{}</title><style>{STYLE}</style></head>\n<body><header><b>mdqn judge</b>{header}</header>\n<main>{body}</main></body></html>\n",
        escape(title)
    )
}

fn error_box(error: Option<&str>) -> String {
    error
        .map(|e| {
            format!(
                "<p class=\"error\" id=\"error\" role=\"alert\">{}</p>",
                escape(e)
            )
        })
        .unwrap_or_default()
}

/// A page that only says what went wrong.
pub fn error_page(message: &str) -> String {
    layout(
        "mdqn judge: error",
        "<a href=\"/\">start</a><a href=\"/summary\">summary</a>",
        &error_box(Some(message)),
    )
}

/// The first page: the judge gives their name.
pub fn home(dataset: &str, states: usize, error: Option<&str>, name: &str) -> String {
    let body = format!(
        "<h1>Grading {states} states of {}</h1>\
         {}\
         <p>Each state is what a greeting robot's two cameras saw: eight grey frames and eight depth frames, playing and side by side. \
         Mark every action that would be appropriate for the robot at that moment — <b>wait</b>, <b>look</b> towards a person, <b>wave</b>, or offer a <b>handshake</b> — then save and go on. \
         What the robot actually did is not shown.</p>\
         <form class=\"name\" method=\"get\" action=\"/judge\"><input id=\"name\" name=\"name\" required maxlength=\"{}\" placeholder=\"your name\" value=\"{}\" autofocus><button id=\"start\" type=\"submit\">Start or resume</button></form>\
         <p class=\"muted\">Each judge sees the states in an order of their own. Coming back under the same name resumes where you stopped; everything saved is kept.</p>",
        escape(dataset),
        error_box(error),
        super::MAX_NAME_CHARS,
        escape(name),
    );
    layout("mdqn judge", "<a href=\"/summary\">summary</a>", &body)
}

/// What the judging page shows.
pub struct JudgeView<'a> {
    /// The judge.
    pub name: &'a str,
    /// Position in their order, from 1.
    pub k: usize,
    /// States in all.
    pub n: usize,
    /// States they have graded.
    pub graded: usize,
    /// The state: (episode, step).
    pub state: (i64, i64),
    /// Which cameras it has frames of: (grey, depth).
    pub cameras: (bool, bool),
    /// The actions marked (their earlier grade, or what they sent).
    pub marked: u8,
    /// The note.
    pub note: &'a str,
    /// The next state in their order, whose pictures the browser may fetch
    /// ahead.
    pub next: Option<(i64, i64)>,
    /// What went wrong with what they sent.
    pub error: Option<&'a str>,
}

fn camera_figure(v: &JudgeView, cam: Cam, present: bool, picture: Picture) -> String {
    let what = match cam {
        Cam::Gray => "grey camera",
        Cam::Depth => "depth camera",
    };
    let class = match picture {
        Picture::Animation => "anim",
        Picture::Strip => "strip",
    };
    if !present {
        return format!(
            "<figure class=\"{class}\"><div class=\"none\">no {} frames</div><figcaption>{what}</figcaption></figure>",
            cam.name()
        );
    }
    let (id, caption, alt) = match picture {
        Picture::Animation => (
            format!("anim-{}", cam.name()),
            match cam {
                Cam::Gray => format!("{what}, the eight frames playing"),
                Cam::Depth => format!("{what}, playing (red near, blue far)"),
            },
            format!("{what}, eight frames playing"),
        ),
        Picture::Strip => (
            format!("strip-{}", cam.name()),
            match cam {
                Cam::Gray => format!("{what}, frames 1 to 8"),
                Cam::Depth => format!("{what}, frames 1 to 8 (black: no reading)"),
            },
            format!("{what}, frames 1 to 8 side by side"),
        ),
    };
    format!(
        "<figure class=\"{class}\"><img id=\"{id}\" src=\"{}\" alt=\"{}\"><figcaption>{}</figcaption></figure>",
        picture_url(v.state, cam, picture),
        escape(&alt),
        escape(&caption)
    )
}

const KEYS_SCRIPT: &str = r#"
(function () {
  var form = document.getElementById('grade');
  var keys = { w: 'wait', l: 'look', h: 'wave', s: 'handshake' };
  document.addEventListener('keydown', function (e) {
    if (e.ctrlKey || e.metaKey || e.altKey || e.isComposing) return;
    if (e.key === 'Enter') { e.preventDefault(); form.requestSubmit(); return; }
    if (e.target && e.target.id === 'note') return;
    var action = keys[e.key.toLowerCase()];
    if (action) {
      e.preventDefault();
      var box = document.getElementById('a-' + action);
      box.checked = !box.checked;
      return;
    }
    if (e.key === 'Backspace') {
      var back = document.getElementById('back');
      if (back) { e.preventDefault(); window.location.href = back.href; }
    }
  });
})();
"#;

/// One state to grade.
pub fn judge_page(v: &JudgeView) -> String {
    let mut toggles = String::new();
    for a in Action::ALL {
        let checked = if v.marked & (1 << a.index()) != 0 {
            " checked"
        } else {
            ""
        };
        let _ = write!(
            toggles,
            "<label class=\"toggle\"><input type=\"checkbox\" name=\"action\" value=\"{n}\" id=\"a-{n}\"{checked}><span><kbd>{}</kbd>{n}</span></label>",
            a.letter(),
            n = a.name()
        );
    }
    let back = if v.k > 1 {
        format!(
            "<a class=\"back\" id=\"back\" href=\"{}\">back</a>",
            escape(&judge_url(v.name, v.k - 1))
        )
    } else {
        String::new()
    };
    let prefetch: String = v
        .next
        .map(|next| {
            [Cam::Gray, Cam::Depth]
                .iter()
                .flat_map(|&c| [(c, Picture::Animation), (c, Picture::Strip)])
                .map(|(c, p)| {
                    format!(
                        "<link rel=\"prefetch\" href=\"{}\">",
                        picture_url(next, c, p)
                    )
                })
                .collect()
        })
        .unwrap_or_default();
    let body = format!(
        "{prefetch}\
         <div class=\"progress\"><span id=\"position\">state {k} of {n}</span><progress id=\"progress\" value=\"{done}\" max=\"{n}\"></progress><span class=\"muted\" id=\"graded\">{graded} graded</span></div>\
         {error}\
         <section class=\"stage\">{ga}{da}\
         <form class=\"grade\" id=\"grade\" method=\"post\" action=\"/grade\">\
         <input type=\"hidden\" name=\"name\" value=\"{name}\"><input type=\"hidden\" name=\"k\" value=\"{k}\">\
         <input type=\"hidden\" name=\"episode\" value=\"{e}\"><input type=\"hidden\" name=\"step\" value=\"{s}\">\
         <fieldset><legend>Which actions would suit a robot greeting people here? Mark every one you would accept.</legend>\
         <div class=\"toggles\">{toggles}</div></fieldset>\
         <input type=\"text\" id=\"note\" name=\"note\" maxlength=\"{max_note}\" placeholder=\"note (optional)\" value=\"{note}\" autocomplete=\"off\">\
         <div class=\"row\"><button type=\"submit\" id=\"save\">save, next</button>{back}</div>\
         <p class=\"keys\"><kbd>W</kbd><kbd>L</kbd><kbd>H</kbd><kbd>S</kbd>toggle<br><kbd>Enter</kbd>save and go on<br><kbd>Backspace</kbd>back</p>\
         </form>{gs}{ds}</section><script>{KEYS_SCRIPT}</script>",
        k = v.k,
        n = v.n,
        done = v.k - 1,
        graded = v.graded,
        error = error_box(v.error),
        ga = camera_figure(v, Cam::Gray, v.cameras.0, Picture::Animation),
        da = camera_figure(v, Cam::Depth, v.cameras.1, Picture::Animation),
        gs = camera_figure(v, Cam::Gray, v.cameras.0, Picture::Strip),
        ds = camera_figure(v, Cam::Depth, v.cameras.1, Picture::Strip),
        name = escape(v.name),
        e = v.state.0,
        s = v.state.1,
        max_note = super::MAX_NOTE_CHARS,
        note = escape(v.note),
    );
    layout(
        &format!("state {} of {} · mdqn judge", v.k, v.n),
        &format!(
            "<span>judge: <b id=\"judge\">{}</b></span><a href=\"/\">not you?</a><a href=\"/summary\">summary</a>",
            escape(v.name)
        ),
        &body,
    )
}

/// A judge has graded every state.
pub fn done_page(name: &str, n: usize) -> String {
    let body = format!(
        "<h1 id=\"done\">Thank you, {}: all {n} states are graded.</h1>\
         <p><a class=\"back\" id=\"back\" href=\"{}\">go back to the last state</a> to change a grade, or see the <a href=\"/summary\">summary</a>.</p>",
        escape(name),
        escape(&judge_url(name, n))
    );
    layout(
        "done · mdqn judge",
        "<a href=\"/\">start</a><a href=\"/summary\">summary</a>",
        &body,
    )
}

fn kappa_cell(id: &str, k: &Option<Kappa>) -> String {
    match k {
        None => format!("<td class=\"num\" id=\"{id}\">—</td><td class=\"muted\">no state graded by two people yet</td>"),
        Some(Kappa {
            kappa: None,
            observed,
            subjects,
            ..
        }) => format!(
            "<td class=\"num\" id=\"{id}\">—</td><td class=\"muted\">undefined: every grade the same (P̄ = {observed:.3}, {subjects} states)</td>"
        ),
        Some(Kappa {
            kappa: Some(kappa),
            observed,
            chance,
            subjects,
        }) => format!(
            "<td class=\"num\" id=\"{id}\">{kappa:.3}</td><td class=\"muted\">P̄ = {observed:.3}, P̄e = {chance:.3}, {subjects} states</td>"
        ),
    }
}

fn letters(mask: Option<u8>) -> String {
    match mask {
        None => "—".into(),
        Some(0) => "none shared".into(),
        Some(m) => ActionSet(m).letters(),
    }
}

/// The summary of the grades.
pub fn summary_page(dataset: &str, draw: &Draw, s: &Summary) -> String {
    let n = s.rows.len();
    let d = escape(dataset);
    let mut body = format!(
        "<h1>Summary: {n} states of {d}</h1><p class=\"muted\">The states were drawn with seed {seed} (<code>mdqn dataset sheet {d} --states {states} --seed {seed}</code> draws the same). \
         The grades are in the dataset's <code>judgements</code> table, where <code>mdqn eval --checkpoint CKPT --test {d}</code> scores a network against them \
         (it counts every judge of a state, the simulator too where the dataset has its judgement). \
         <a id=\"csv\" href=\"/grades.csv\">Download the grades (CSV)</a>.</p>",
        seed = draw.seed,
        states = draw.states,
    );
    body.push_str("<h2>Judges</h2>");
    if s.people.is_empty() {
        body.push_str("<p id=\"nobody\">Nobody has graded a state yet.</p>");
    } else {
        body.push_str(
            "<table id=\"judges\"><tr><th>judge</th><th class=\"num\">states graded</th></tr>",
        );
        for (name, k) in &s.people {
            let _ = write!(
                body,
                "<tr><td>{}</td><td class=\"num\">{k} of {n}</td></tr>",
                escape(name)
            );
        }
        body.push_str("</table>");
    }
    body.push_str("<h2>States by the number of people who graded them</h2><table id=\"by-people\"><tr><th class=\"num\">people</th><th class=\"num\">states</th></tr>");
    for (k, c) in s.by_people.iter().enumerate() {
        let _ = write!(
            body,
            "<tr><td class=\"num\">{k}</td><td class=\"num\" id=\"by-people-{k}\">{c}</td></tr>"
        );
    }
    body.push_str("</table>");
    body.push_str(
        "<h2>Agreement between the people (Fleiss' κ)</h2>\
         <p class=\"muted\">Over the states graded by at least two people; 1 is complete agreement, 0 what chance alone would give.</p>\
         <table id=\"kappa\"><tr><th>what is compared</th><th class=\"num\">κ</th><th>from</th></tr>",
    );
    let _ = write!(
        body,
        "<tr><td>the whole set of appropriate actions (15 possible sets)</td>{}</tr>",
        kappa_cell("kappa-set", &s.kappa_set)
    );
    for a in Action::ALL {
        let _ = write!(
            body,
            "<tr><td>{} alone (appropriate or not)</td>{}</tr>",
            a.name(),
            kappa_cell(&format!("kappa-{}", a.name()), &s.kappa_action[a.index()])
        );
    }
    body.push_str("</table><h2>The simulator's judge beside the people</h2>");
    let a = &s.simulator;
    if a.states == 0 {
        body.push_str("<p id=\"simulator\">No graded state has the simulator's judgement (only datasets recorded in the simulator have one).</p>");
    } else {
        let pct = |k: usize| 100.0 * k as f64 / a.states as f64;
        let _ = write!(
            body,
            "<p id=\"simulator\">Of {} states graded by people and judged by the simulator, the simulator's actions lie inside the people's majority in <b id=\"sim-inside\">{}</b> ({:.1} %), and the handshake is appropriate for both or for neither in <b id=\"sim-handshake\">{}</b> ({:.1} %).</p>",
            a.states,
            a.inside,
            pct(a.inside),
            a.same_handshake,
            pct(a.same_handshake)
        );
    }
    body.push_str(
        "<h2>Each state</h2><p class=\"muted\">The majority: the actions at least half of the people who graded the state found appropriate \
         (W wait, L look, H wave, S handshake).</p>\
         <table id=\"states\"><tr><th>state</th><th class=\"num\">people</th><th>majority</th><th>simulator</th></tr>",
    );
    for r in &s.rows {
        let _ = write!(
            body,
            "<tr><td>day {}, step {}</td><td class=\"num\">{}</td><td>{}</td><td>{}</td></tr>",
            r.episode,
            r.step,
            r.people,
            letters(r.majority),
            letters(r.simulator)
        );
    }
    body.push_str("</table>");
    layout(
        "summary · mdqn judge",
        "<a href=\"/\">start</a><a href=\"/grades.csv\">grades.csv</a>",
        &body,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escaping_leaves_no_markup() {
        assert_eq!(
            escape("<script>alert('x') & \"y\"</script>"),
            "&lt;script&gt;alert(&#39;x&#39;) &amp; &quot;y&quot;&lt;/script&gt;"
        );
        assert_eq!(
            judge_url("Ann Lee&k=3", 2),
            "/judge?name=Ann+Lee%26k%3D3&k=2"
        );
    }
}
