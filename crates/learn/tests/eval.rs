//! The evaluation's measures on a tiny hand-made test set, and the
//! simulator test set's shape.

use mdqn_env::{Action, ActionSet};
use mdqn_learn::eval::{self, TestState};
use mdqn_model::{fusion::Normalisation, Mdqn, RmsPropConfig};

#[test]
fn measures_follow_table_one_definitions() {
    // A network that always offers a handshake: TPR 1, FPR 1.
    let mut m = Mdqn::new(1, RmsPropConfig::default());
    for s in [&mut m.gray, &mut m.depth] {
        for (name, p) in s.online.params_mut() {
            if name == "fc2.bias" {
                p.value.data_mut().copy_from_slice(&[0.0, 0.0, 0.0, 100.0]);
            }
            if name == "fc2.weight" {
                p.value.fill_zero();
            }
        }
    }
    let blank = vec![0u8; 8 * 198 * 198].into_boxed_slice();
    let state = |truth: &[Action]| TestState {
        scenario: "x".into(),
        gray: blank.clone(),
        depth: blank.clone(),
        truth: ActionSet::of(truth),
        reason: format!("{truth:?}"),
    };
    let set = vec![
        state(&[Action::Handshake]),
        state(&[Action::Wait]),
        state(&[Action::Wait, Action::Look]),
        state(&[Action::Handshake, Action::Wave]),
    ];
    let e = eval::evaluate(&mut m, &set, Normalisation::Softmax).unwrap();
    for x in [&e.fused, &e.gray, &e.depth] {
        assert_eq!(x.states, 4);
        assert_eq!(x.accuracy, 0.5);
        assert_eq!(x.true_positive_rate, 1.0);
        assert_eq!(x.false_positive_rate, 1.0);
        assert_eq!(x.misclassification_rate, 0.5);
        assert_eq!(x.confusion[3], [2, 0, 0, 2]);
        assert_eq!(x.per_reason.len(), 4);
        assert!(x.per_reason.values().all(|d| *d == [0, 0, 0, 1]));
    }
    assert!(eval::table(&e).contains("95.3"));
}

#[test]
fn the_simulator_test_set_covers_the_catalogue() {
    let set = eval::simulator_test_set(1, &Default::default()).unwrap();
    let scenarios: std::collections::BTreeSet<&str> =
        set.iter().map(|s| s.scenario.as_str()).collect();
    assert_eq!(scenarios.len(), mdqn_sim::scenario::CATALOGUE.len());
    assert!(set.iter().any(|s| s.truth.contains(Action::Handshake)));
    assert!(set
        .iter()
        .any(|s| s.truth == ActionSet::of(&[Action::Wait])));
    assert!(set.iter().all(|s| !s.reason.is_empty()));
    assert!(set
        .iter()
        .any(|s| s.reason == "nobody in view" && s.truth == ActionSet::of(&[Action::Wait])));
    assert!(
        set.len() >= 50,
        "{} states from one seed per scenario",
        set.len()
    );
}
