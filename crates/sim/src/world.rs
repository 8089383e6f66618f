//! The world: a place, the people in it, the robot, and how they evolve in
//! steps of a tenth of a second.
//!
//! The behaviour model (parameters in `config/behaviour.toml`):
//! - People arrive at the place's entries as a Poisson process (rate ×
//!   busyness × time of day), alone or in groups, each with an intention drawn
//!   from the mixture; their attention to the robot starts at a baseline.
//! - Attention decays towards its baseline; it rises while the robot looks at
//!   a person (head within 20°) and when it waves, both scaled by closeness,
//!   much less for busy people, not at all for people leaving beyond a
//!   distance. A person with attention > 0.4 turns their head to the robot.
//! - A free person (hands free, not busy) whose attention passes the
//!   threshold engages: comes in front of the robot, faces it, waits as long
//!   as their patience lasts, then leaves.
//! - A handshake succeeds when the nearest person in reach faces the robot
//!   with a free hand: with `take_chance` if engaged, `casual_take_chance`
//!   if merely attentive; the touch reading is then the reward signal,
//!   otherwise −1.

use mdqn_env::Action;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::ops::Range;

use crate::config::Behaviour;
use crate::person::{angle_diff, yaw_towards, Hands, Intention, Person};
use crate::place::Place;

/// Seconds per simulation tick (the cameras' 10 frames per second).
pub const DT: f32 = 0.1;

/// Pepper's head range.
pub const HEAD_YAW_MAX: f32 = 2.0857; // 119.5°
/// How far a wait turns the head either way (34°).
pub const WAIT_YAW: f32 = 0.6;
/// A span of the behaviour file (f64) as it is drawn (f32); `check` has
/// refused empty ones.
fn span(min: f64, max: f64) -> Range<f32> {
    (min as f32)..(max as f32)
}

/// Pepper's head pitch range (down positive in NAOqi; here up positive).
pub const HEAD_PITCH: [f32; 2] = [-0.637, 0.706];

/// The robot's head and what it is doing.
#[derive(Clone, Debug, PartialEq)]
pub struct Robot {
    /// Head yaw (0 = ahead, positive to the right, as the world's x).
    pub yaw: f32,
    /// Head pitch (positive up).
    pub pitch: f32,
    /// Where the head turns to.
    pub target: [f32; 2],
    /// The current action and the seconds it has run.
    pub action: Action,
    /// Seconds since the action began.
    pub elapsed: f32,
    /// The person the head tracks, if any.
    pub tracking: Option<u32>,
    /// Those near enough to take the hand when it was held out (the
    /// current handshake's, `handshake.offer_reach`; `None`: anyone).
    pub offered: Option<Vec<u32>>,
}

/// The world state.
#[derive(Clone, Debug)]
pub struct World {
    /// The place.
    pub place: Place,
    /// People present (and gone, until removed).
    pub people: Vec<Person>,
    /// The robot.
    pub robot: Robot,
    /// Seconds since the episode began.
    pub time: f32,
    /// Time of day, hours (8…19).
    pub hour: f32,
    /// Whether new people arrive (scenarios switch it off).
    pub arrivals: bool,
    next_id: u32,
}

impl World {
    /// An empty place at an hour of the day.
    pub fn new(place: Place, hour: f32) -> World {
        World {
            place,
            people: Vec::new(),
            robot: Robot {
                yaw: 0.0,
                pitch: 0.0,
                target: [0.0, 0.0],
                action: Action::Wait,
                elapsed: 0.0,
                tracking: None,
                offered: None,
            },
            time: 0.0,
            hour,
            arrivals: true,
            next_id: 1,
        }
    }

    /// Light level of the place at this hour (0.55 early and late, 1 at noon).
    pub fn light(&self) -> f32 {
        let noon = 1.0 - ((self.hour - 13.0) / 6.0).powi(2);
        0.55 + 0.45 * noon.clamp(0.0, 1.0)
    }

    /// Adds a person; returns their id.
    pub fn add_person(&mut self, mut p: Person) -> u32 {
        p.id = self.next_id;
        self.next_id += 1;
        let id = p.id;
        self.people.push(p);
        id
    }

