//! What ordinary days show the learner: how often each of the judge's
//! reasons holds over days of uniformly random actions, and how close the
//! busy people come. Usage: `truth_census [DAYS] [STEPS] [SEED]`.

use std::collections::BTreeMap;

use mdqn_env::{Action, Environment};
use mdqn_sim::person::Hands;
use mdqn_sim::truth::seen_people;
use mdqn_sim::{SimConfig, Simulator};
use rand::{Rng, SeedableRng};

fn main() {
    let arg = |i: usize, d: u64| {
        std::env::args()
            .nth(i)
            .map(|s| s.parse().expect("a number"))
            .unwrap_or(d)
    };
    let (days, steps, seed) = (arg(1, 2), arg(2, 2000) as usize, arg(3, 7));
    let mut sim = Simulator::new(SimConfig {
        steps_per_episode: steps,
        seed,
        ..SimConfig::default()
    })
    .expect("a simulator");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut reasons: BTreeMap<String, usize> = BTreeMap::new();
    let mut busy_near: BTreeMap<&'static str, [usize; 3]> = BTreeMap::new();
    let mut total = 0;
    for day in 0..days {
        let (_, truth) = sim.reset(day).expect("reset");
        let mut truth = truth.expect("the simulator judges");
        for _ in 0..steps {
            *reasons.entry(truth.reason.clone()).or_default() += 1;
            total += 1;
            let w = sim.world();
            for (i, _) in seen_people(w) {
                let p = &w.people[i];
                let kind = match p.hands {
                    Hands::Free => continue,
                    Hands::Box => "box",
                    Hands::Phone => "phone",
                    Hands::Laptop => "laptop",
                    Hands::Camera => "camera",
                };
                let d = p.distance();
                let c = busy_near.entry(kind).or_default();
                c[0] += 1;
                c[1] += usize::from(d < 2.0);
                c[2] += usize::from(d < 1.3);
            }
            let a = Action::from_index(rng.random_range(0..4)).expect("an action");
            let out = sim.step(a).expect("step");
            truth = out.truth.expect("the simulator judges");
            if out.episode_end {
                break;
            }
        }
    }
    println!("{total} states over {days} days of {steps} steps (seed {seed})");
    let mut rows: Vec<_> = reasons.into_iter().collect();
    rows.sort_by_key(|r| std::cmp::Reverse(r.1));
    for (r, n) in rows {
        println!("{:6.2} %  {n:6}  {r}", 100.0 * n as f64 / total as f64);
    }
    println!("people in view with full hands (seen, within 2 m, within 1.3 m):");
    for (k, c) in busy_near {
        println!("  {k:7} {:6} {:6} {:6}", c[0], c[1], c[2]);
    }
}
