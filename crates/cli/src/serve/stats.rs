//! What the summary page says about the judges: how many judged each state,
//! each state's majority, Fleiss' κ between the people, and how far the
//! simulator's own judge agrees with them.

use std::collections::BTreeMap;

use mdqn_data::Judgement;

use crate::judge::{SimulatorAgreement, SIMULATOR};

/// Fleiss' κ of one table, with the two agreements it compares.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Kappa {
    /// κ = (P̄ − P̄e) / (1 − P̄e); `None` where P̄e = 1 (every rating in one
    /// category: agreement by chance alone is complete, κ undefined).
    pub kappa: Option<f64>,
    /// P̄: the mean over subjects of the share of rater pairs that agree.
    pub observed: f64,
    /// P̄e: the agreement expected by chance from the categories' shares.
    pub chance: f64,
    /// Subjects counted (those rated by at least two raters).
    pub subjects: usize,
}

/// Fleiss' κ of `counts[i][j]`, the number of raters who put subject `i` in
/// category `j`. Subjects rated by fewer than two raters say nothing about
/// agreement and are left out. Where subjects have different numbers of
/// raters, each subject's agreement P_i uses its own number n_i and the
/// categories' shares p_j are over all ratings (with one number of raters
/// throughout this is Fleiss' 1971 formula). `None` without a subject rated
/// twice.
pub fn fleiss(counts: &[Vec<usize>]) -> Option<Kappa> {
    let rated: Vec<&Vec<usize>> = counts
        .iter()
        .filter(|row| row.iter().sum::<usize>() >= 2)
        .collect();
    if rated.is_empty() {
        return None;
    }
    let categories = rated.iter().map(|r| r.len()).max().unwrap_or(0);
    let mut per_category = vec![0usize; categories];
    let (mut agreement, mut ratings) = (0.0, 0usize);
    for row in &rated {
        let n: usize = row.iter().sum();
        let pairs: usize = row.iter().map(|&c| c * c).sum::<usize>() - n;
        agreement += pairs as f64 / (n * (n - 1)) as f64;
        ratings += n;
        for (j, &c) in row.iter().enumerate() {
            per_category[j] += c;
        }
    }
    let observed = agreement / rated.len() as f64;
    let chance: f64 = per_category
        .iter()
        .map(|&c| (c as f64 / ratings as f64).powi(2))
        .sum();
    let kappa = (chance < 1.0).then(|| (observed - chance) / (1.0 - chance));
    Some(Kappa {
        kappa,
        observed,
        chance,
        subjects: rated.len(),
    })
}

/// One served state on the summary page.
#[derive(Clone, Debug, PartialEq)]
pub struct StateRow {
    /// Episode (day).
    pub episode: i64,
    /// Step.
    pub step: i64,
    /// People who graded it.
    pub people: usize,
    /// The actions at least half of them found appropriate (`None` before
    /// anyone graded it; `Some(0)` where they share none).
    pub majority: Option<u8>,
    /// The simulator's judgement, where the dataset records one.
    pub simulator: Option<u8>,
}

/// The summary of the grades of the served states.
#[derive(Debug)]
pub struct Summary {
    /// `by_people[k]`: states graded by k people.
    pub by_people: Vec<usize>,
    /// Each person and how many of the states they graded, by name.
    pub people: Vec<(String, usize)>,
    /// Each served state.
    pub rows: Vec<StateRow>,
    /// κ between the people, each state's whole set of appropriate actions
    /// as one category (15 possible sets).
    pub kappa_set: Option<Kappa>,
    /// κ between the people for each action alone (appropriate or not), in
    /// the order wait, look, wave, handshake.
    pub kappa_action: [Option<Kappa>; 4],
    /// The simulator's judge beside the people's majority.
    pub simulator: SimulatorAgreement,
}