    /// A person with random looks and the given plan.
    pub fn make_person(
        &self,
        rng: &mut ChaCha8Rng,
        b: &Behaviour,
        pos: [f32; 2],
        target: [f32; 2],
        intention: Intention,
    ) -> Person {
        let hands = match intention {
            Intention::Carry => Hands::Box,
            Intention::Phone => Hands::Phone,
            _ => Hands::Free,
        };
        let yaw = yaw_towards(pos, target);
        let attention = if intention == Intention::Approach {
            b.attention.initial_approach
        } else {
            b.attention.initial_other
        } as f32;
        Person {
            id: 0,
            group: None,
            pos,
            target,
            speed: b.motion.walk_speed as f32 * rng.random_range(0.8..1.2),
            body_yaw: yaw,
            head_yaw: yaw,
            intention,
            hands,
            attention,
            annoyance: 0.0,
            timer: 0.0,
            height: rng.random_range(1.55..1.92),
            tones: [
                rng.random_range(0.15..0.9),
                rng.random_range(0.1..0.5),
                rng.random_range(0.45..0.8),
                rng.random_range(0.05..0.25),
            ],
            sitting: false,
            hand_up: 0.0,
            gait: rng.random_range(0.0..std::f32::consts::TAU),
            moving: false,
            gone: false,
        }
    }

    fn spot_in_front(rng: &mut ChaCha8Rng, b: &Behaviour, distance: Range<f32>) -> [f32; 2] {
        let d = rng.random_range(distance);
        let a = rng.random_range(span(-b.motion.front_angle_max, b.motion.front_angle_max));
        [d * a.sin(), d * a.cos()]
    }

    /// Someone arrives: alone or with a group, with an intention.
    pub fn spawn(&mut self, rng: &mut ChaCha8Rng, b: &Behaviour) {
        let entries = self.place.entries.clone();
        let entry = entries[rng.random_range(0..entries.len())];
        let i = &b.intentions;
        let weights = [
            i.pass_by,
            i.approach,
            i.work_laptop,
            i.carry,
            i.phone,
            i.photo,
            i.talk,
        ];
        let kinds = [
            Intention::PassBy,
            Intention::Approach,
            Intention::WorkLaptop,
            Intention::Carry,
            Intention::Phone,
            Intention::Photo,
            Intention::Talk,
        ];
        let total: f64 = weights.iter().sum();
        let mut r = rng.random_range(0.0..total);
        let mut intention = kinds[0];
        for (w, k) in weights.iter().zip(kinds) {
            if r < *w {
                intention = k;
                break;
            }
            r -= w;
        }
        if entry.stairs && matches!(intention, Intention::WorkLaptop | Intention::Talk) {
            intention = Intention::Approach;
        }
        let group_size = if rng.random_bool(b.arrivals.group_chance)
            && matches!(
                intention,
                Intention::PassBy | Intention::Approach | Intention::Talk
            ) {
            rng.random_range(2..=3)
        } else {
            1
        };
        let target = self.plan_target(rng, b, entry.at, intention);
        let gid = self.next_id;
        for k in 0..group_size {
            let off = [
                k as f32 * 0.55 * (if k % 2 == 0 { 1.0 } else { -1.0 }),
                k as f32 * 0.3,
            ];
            let pos = [entry.at[0] + off[0], entry.at[1] + off[1]];
            let tgt = [target[0] + off[0], target[1] + off[1]];
            let mut p = self.make_person(rng, b, pos, tgt, intention);
            if intention == Intention::Approach && rng.random_bool(b.intentions.approach_hands_full)
            {
                p.hands = Hands::Box;
            }
            if group_size > 1 {
                p.group = Some(gid);
            }
            if intention == Intention::WorkLaptop {
                p.timer = rng.random_range(span(b.activities.laptop_min, b.activities.laptop_max));
            }
            self.add_person(p);
        }
    }

