//! The reward-optimal oracle on a few scenario states: what the rollouts
//! must find whatever the simulator's details, and that they repeat.

use mdqn_data::RewardRule;
use mdqn_env::{Action, ActionSet, Environment};
use mdqn_learn::eval::{self, TEST_SEED_BASE};
use mdqn_learn::oracle::{state_values, Ceiling, Discount, Oracle, OracleConfig, StateValues};
use mdqn_sim::{SimConfig, Simulator};

/// The first state of `scenario` on test seed `k`, with its judge's set.
fn first_state(scenario: &str, k: u64) -> (Simulator, ActionSet) {
    let mut sim = Simulator::new(SimConfig {
        scenario: Some(scenario.into()),
        seed: TEST_SEED_BASE + k,
        ..SimConfig::default()
    })
    .unwrap();
    let (_, truth) = sim.reset(0).unwrap();
    (sim, truth.unwrap().appropriate)
}

fn cheap(rule: RewardRule) -> OracleConfig {
    OracleConfig {
        rollouts: 16,
        horizon: 10,
        ..OracleConfig::new(rule, 0.99)
    }
}

fn values(scenario: &str, k: u64, cfg: &OracleConfig) -> StateValues {
    let (sim, judge) = first_state(scenario, k);
    state_values(&sim, scenario, judge, cfg)
}

#[test]
fn a_person_in_front_takes_a_hand() {
    for discount in [Discount::PerStep, Discount::PerSecond] {
        let cfg = OracleConfig {
            discount,
            ..cheap(RewardRule::default())
        };
        for k in 0..2 {
            let v = values("standing-in-front", k, &cfg);
            assert!(v.optimal.contains(Action::Handshake), "{discount}: {v:?}");
            assert!(v.value[3] > 0.5, "{v:?}");
        }
    }
}

#[test]
fn an_empty_room_ties_all_but_the_handshake_unless_moving_costs() {
    let paper = RewardRule::default();
    let costly = RewardRule {
        costs: [0.0, 0.01, 0.02, 0.0],
        ..paper
    };
    for k in 0..2 {
        let v = values("nobody", k, &cheap(paper));
        assert_eq!(
            v.optimal,
            ActionSet::of(&[Action::Wait, Action::Look, Action::Wave]),
            "{v:?}"
        );
        assert_eq!(v.value[..3], [0.0; 3], "{v:?}");
        assert!(v.value[3] < 0.0, "a hand offered to nobody fails: {v:?}");
        let v = values("nobody", k, &cheap(costly));
        assert_eq!(v.optimal, ActionSet::of(&[Action::Wait]), "{v:?}");
        assert!((v.value[0] - v.value[1] - 0.01).abs() < 1e-12, "{v:?}");
    }
}

#[test]
fn the_same_seeds_give_the_same_values_and_differ_with_the_seed() {
    let cfg = cheap(RewardRule::default());
    let a = values("standing-in-front", 0, &cfg);
    let b = values("standing-in-front", 0, &cfg);
    assert_eq!(a.value, b.value);
    assert_eq!(a.se, b.se);
    let other = values(
        "standing-in-front",
        0,
        &OracleConfig {
            seed: cfg.seed + 1,
            ..cfg.clone()
        },
    );
    assert_ne!(a.value, other.value, "the futures come from the seed");
}

#[test]
fn the_ceiling_counts_ties_as_a_random_choice() {
    let v = |judge: &[Action], optimal: &[Action]| StateValues {
        scenario: "x".into(),
        judge: ActionSet::of(judge),
        value: [0.0; 4],
        se: [0.0, 0.25, 0.0, 0.0],
        optimal: ActionSet::of(optimal),
    };
    use Action::*;
    let c = Ceiling::of(&[
        v(&[Wait], &[Wait, Look, Wave, Handshake]),
        v(&[Handshake], &[Handshake]),
        v(&[Wait], &[Look, Wave]),
        v(&[Wait, Look], &[Look, Wave]),
    ]);
    assert_eq!(c.states, 4);
    assert_eq!(c.ceiling, (0.25 + 1.0 + 0.0 + 0.5) / 4.0);
    assert_eq!(c.optimistic, 0.75);
    assert_eq!(c.separated, 0.75);
    assert_eq!(c.single, 0.25);
    assert_eq!(c.max_se, 0.25);
}

#[test]
fn the_oracle_walks_the_test_set_states() {
    let (walked, worlds) =
        eval::simulator_set_with_worlds(TEST_SEED_BASE, 1, &Default::default()).unwrap();
    let set = eval::simulator_test_set(1, &Default::default()).unwrap();
    assert_eq!((walked.len(), worlds.len()), (set.len(), set.len()));
    for (w, s) in walked.iter().zip(&set) {
        assert_eq!(
            (&w.scenario, w.truth, &w.gray),
            (&s.scenario, s.truth, &s.gray)
        );
    }
    let cfg = OracleConfig {
        rollouts: 2,
        horizon: 3,
        ..OracleConfig::new(RewardRule::default(), 0.99)
    };
    let o = Oracle::measure(&set, &worlds, &cfg, &indicatif::ProgressBar::hidden());
    assert_eq!(o.all.states, set.len());
    assert_eq!(o.per_scenario.len(), mdqn_sim::scenario::CATALOGUE.len());
    assert!(o.text().contains("ceiling"));
}

#[test]
fn a_scripts_future_is_not_foreseen() {
    // Events A–E: the room is empty in the second state; the script then
    // brings two people in. The rollouts go on in the world's own way, so
    // nothing in them pays for what no frame shows.
    let mut sim = Simulator::new(SimConfig {
        scenario: Some("events-a-to-e".into()),
        seed: TEST_SEED_BASE,
        ..SimConfig::default()
    })
    .unwrap();
    sim.reset(0).unwrap();
    let truth = sim.step(Action::Wait).unwrap().truth.unwrap();
    assert_eq!(
        truth.appropriate,
        ActionSet::of(&[Action::Wait]),
        "{truth:?}"
    );
    let v = state_values(
        &sim,
        "events-a-to-e",
        truth.appropriate,
        &cheap(RewardRule::default()),
    );
    assert!(v.value.iter().all(|x| x.abs() < 0.2), "{v:?}");
    assert!(
        !v.optimal.contains(Action::Handshake) || v.optimal.0 == 0b1111,
        "{v:?}"
    );
}
