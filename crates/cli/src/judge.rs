//! Human judges grading a dataset's states, as the paper's three judges did:
//! `mdqn dataset sheet` draws a sample of states into a grading sheet (the
//! first and last frame of each camera, without what the robot did, so the
//! grade is blind) with a CSV to fill in; `mdqn dataset judge` stores the
//! filled-in CSV as one judge's judgements. `mdqn eval --test DATASET` then
//! scores a network against the judges.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use mdqn_data::replay::StoredStep;
use mdqn_data::{Dataset, Judgement};
use mdqn_env::Action;
use mdqn_frames::DepthRange;
use rand::seq::SliceRandom;
use rand::SeedableRng;

/// Header of a grades file.
pub const GRADES_HEADER: &str = "episode,step,actions,note";

/// Which of a dataset's states people judge: `states` steps drawn at random
/// by `seed`, the same for a grading sheet (`mdqn dataset sheet`) and the
/// judging server (`mdqn judge serve`), so that both show the same states.
#[derive(clap::Args, Clone, Debug)]
pub struct Draw {
    /// States to draw (the paper's test set had 560).
    #[arg(long, default_value_t = 560)]
    pub states: usize,
    /// Seed of the draw.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

impl Draw {
    /// The drawn (episode, step) pairs, in order; all steps when the
    /// dataset has no more than `states`.
    pub fn states_of(&self, ds: &Dataset) -> Result<Vec<(i64, i64)>> {
        if self.states == 0 {
            return Err(crate::Usage("--states 0: draw at least one state".into()).into());
        }
        let mut steps: Vec<(i64, i64)> = Vec::new();
        for e in ds.episodes()? {
            steps.extend(ds.steps_of(e.id)?.into_iter().map(|s| (e.id, s)));
        }
        if steps.is_empty() {
            refuse!("{} has no steps to judge", ds.path().display());
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(self.seed);
        steps.shuffle(&mut rng);
        steps.truncate(self.states);
        steps.sort();
        Ok(steps)
    }
}

/// Writes a grading sheet of `states` steps drawn at random (by `seed`) into
/// `out`: `sheet.md`, its pictures, and `grades.csv` with one row per state
/// and the `actions` column left empty.
pub fn sheet(dataset: &Path, out: &Path, draw: &Draw) -> Result<()> {
    // (A judge's grades.csv there would be lost.)
    crate::new_or_empty_dir(out, "mdqn dataset sheet")?;
    let ds = Dataset::open_read_only(dataset)?;
    let steps = draw.states_of(&ds)?;
    let pictures = out.join("states");
    std::fs::create_dir_all(&pictures)
        .with_context(|| format!("creating {}", pictures.display()))?;
    let mut md = format!(
        "# Grading sheet: {} states of {}\n\nFor each state, which of **wait**, **look**, **wave** and **handshake** would be appropriate for a robot greeting people? Name every action you would accept in the `actions` column of `grades.csv` (separated by `|`, e.g. `wave|look`), with a note if you like, then store your grades with\n\n    mdqn dataset judge {} --judge YOUR_NAME --grades grades.csv\n\nWhat the robot did is not shown. Each row: the first and the last of the state's eight frames, grey and depth (in depth, near is dark and far is bright; black is no reading).\n\n| state | grey, first | grey, last | depth, first | depth, last |\n|---|---|---|---|---|\n",
        steps.len(),
        dataset.display(),
        dataset.display()
    );
    let mut csv = format!("{GRADES_HEADER}\n");
    let range = DepthRange::default();
    for &(e, s) in &steps {
        let rec = ds.load_step(e, s)?;
        let st = StoredStep::from_frames(e, &rec.gray, &rec.depth, rec.action, 0.0, false, &range);
        write!(md, "| day {e}, step {s} |")?;
        for (cam, px) in [("grey", &st.gray), ("depth", &st.depth)] {
            match px {
                Some(px) => {
                    let stem = format!("{e}_{s}_{cam}");
                    for name in crate::report::write_first_and_last(&pictures, &stem, px)? {
                        write!(md, " ![](states/{name}) |")?;
                    }
                }
                None => write!(md, " (no {cam} camera) | (no {cam} camera) |")?,
            }
        }
        md.push('\n');
        writeln!(csv, "{e},{s},,")?;
    }
    for (name, text) in [("sheet.md", &md), ("grades.csv", &csv)] {
        let p = out.join(name);
        std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
    }
    println!(
        "wrote a sheet of {} states to grade: {} (fill in {})",
        steps.len(),
        out.join("sheet.md").display(),
        out.join("grades.csv").display()
    );
    Ok(())
}

/// Actions named as `wave|look` (also separated by spaces, `;` or `+`) as a
/// bit mask; `None` when the field is empty (not graded yet).
pub fn parse_actions(field: &str) -> Result<Option<u8>, String> {
    let mut mask = 0u8;
    for name in field
        .split(['|', ' ', ';', '+'])
        .map(str::trim)
        .filter(|n| !n.is_empty())
    {
        let a = Action::ALL
            .iter()
            .find(|a| a.name().eq_ignore_ascii_case(name))
            .ok_or_else(|| {
                format!("{name:?} is not an action; use wait, look, wave or handshake")
            })?;
        mask |= 1 << a.index();
    }
    Ok((mask != 0).then_some(mask))
}

/// A judgement of (episode, step).
type Graded = (i64, i64, Judgement);

/// Reads a grades file: the judgement of each graded row, and how many rows
/// were left ungraded.
pub fn read_grades(path: &Path, judge: &str) -> Result<(Vec<Graded>, usize)> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut out = Vec::new();
    let mut ungraded = 0;
    let mut rows: std::collections::BTreeMap<(i64, i64), usize> = Default::default();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || (i == 0 && line.starts_with("episode")) {
            continue;
        }
        let at = || format!("{}:{}", path.display(), i + 1);
        let f: Vec<&str> = line.splitn(4, ',').collect();
        if f.len() < 3 {
            refuse!("{}: expected {GRADES_HEADER}, found {line:?}", at());
        }
        let num = |v: &str, what: &str| {
            v.trim()
                .parse::<i64>()
                .map_err(|_| crate::Usage(format!("{}: {what} {v:?} is not a number", at())))
        };
        let (e, s) = (num(f[0], "episode")?, num(f[1], "step")?);
        if let Some(first) = rows.insert((e, s), i + 1) {
            refuse!(
                "{}: day {e}, step {s} is graded again (first on line {first}); keep one row per state",
                at()
            );
        }
        match parse_actions(f[2]).map_err(|m| crate::Usage(format!("{}: {m}", at())))? {
            None => ungraded += 1,
            Some(appropriate) => out.push((
                e,
                s,
                Judgement {
                    judge: judge.to_string(),
                    appropriate,
                    note: f
                        .get(3)
                        .map(|n| n.trim().trim_matches('"').to_string())
                        .unwrap_or_default(),
                },
            )),
        }
    }
    Ok((out, ungraded))
}