    /// Where a person with an intention, entering at `from`, walks to.
    fn plan_target(
        &self,
        rng: &mut ChaCha8Rng,
        b: &Behaviour,
        from: [f32; 2],
        intention: Intention,
    ) -> [f32; 2] {
        let exits: Vec<[f32; 2]> = self
            .place
            .entries
            .iter()
            .map(|e| e.at)
            .filter(|e| (e[0] - from[0]).abs() + (e[1] - from[1]).abs() > 1.0)
            .collect();
        let exit = if exits.is_empty() {
            from
        } else {
            exits[rng.random_range(0..exits.len())]
        };
        match intention {
            Intention::PassBy | Intention::Carry | Intention::Leave => exit,
            Intention::Approach => Self::spot_in_front(
                rng,
                b,
                span(
                    b.motion.approach_distance_min,
                    b.motion.approach_distance_max,
                ),
            ),
            Intention::Photo => Self::spot_in_front(
                rng,
                b,
                span(b.motion.photo_distance_min, b.motion.photo_distance_max),
            ),
            Intention::Engaged => Self::spot_in_front(
                rng,
                b,
                span(b.motion.stop_distance_min, b.motion.stop_distance_max),
            ),
            Intention::WorkLaptop => {
                let s = self.place.work_spots[rng.random_range(0..self.place.work_spots.len())];
                [s[0], s[1]]
            }
            Intention::Phone => [
                rng.random_range(span(-b.motion.sideways_max, b.motion.sideways_max)),
                rng.random_range(span(
                    b.motion.phone_distance_min,
                    b.motion.phone_distance_max,
                )),
            ],
            Intention::Talk => [
                rng.random_range(span(-b.motion.sideways_max, b.motion.sideways_max)),
                rng.random_range(span(b.motion.talk_distance_min, b.motion.talk_distance_max)),
            ],
        }
    }

    fn set_intention(
        &mut self,
        idx: usize,
        intention: Intention,
        rng: &mut ChaCha8Rng,
        b: &Behaviour,
    ) {
        let from = self.people[idx].pos;
        let target = self.plan_target(rng, b, from, intention);
        let p = &mut self.people[idx];
        p.intention = intention;
        p.target = target;
        p.sitting = false;
        match intention {
            Intention::Engaged => {
                p.timer =
                    rng.random_range(b.attention.patience_min..b.attention.patience_max) as f32;
                p.speed = b.motion.approach_speed as f32;
            }
            Intention::Leave => {
                p.speed = b.motion.walk_speed as f32;
                // Done here: they lose interest in the robot.
                p.attention *= 0.3;
                if p.hands == Hands::Camera || p.hands == Hands::Laptop {
                    p.hands = Hands::Free;
                }
            }
            _ => {}
        }
    }