/// Summarises `judgements` (of any steps: those outside `states` are left
/// out) over the served `states`.
pub fn summarise(states: &[(i64, i64)], judgements: &[(i64, i64, Judgement)]) -> Summary {
    let mut by_step: BTreeMap<(i64, i64), Vec<Judgement>> =
        states.iter().map(|&k| (k, Vec::new())).collect();
    for (e, s, j) in judgements {
        if let Some(v) = by_step.get_mut(&(*e, *s)) {
            v.push(j.clone());
        }
    }
    let mut people: BTreeMap<String, usize> = BTreeMap::new();
    let mut by_people = vec![0usize];
    let mut rows = Vec::with_capacity(states.len());
    let mut set_counts = Vec::new();
    let mut action_counts: [Vec<Vec<usize>>; 4] = Default::default();
    for (&(episode, step), js) in &by_step {
        let humans: Vec<&Judgement> = js.iter().filter(|j| j.judge != SIMULATOR).collect();
        for h in &humans {
            *people.entry(h.judge.clone()).or_default() += 1;
        }
        if by_people.len() <= humans.len() {
            by_people.resize(humans.len() + 1, 0);
        }
        by_people[humans.len()] += 1;
        let mut sets = vec![0usize; 15];
        for h in &humans {
            sets[h.appropriate as usize - 1] += 1;
        }
        set_counts.push(sets);
        for (a, counts) in action_counts.iter_mut().enumerate() {
            let yes = humans
                .iter()
                .filter(|h| h.appropriate & (1 << a) != 0)
                .count();
            counts.push(vec![yes, humans.len() - yes]);
        }
        rows.push(StateRow {
            episode,
            step,
            people: humans.len(),
            majority: (!humans.is_empty()).then(|| Judgement::majority(humans.iter().copied())),
            simulator: js
                .iter()
                .find(|j| j.judge == SIMULATOR)
                .map(|j| j.appropriate),
        });
    }
    Summary {
        by_people,
        people: people.into_iter().collect(),
        rows,
        kappa_set: fleiss(&set_counts),
        kappa_action: action_counts.map(|c| fleiss(&c)),
        simulator: SimulatorAgreement::of(by_step.iter().map(|(k, js)| (*k, js.as_slice()))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    /// The worked example of Fleiss' κ (10 subjects, 14 raters, 5
    /// categories; Fleiss 1971 as retold on Wikipedia), computed here by
    /// hand: the category totals are 20, 28, 39, 21 and 32 of 140 ratings,
    /// so P̄e = (20² + 28² + 39² + 21² + 32²) / 140² = 4170 / 19600; the
    /// subjects' Σ n_ij² − 14 are 182, 46, 56, 80, 60, 84, 44, 32, 52 and 52,
    /// 688 in all, over 10 · 14 · 13, so P̄ = 688 / 1820; κ ≈ 0.2099.
    #[test]
    fn fleiss_kappa_of_the_worked_example() {
        let table = [
            [0, 0, 0, 0, 14],
            [0, 2, 6, 4, 2],
            [0, 0, 3, 5, 6],
            [0, 3, 9, 2, 0],
            [2, 2, 8, 1, 1],
            [7, 7, 0, 0, 0],
            [3, 2, 6, 3, 0],
            [2, 5, 3, 2, 2],
            [6, 5, 2, 1, 0],
            [0, 2, 2, 3, 7],
        ];
        let counts: Vec<Vec<usize>> = table.iter().map(|r| r.to_vec()).collect();
        let k = fleiss(&counts).unwrap();
        let (p, pe) = (688.0 / 1820.0, 4170.0 / 19600.0);
        assert!(close(k.observed, p), "P̄ {}", k.observed);
        assert!(close(k.chance, pe), "P̄e {}", k.chance);
        assert!(close(k.kappa.unwrap(), (p - pe) / (1.0 - pe)));
        assert!((k.kappa.unwrap() - 0.2099).abs() < 5e-5, "{:?}", k.kappa);
        assert_eq!(k.subjects, 10);
    }

    fn j(judge: &str, appropriate: u8) -> Judgement {
        Judgement {
            judge: judge.into(),
            appropriate,
            note: String::new(),
        }
    }

    /// Three people grade three states (wait = 1, look = 2, wave = 4,
    /// handshake = 8), and the simulator two of them:
    ///
    /// | state | ann | bob | cat | sets |
    /// |---|---|---|---|---|
    /// | 1/1 | wait | wait | wait | {wait: 3} |
    /// | 1/2 | wave | wave+look | wave | {wave: 2, wave+look: 1} |
    /// | 1/3 | handshake | wait | — | {handshake: 1, wait: 1} |
    ///
    /// By hand, over the whole sets:
    /// - P_1 = (9 − 3) / 6 = 1, P_2 = (4 + 1 − 3) / 6 = 1/3 and
    ///   P_3 = (1 + 1 − 2) / 2 = 0, so P̄ = 4/9;
    /// - of the 8 ratings wait has 4, wave 2, wave+look 1 and handshake 1,
    ///   so P̄e = (16 + 4 + 1 + 1) / 64 = 22/64;
    /// - κ = (4/9 − 22/64) / (1 − 22/64) = 58/378.
    ///
    /// For the wave alone, the yes/no counts are (0, 3), (3, 0) and (0, 2):
    /// every pair agrees, P̄ = 1; yes is 3 of 8, P̄e = (9 + 25) / 64; κ = 1.
    #[test]
    fn the_summary_of_a_small_table() {
        let states = [(1, 1), (1, 2), (1, 3), (1, 4)];
        let g = [
            (1, 1, j("ann", 1)),
            (1, 1, j("bob", 1)),
            (1, 1, j("cat", 1)),
            (1, 1, j("simulator", 1)),
            (1, 2, j("ann", 4)),
            (1, 2, j("bob", 6)),
            (1, 2, j("cat", 4)),
            (1, 2, j("simulator", 6)),
            (1, 3, j("ann", 8)),
            (1, 3, j("bob", 1)),
            // Not served: left out.
            (9, 9, j("ann", 8)),
        ];
        let s = summarise(&states, &g);
        let k = s.kappa_set.unwrap();
        assert!(close(k.observed, 4.0 / 9.0));
        assert!(close(k.chance, 22.0 / 64.0));
        assert!(close(k.kappa.unwrap(), 58.0 / 378.0), "{k:?}");
        assert_eq!(k.subjects, 3);
        let wave = s.kappa_action[2].unwrap();
        assert!(close(wave.observed, 1.0));
        assert!(close(wave.chance, 34.0 / 64.0));
        assert!(close(wave.kappa.unwrap(), 1.0));
        assert_eq!(s.by_people, vec![1, 0, 1, 2]);
        assert_eq!(
            s.people,
            vec![("ann".into(), 3), ("bob".into(), 3), ("cat".into(), 2)]
        );
        let majorities: Vec<Option<u8>> = s.rows.iter().map(|r| r.majority).collect();
        // 1/3: one vote each of two, both at half: both in the majority.
        assert_eq!(majorities, vec![Some(1), Some(4), Some(9), None]);
        assert_eq!(s.rows[1].simulator, Some(6));
        // The simulator's wave+look is not inside the people's wave.
        assert_eq!(
            (
                s.simulator.states,
                s.simulator.inside,
                s.simulator.same_handshake
            ),
            (2, 1, 2)
        );
    }

    /// Everyone always says wait: agreement by chance alone is complete
    /// and κ is undefined, not a division by zero.
    #[test]
    fn kappa_is_undefined_when_every_rating_is_the_same() {
        let k = fleiss(&[vec![2, 0], vec![3, 0]]).unwrap();
        assert_eq!(k.kappa, None);
        assert!(close(k.observed, 1.0));
        assert_eq!(fleiss(&[vec![1, 0], vec![0, 0]]), None);
    }
}