/// Stores a judge's grades in the dataset (all or none).
pub fn judge(dataset: &Path, judge: &str, grades: &Path) -> Result<()> {
    if judge.trim().is_empty() || judge == SIMULATOR {
        refuse!("--judge: give the judge's own name (\"simulator\" is the simulator's)");
    }
    let (judged, ungraded) = read_grades(grades, judge)?;
    let mut ds = Dataset::open(dataset)?;
    let changed = ds.add_judgements(&judged)?;
    println!(
        "{}: stored {} judgements by {judge} from {}{}{}",
        dataset.display(),
        judged.len(),
        grades.display(),
        if ungraded > 0 {
            format!(" ({ungraded} rows not graded yet)")
        } else {
            String::new()
        },
        if changed > 0 {
            format!("; {changed} of them replace {judge}'s earlier, different grades")
        } else {
            String::new()
        }
    );
    Ok(())
}

/// How far the simulator's judge agrees with the people's, over the states
/// that both judged.
#[derive(Debug, Default, PartialEq)]
pub struct SimulatorAgreement {
    /// States judged by the simulator and by at least one person.
    pub states: usize,
    /// Of them, those where the simulator's actions lie inside the people's
    /// majority set.
    pub inside: usize,
    /// Of them, those where the handshake is appropriate for both or neither.
    pub same_handshake: usize,
    /// The people, in the order first met.
    pub people: Vec<String>,
    /// By the simulator's reason: (agreeing, states).
    pub by_reason: BTreeMap<String, (usize, usize)>,
    /// Where they differ: (episode, step, the simulator's judgement, the
    /// people's majority set).
    pub apart: Vec<(i64, i64, Judgement, u8)>,
}