    /// One tick of a tenth of a second.
    pub fn tick(&mut self, rng: &mut ChaCha8Rng, b: &Behaviour) {
        self.time += DT;
        // Arrivals.
        let present = self.people.iter().filter(|p| !p.gone).count();
        if self.arrivals && present < b.arrivals.max_people {
            let rate = b.arrivals.rate_per_min
                * self.place.busyness as f64
                * (0.5 + 0.5 * self.light() as f64)
                / 60.0;
            if rng.random_bool((rate * DT as f64).min(1.0)) {
                self.spawn(rng, b);
            }
        }
        self.tick_robot();
        let a = &b.attention;
        let (ryaw, action) = (self.robot.yaw, self.robot.action);
        for idx in 0..self.people.len() {
            if self.people[idx].gone {
                continue;
            }
            // Attention.
            {
                let p = &mut self.people[idx];
                let d = p.distance();
                let base =
                    if p.intention == Intention::Approach || p.intention == Intention::Engaged {
                        a.initial_approach
                    } else {
                        a.initial_other
                    } as f32;
                p.attention += (base - p.attention) * a.decay as f32 * DT;
                p.annoyance = (p.annoyance - a.annoyance_decay as f32 * DT).max(0.0);
                // People walking away, and those leaving past a distance,
                // take no notice of the robot.
                let ignoring = p.walking_away()
                    || (p.intention == Intention::Leave && d > a.leaving_ignore_distance as f32);
                let bearing = p.pos[0].atan2(p.pos[1]);
                let looked_at = angle_diff(bearing, ryaw).abs() < 0.35
                    && matches!(action, Action::Look | Action::Wave);
                // A wave is seen by those whose head is towards the robot,
                // and heard ("Hello") close by.
                let waved_at =
                    action == Action::Wave && (p.sees_robot() || d < a.wave_hear_distance as f32);
                let look = if looked_at {
                    a.look_gain as f32 * (1.0 - d / a.look_range as f32).max(0.0)
                } else {
                    0.0
                };
                let wave = if waved_at {
                    a.wave_gain as f32 * (1.0 - d / a.wave_range as f32).max(0.0) * 2.0
                        / b.actions.wave as f32
                } else {
                    0.0
                };
                // A hand held out invites those who see it, less than a wave.
                let hand = if action == Action::Handshake && p.sees_robot() {
                    a.hand_gain as f32 * (1.0 - d / a.wave_range as f32).max(0.0)
                } else {
                    0.0
                };
                let (look, wave) = (look, wave + hand);
                if !ignoring {
                    if p.unwelcome() {
                        // Unwelcome: it costs attention and goodwill.
                        let push = (look + wave) * DT;
                        p.attention -= push * a.unwelcome_loss as f32;
                        p.annoyance += push * a.annoyance_gain as f32;
                    } else {
                        p.attention += (look + wave) * (1.0 - p.annoyance) * DT;
                    }
                }
                p.attention = p.attention.clamp(0.0, 1.0);
                p.annoyance = p.annoyance.clamp(0.0, 1.0);
            }
            // Engagement.
            let p = &self.people[idx];
            let can_engage = p.hands_free()
                && !p.intention.busy()
                && matches!(
                    p.intention,
                    Intention::PassBy | Intention::Approach | Intention::Talk | Intention::Leave
                );
            if can_engage
                && p.annoyance < 0.5
                && p.attention > a.engage_threshold as f32
                && p.distance() < 5.0
                && !(p.intention == Intention::Leave
                    && p.distance() > a.leaving_ignore_distance as f32)
            {
                self.set_intention(idx, Intention::Engaged, rng, b);
            }
            self.move_person(idx, rng, b);
        }
        // Those who left are forgotten; talking groups face each other.
        self.people.retain(|p| !p.gone);
    }

