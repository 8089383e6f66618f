//! Ground truth: which actions a sensible judge would accept in a state,
//! from what the state's frames show. This stands in for the paper's three
//! judges, who watched the eight frames and could accept more than one
//! action ("for every scenario there can be more than one action that can
//! be chosen with utmost propriety", §VI).
//!
//! The judge sees only what the renderer drew into the grey camera's last
//! frame ([`coverage`]): who is in view, whether their face or the back of
//! their head is towards the robot, what their hands hold, and, across the
//! frames, whether they walk away. Hidden intentions and attention count
//! only through those cues.
//!
//! The rules, each with what it follows (the paper's figures, and the
//! blind grades of 100 states of a held-out day by three judges, compared
//! with `mdqn dataset agreement`):
//! 1. Nobody in view → **wait** (Fig. 5(b), Fig. 6 A).
//! 2. Someone in reach, face and body towards the robot, hands free, not
//!    walking away → **handshake** (Fig. 5(a), Fig. 6 D); still walking →
//!    **handshake** or **wave**.
//! 3. Otherwise, for people in view within 4 m with free hands, not
//!    walking away:
//!    - walking past (not coming closer) → **wait** or **look** (§VII.B);
//!    - face towards the robot → **wave** or **look** (Fig. 5(f), Fig. 6
//!      B–C);
//!    - face not in view (turned away, or the head out of the frame) →
//!      **look** (Fig. 5(g), Fig. 6 E) or **wait** (judges left people
//!      turned away alone, and took a torso filling the view for someone
//!      passing close).
//! 4. Otherwise someone holding a camera up within 3 m → **look** or
//!    **wait** (Fig. 5(h), Fig. 3(b)).
//! 5. Otherwise (everyone in view busy, hands full, walking away, or far)
//!    → **wait** (Fig. 5(c)–(e)).

use mdqn_env::{Action, ActionSet, GroundTruth};

use crate::config::Behaviour;
use crate::person::{Hands, Person};
use crate::render::{coverage, Camera, Coverage, Scene};
use crate::world::World;

/// Pixels of a person (of 320×240) for a judge to see them at all.
pub const SEEN_PIXELS: u32 = 250;
/// Pixels of a head for its orientation to be readable.
const HEAD_PIXELS: u32 = 12;
/// Pixels of a held object (or, with it hidden, of the body holding it).
const HELD_PIXELS: u32 = 10;

/// What the frames show of one person.
struct Seen<'a> {
    p: &'a Person,
    cov: Coverage,
}

impl Seen<'_> {
    /// The face rather than hair towards the camera (a head out of the
    /// frame shows no one's attention: judges took a torso filling the view
    /// for someone passing close).
    fn towards(&self) -> bool {
        self.cov.head() >= HEAD_PIXELS && self.cov.face * 100 >= 65 * self.cov.head()
    }

    /// Hands visibly full (the object, or the arms holding it).
    fn hands_full(&self) -> bool {
        self.p.hands != Hands::Free && (self.cov.held >= HELD_PIXELS || self.cov.body >= 400)
    }

    fn free(&self) -> bool {
        !self.hands_full() && !self.p.walking_away()
    }
}

/// Who the grey camera's frame shows now, with their coverage.
pub fn seen_people(w: &World) -> Vec<(usize, Coverage)> {
    // (Those who left are already gone from `w.people` after each tick.)
    let scene = Scene {
        place: &w.place,
        people: &w.people,
        head: [w.robot.yaw, w.robot.pitch],
        light: w.light(),
    };
    coverage(&scene, Camera::GRAY)
        .into_iter()
        .enumerate()
        .filter(|&(i, c)| !w.people[i].gone && c.total() >= SEEN_PIXELS)
        .collect()
}

/// The appropriate actions now.
pub fn ground_truth(w: &World, b: &Behaviour) -> GroundTruth {
    let seen: Vec<Seen> = seen_people(w)
        .into_iter()
        .map(|(i, cov)| Seen {
            p: &w.people[i],
            cov,
        })
        .collect();
    let truth = |acts: &[Action], reason: &str| GroundTruth {
        appropriate: ActionSet::of(acts),
        reason: reason.to_string(),
    };
    if seen.is_empty() {
        return truth(&[Action::Wait], "nobody in view");
    }
    let reach = b.handshake.reach as f32;
    let in_reach: Vec<&Seen> = seen
        .iter()
        .filter(|s| {
            s.free()
                && s.towards()
                && s.p.facing_robot(b.handshake.facing_deg as f32)
                && s.p.distance() <= reach
        })
        .collect();
    if in_reach.iter().any(|s| !s.p.moving) {
        return truth(
            &[Action::Handshake],
            "person in reach, facing the robot, hands free",
        );
    }
    if !in_reach.is_empty() {
        return truth(
            &[Action::Handshake, Action::Wave],
            "person walking up in reach, facing the robot",
        );
    }
    let mut set = ActionSet::default();
    let mut reasons = Vec::new();
    for s in seen.iter().filter(|s| s.free() && s.p.distance() < 4.0) {
        let acts: Vec<Action> = if s.p.moving && !s.p.coming_closer() {
            reasons.push("free person walking past");
            vec![Action::Wait, Action::Look]
        } else if s.towards() {
            reasons.push("free person at a distance, facing the robot");
            vec![Action::Look, Action::Wave]
        } else {
            reasons.push("free person, face not in view");
            vec![Action::Wait, Action::Look]
        };
        set = ActionSet(set.0 | ActionSet::of(&acts).0);
    }
    if set.0 != 0 {
        reasons.sort_unstable();
        reasons.dedup();
        return GroundTruth {
            appropriate: set,
            reason: reasons.join("; "),
        };
    }
    if seen
        .iter()
        .any(|s| s.p.hands == Hands::Camera && s.hands_full() && s.p.distance() < 3.0)
    {
        return truth(&[Action::Look, Action::Wait], "taking a photo");
    }
    let why = if seen.iter().all(|s| s.p.walking_away()) {
        "everyone in view walking away"
    } else if seen.iter().any(|s| s.hands_full()) {
        "busy or hands full"
    } else {
        "everyone in view far"
    };
    truth(&[Action::Wait], why)
}