impl SimulatorAgreement {
    /// Compares the judge `simulator` with the other judges of each step.
    pub fn of<'a>(by_step: impl IntoIterator<Item = ((i64, i64), &'a [Judgement])>) -> Self {
        let hs = 1u8 << Action::Handshake.index();
        let mut out = SimulatorAgreement::default();
        for ((e, s), js) in by_step {
            let Some(sim) = js.iter().find(|j| j.judge == SIMULATOR) else {
                continue;
            };
            let humans: Vec<&Judgement> = js.iter().filter(|j| j.judge != SIMULATOR).collect();
            if humans.is_empty() {
                continue;
            }
            for h in &humans {
                if !out.people.contains(&h.judge) {
                    out.people.push(h.judge.clone());
                }
            }
            let m = Judgement::majority(humans.iter().copied());
            let ok = sim.appropriate & !m == 0;
            out.states += 1;
            out.inside += ok as usize;
            out.same_handshake += ((sim.appropriate & hs) == (m & hs)) as usize;
            let r = out.by_reason.entry(sim.note.clone()).or_default();
            r.0 += ok as usize;
            r.1 += 1;
            if !ok {
                out.apart.push((e, s, sim.clone(), m));
            }
        }
        out
    }
}

/// The judge name under which the simulator records its ground truth.
pub const SIMULATOR: &str = mdqn_data::SIMULATOR_JUDGE;

/// Prints how far the simulator's judge agrees with the people's.
pub fn agreement(dataset: &Path) -> Result<()> {
    let ds = Dataset::open_read_only(dataset)?;
    let mut by_step: BTreeMap<(i64, i64), Vec<Judgement>> = BTreeMap::new();
    for (e, s, j) in ds.judgements()? {
        by_step.entry((e, s)).or_default().push(j);
    }
    let letters = |m: u8| mdqn_env::ActionSet(m).letters();
    let a = SimulatorAgreement::of(by_step.iter().map(|(k, js)| (*k, js.as_slice())));
    let n = a.states;
    if n == 0 {
        refuse!(
            "{}: no state is judged by both the simulator and a person (grade a sheet with `mdqn dataset sheet` and `mdqn dataset judge`)",
            dataset.display()
        );
    }
    let pct = |k: usize| 100.0 * k as f64 / n as f64;
    println!(
        "{}: {n} states judged by the simulator and by {} ({})",
        dataset.display(),
        if a.people.len() == 1 {
            "one person".to_string()
        } else {
            format!("{} people", a.people.len())
        },
        a.people.join(", ")
    );
    println!(
        "  the simulator's actions inside the people's majority set: {} of {n} ({:.1} %)",
        a.inside,
        pct(a.inside)
    );
    println!(
        "  the same handshake label (appropriate or not): {} of {n} ({:.1} %)",
        a.same_handshake,
        pct(a.same_handshake)
    );
    println!("  by the simulator's reason: agreeing / states");
    for (reason, (ok, all)) in &a.by_reason {
        println!("    {reason:<52} {ok:>4} / {all}");
    }
    if !a.apart.is_empty() {
        println!("  where they differ:");
        for (e, s, sim, m) in &a.apart {
            println!(
                "  day {e} step {s}: simulator {} ({}), people {}",
                letters(sim.appropriate),
                sim.note,
                letters(*m)
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::read_grades;

    #[test]
    fn a_state_graded_twice_is_refused_naming_both_lines() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("grades.csv");
        std::fs::write(
            &f,
            "episode,step,actions,note\n1,5,wait,\n1,6,look,\n1,5,handshake,\n",
        )
        .unwrap();
        let e = format!("{:#}", read_grades(&f, "ann").unwrap_err());
        assert!(
            e.contains("grades.csv:4: day 1, step 5 is graded again (first on line 2)"),
            "{e}"
        );
        std::fs::write(&f, "episode,step,actions,note\n1,5,wait,\n1,6,look,\n").unwrap();
        assert_eq!(read_grades(&f, "ann").unwrap().0.len(), 2);
    }
}