    fn move_person(&mut self, idx: usize, rng: &mut ChaCha8Rng, b: &Behaviour) {
        let turn = b.motion.turn_rate as f32 * DT;
        let group_centre = self.people[idx].group.map(|g| {
            let mates: Vec<&Person> = self.people.iter().filter(|q| q.group == Some(g)).collect();
            let n = mates.len() as f32;
            [
                mates.iter().map(|q| q.pos[0]).sum::<f32>() / n,
                mates.iter().map(|q| q.pos[1]).sum::<f32>() / n,
            ]
        });
        let p = &mut self.people[idx];
        let dx = [p.target[0] - p.pos[0], p.target[1] - p.pos[1]];
        let dist = (dx[0] * dx[0] + dx[1] * dx[1]).sqrt();
        let step = p.speed * DT;
        p.moving = dist > 0.05 && !p.sitting;
        let arrived = dist <= step.max(0.05);
        if p.moving {
            let m = step.min(dist) / dist;
            p.pos[0] += dx[0] * m;
            p.pos[1] += dx[1] * m;
            let want = yaw_towards([0.0, 0.0], dx);
            p.body_yaw += angle_diff(want, p.body_yaw).clamp(-turn * 2.0, turn * 2.0);
            p.gait += step * 6.0;
        }
        let to_robot = p.yaw_to_robot();
        // What the head looks at.
        let head_goal = match p.intention {
            Intention::WorkLaptop if p.sitting => p.body_yaw,
            Intention::Talk if !p.moving => {
                group_centre.map_or(p.body_yaw, |c| yaw_towards(p.pos, c))
            }
            _ if p.attention > 0.4
                || p.intention == Intention::Engaged
                || p.hands == Hands::Camera =>
            {
                to_robot
            }
            _ => p.body_yaw,
        };
        p.head_yaw += angle_diff(head_goal, p.head_yaw).clamp(-turn, turn);
        // Keep the head within the neck's reach of the body.
        let lim = 1.3;
        let rel = angle_diff(p.head_yaw, p.body_yaw);
        if rel.abs() > lim {
            p.body_yaw += rel - rel.signum() * lim;
        }
        p.hand_up = (p.hand_up - DT * 0.8).max(0.0);
        if !arrived {
            return;
        }
        // At the target: the intention's activity, then what comes next.
        let intention = p.intention;
        match intention {
            Intention::PassBy | Intention::Carry | Intention::Leave => p.gone = true,
            Intention::Approach
            | Intention::Engaged
            | Intention::Photo
            | Intention::Phone
            | Intention::Talk
            | Intention::WorkLaptop => {
                if p.timer <= 0.0 && !p.sitting && intention != Intention::Engaged {
                    let a = &b.activities;
                    p.timer = match intention {
                        Intention::Approach => {
                            rng.random_range(span(a.approach_min, a.approach_max))
                        }
                        Intention::Photo => rng.random_range(span(a.photo_min, a.photo_max)),
                        Intention::Phone | Intention::Talk => {
                            rng.random_range(span(a.phone_talk_min, a.phone_talk_max))
                        }
                        _ => p.timer,
                    };
                }
                if intention == Intention::WorkLaptop && !p.sitting {
                    p.sitting = true;
                    p.hands = Hands::Laptop;
                    if let Some(s) =
                        self.place.work_spots.iter().find(|s| {
                            (s[0] - p.pos[0]).abs() < 0.1 && (s[1] - p.pos[1]).abs() < 0.1
                        })
                    {
                        p.body_yaw = s[2];
                        p.head_yaw = s[2];
                    }
                }
                if matches!(
                    intention,
                    Intention::Approach | Intention::Engaged | Intention::Photo
                ) {
                    p.body_yaw += angle_diff(to_robot, p.body_yaw).clamp(-turn, turn);
                }
                if intention == Intention::Photo {
                    p.hands = Hands::Camera;
                }
                p.timer -= DT;
                if p.timer <= 0.0 {
                    if p.hands == Hands::Laptop {
                        p.hands = Hands::Free;
                    }
                    self.set_intention(idx, Intention::Leave, rng, b);
                }
            }
        }
    }

    fn tick_robot(&mut self) {
        let r = &mut self.robot;
        let turn = 1.6 * DT;
        r.yaw += (r.target[0] - r.yaw).clamp(-turn, turn);
        r.pitch += (r.target[1] - r.pitch).clamp(-turn, turn);
        r.elapsed += DT;
        if let Some(id) = r.tracking {
            if let Some(p) = self.people.iter().find(|p| p.id == id) {
                self.robot.target = self.head_towards(p);
            }
        }
    }

    /// The head's yaw and pitch towards a person's face, within Pepper's
    /// range.
    pub fn head_towards(&self, p: &Person) -> [f32; 2] {
        let yaw = p.pos[0].atan2(p.pos[1]).clamp(-HEAD_YAW_MAX, HEAD_YAW_MAX);
        let d = p.distance().max(0.3);
        let floor = self.place.floor_at(p.pos[0], p.pos[1]);
        let pitch = ((floor + p.head_height() - 1.1) / d)
            .atan()
            .clamp(HEAD_PITCH[0], HEAD_PITCH[1]);
        [yaw, pitch]
    }

    /// Turns the head at once towards the nearest person's face, or ahead
    /// when nobody is there (a scenario's first view of its scene).
    pub fn face_scene(&mut self) {
        let head = self.nearest().map_or([0.0, 0.0], |p| self.head_towards(p));
        self.robot.yaw = head[0];
        self.robot.pitch = head[1];
        self.robot.target = head;
    }

    /// The person nearest the robot, if any.
    pub fn nearest(&self) -> Option<&Person> {
        self.people
            .iter()
            .filter(|p| !p.gone)
            .min_by(|a, b| a.distance().total_cmp(&b.distance()))
    }

