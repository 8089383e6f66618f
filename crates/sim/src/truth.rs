//! Ground truth: which actions are appropriate in a state, from the hidden
//! state of the world at the state's last frame. This stands in for the
//! paper's three judges, who were allowed to accept more than one action.
//!
//! The rules, over the people the robot can see (within the depth camera's
//! view, widened by 8°, and 8 m) and anyone within 1.5 m:
//! 1. Nobody → **wait**.
//! 2. Someone engaged, within reach, facing the robot, with a free hand and
//!    not leaving → **handshake**; someone merely attentive (attention >
//!    0.5) there → **handshake** or **wave**.
//! 3. Otherwise, for free people (hands free, not busy) who are not leaving
//!    or walking away, within 4 m:
//!    - head towards the robot (or attentive), beyond reach or not facing →
//!      **wave** (and look);
//!    - head turned away and not attentive → **look** (and wave when
//!      closer than 2 m);
//!    - in reach and facing, attention low → **handshake** or **wave**.
//! 4. Otherwise someone taking a photo within 3 m → **look** or **wait**.
//! 5. Otherwise (everyone busy, leaving, walking away, or far) → **wait**.

use mdqn_env::{Action, ActionSet, GroundTruth};

use crate::config::Behaviour;
use crate::person::{angle_diff, Hands, Intention, Person};
use crate::render::Camera;
use crate::world::World;

fn visible(w: &World, p: &Person) -> bool {
    let bearing = p.pos[0].atan2(p.pos[1]);
    let d = p.distance();
    d < 1.5 || (d < 8.0 && angle_diff(bearing, w.robot.yaw).abs() < Camera::DEPTH.hfov / 2.0 + 0.14)
}

/// The appropriate actions now.
pub fn ground_truth(w: &World, b: &Behaviour) -> GroundTruth {
    let seen: Vec<&Person> = w
        .people
        .iter()
        .filter(|p| !p.gone && visible(w, p))
        .collect();
    let truth = |acts: &[Action], reason: &str| GroundTruth {
        appropriate: ActionSet::of(acts),
        reason: reason.to_string(),
    };
    if seen.is_empty() {
        return truth(&[Action::Wait], "nobody");
    }
    let reach = b.handshake.reach as f32;
    let facing = b.handshake.facing_deg as f32;
    let leaving = |p: &Person| p.intention == Intention::Leave || p.walking_away();
    let free = |p: &Person| p.hands_free() && !p.intention.busy();
    if seen.iter().any(|p| {
        free(p)
            && !leaving(p)
            && p.distance() <= reach
            && p.facing_robot(facing)
            && (p.intention == Intention::Engaged || p.attention > 0.5)
    }) {
        return truth(
            &[Action::Handshake],
            "engaged person in reach, facing, hand free",
        );
    }
    let mut set = ActionSet::default();
    let mut reasons = Vec::new();
    for p in seen
        .iter()
        .filter(|p| free(p) && !leaving(p) && p.distance() < 4.0)
    {
        let towards = p.head_towards_robot(30.0) || p.attention > 0.5;
        if p.distance() <= reach && p.facing_robot(facing) {
            set = ActionSet(set.0 | ActionSet::of(&[Action::Handshake, Action::Wave]).0);
            reasons.push("free person in reach, not yet engaged");
        } else if towards {
            set = ActionSet(set.0 | ActionSet::of(&[Action::Wave, Action::Look]).0);
            reasons.push("free person at a distance, attentive or coming closer");
        } else {
            let acts: &[Action] = if p.distance() < 2.0 {
                &[Action::Look, Action::Wave]
            } else {
                &[Action::Look]
            };
            set = ActionSet(set.0 | ActionSet::of(acts).0);
            reasons.push("free person, head turned away");
        }
    }
    if set.0 != 0 {
        reasons.dedup();
        return GroundTruth {
            appropriate: set,
            reason: reasons.join("; "),
        };
    }
    if seen
        .iter()
        .any(|p| p.hands == Hands::Camera && p.distance() < 3.0)
    {
        return truth(&[Action::Look, Action::Wait], "taking a photo");
    }
    let why = if seen.iter().all(|p| leaving(p)) {
        "everyone leaving or walking away"
    } else {
        "everyone busy, leaving or far"
    };
    truth(&[Action::Wait], why)
}
