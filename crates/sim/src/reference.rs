//! A reference policy that sees the hidden world: what a socially able
//! operator who knew everyone's intention would do. It continues rollouts
//! (the reward-optimal ceiling of `mdqn eval --oracle`), where what matters
//! is a sensible future after each first action, not this policy's skill.

use mdqn_env::Action;

use crate::config::Behaviour;
use crate::person::{Intention, Person};
use crate::world::World;

fn free(p: &Person) -> bool {
    p.hands_free()
        && !p.intention.busy()
        && !p.in_conversation()
        && p.intention != Intention::Leave
        && !p.walking_away()
}

/// The reference action in the world now.
pub fn reference_action(w: &World, b: &Behaviour) -> Action {
    let reach = b.handshake.reach as f32;
    let facing = b.handshake.facing_deg as f32;
    let people: Vec<&Person> = w.people.iter().filter(|p| !p.gone && free(p)).collect();
    if people
        .iter()
        .any(|p| p.distance() <= reach && p.facing_robot(facing) && p.annoyance < 0.5)
    {
        return Action::Handshake;
    }
    let near: Vec<&&Person> = people
        .iter()
        .filter(|p| p.distance() < b.attention.wave_range as f32)
        .collect();
    if near
        .iter()
        .any(|p| p.sees_robot() || p.distance() < b.attention.wave_hear_distance as f32)
    {
        return Action::Wave;
    }
    if !near.is_empty() {
        return Action::Look;
    }
    Action::Wait
}