    /// Begins an action: where the head goes and whom it tracks.
    pub fn start_action(&mut self, action: Action, rng: &mut ChaCha8Rng, b: &Behaviour) {
        self.robot.action = action;
        self.robot.elapsed = 0.0;
        self.robot.tracking = None;
        self.robot.offered = None;
        match action {
            Action::Wait => {
                // A random glance over the scene in front (the paper: a
                // random head orientation "from the allowable range"; it
                // gives no range, and the real logs' 30 % of handshakes
                // taken right after a wait say people stayed in view).
                self.robot.target = [
                    rng.random_range(-WAIT_YAW..WAIT_YAW),
                    rng.random_range(HEAD_PITCH[0]..HEAD_PITCH[1]) * 0.3,
                ];
                // Except that someone in reach holds the gaze, as Pepper's
                // basic awareness keeps a person in its nearest engagement
                // zone in view: a wait must not turn away from the one
                // person a handshake could be for.
                if let Some(p) = self
                    .nearest()
                    .filter(|p| p.distance() <= b.handshake.reach as f32)
                {
                    self.robot.tracking = Some(p.id);
                }
            }
            Action::Look | Action::Wave | Action::Handshake => {
                if action == Action::Handshake {
                    let r = b.handshake.offer_reach as f32;
                    self.robot.offered = Some(
                        self.people
                            .iter()
                            .filter(|p| !p.gone && p.distance() <= r)
                            .map(|p| p.id)
                            .collect(),
                    );
                }
                // Awareness finds the nearest person within 5 m; else the head returns ahead.
                match self.nearest().filter(|p| p.distance() < 5.0).map(|p| p.id) {
                    Some(id) => self.robot.tracking = Some(id),
                    None if action == Action::Look => self.robot.target = [0.0, 0.0],
                    None => {}
                }
            }
        }
    }

    /// A hand held out that nobody took: awkward for the one it was held
    /// out to (person `to`, if any) and for those who saw it.
    fn hand_refused(&mut self, to: usize, b: &Behaviour) {
        let a = &b.attention;
        for (k, p) in self.people.iter_mut().enumerate() {
            if p.gone {
                continue;
            }
            if k == to {
                p.attention *= 0.8;
            }
            if p.sees_robot() && p.distance() < a.wave_range as f32 {
                p.annoyance = (p.annoyance + a.refused_annoyance as f32).min(1.0);
            }
        }
    }

    /// The handshake's outcome: the touch reading, or −1.
    pub fn resolve_handshake(&mut self, rng: &mut ChaCha8Rng, b: &Behaviour) -> f64 {
        let h = &b.handshake;
        let candidate = self
            .people
            .iter()
            .enumerate()
            .filter(|(_, p)| {
                !p.gone
                    && p.distance() <= h.reach as f32
                    && self
                        .robot
                        .offered
                        .as_ref()
                        .is_none_or(|o| o.contains(&p.id))
            })
            .min_by(|a, b| a.1.distance().total_cmp(&b.1.distance()))
            .map(|(i, _)| i);
        let Some(i) = candidate else {
            self.hand_refused(usize::MAX, b);
            return -1.0;
        };
        let p = &self.people[i];
        let able = p.hands_free()
            && !p.intention.busy()
            && p.facing_robot(h.facing_deg as f32)
            && p.intention != Intention::Leave;
        // Someone who stands in reach facing the robot with a free hand may
        // take it even unengaged (as people do when a hand is held out to
        // them); annoyance spoils it.
        let chance = if !able {
            0.0
        } else if p.intention == Intention::Engaged {
            h.take_chance
        } else {
            h.casual_take_chance
        } * (1.0 - p.annoyance as f64);
        if rng.random_bool(chance) {
            let stays = rng.random_bool(h.stay_chance);
            let p = &mut self.people[i];
            p.hand_up = 1.5;
            if stays {
                // Greeted, and glad to stay for more.
                p.attention = 0.9;
                p.timer =
                    rng.random_range(b.attention.patience_min..b.attention.patience_max) as f32;
                p.intention = Intention::Engaged;
            } else {
                // Greeted; they go on their way at once.
                p.attention = 0.3;
                p.timer = 0.1;
                p.intention = Intention::Approach;
            }
            rng.random_range(h.touch_min..h.touch_max).round()
        } else {
            self.hand_refused(i, b);
            -1.0
        }
    }
}
