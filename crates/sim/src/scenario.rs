//! The scenario catalogue: named, seeded situations that reproduce each case
//! of the paper's Figs. 5–7 and §VII.A–C, for pictures and held-out test
//! sets. Each sets up a place and its people (no one else arrives), and
//! proposes a sequence of robot actions to play while it runs.

use mdqn_env::Action;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::config::Behaviour;
use crate::person::{yaw_towards, Hands, Intention};
use crate::place::{Place, PlaceKind};
use crate::world::World;

/// A catalogued situation.
pub struct Scenario {
    /// Name (`standing-in-front`, …).
    pub name: &'static str,
    /// Which figure or section of the paper it reproduces.
    pub paper: &'static str,
    /// What happens.
    pub description: &'static str,
    /// Where.
    pub place: PlaceKind,
    /// Steps it lasts.
    pub steps: usize,
    /// Actions the robot plays, by step (cycled).
    pub actions: &'static [Action],
    setup: fn(&mut World, &mut ChaCha8Rng, &Behaviour),
    on_step: Option<fn(usize, &mut World, &mut ChaCha8Rng, &Behaviour)>,
}

impl Scenario {
    /// Sets the world up.
    pub fn setup(&self, w: &mut World, rng: &mut ChaCha8Rng, b: &Behaviour) {
        w.arrivals = false;
        (self.setup)(w, rng, b);
    }

    /// Events before step `step` (1-based).
    pub fn before_step(&self, step: usize, w: &mut World, rng: &mut ChaCha8Rng, b: &Behaviour) {
        if let Some(f) = self.on_step {
            f(step, w, rng, b);
        }
    }

    /// The scripted action of a step (1-based).
    pub fn action(&self, step: usize) -> Action {
        self.actions[(step - 1) % self.actions.len()]
    }
}

fn person_at(
    w: &mut World,
    rng: &mut ChaCha8Rng,
    b: &Behaviour,
    pos: [f32; 2],
    intention: Intention,
) -> usize {
    let p = w.make_person(rng, b, pos, pos, intention);
    w.add_person(p);
    w.people.len() - 1
}

fn face_robot(w: &mut World, i: usize) {
    let y = w.people[i].yaw_to_robot();
    w.people[i].body_yaw = y;
    w.people[i].head_yaw = y;
}

use Action::{Handshake as S, Look as L, Wait as W, Wave as H};

/// Every scenario.
pub static CATALOGUE: &[Scenario] = &[
    Scenario {
        name: "standing-in-front",
        paper: "Fig. 5(a)",
        description: "a person stands right in front of the robot, facing it, hands free, engaged",
        place: PlaceKind::CommonRoom,
        steps: 4,
        actions: &[W, L, S, W],
        setup: |w, rng, b| {
            let d = rng.random_range(0.7..1.0);
            let pos = [rng.random_range(-0.15..0.15), d];
            let i = person_at(w, rng, b, pos, Intention::Engaged);
            face_robot(w, i);
            w.people[i].attention = 0.85;
            w.people[i].timer = rng.random_range(b.attention.patience_min..b.attention.patience_max) as f32;
        },
        on_step: None,
    },
    Scenario {
        name: "nobody",
        paper: "Fig. 5(b), Fig. 6 A",
        description: "nobody in the scene",
        place: PlaceKind::Cafeteria,
        steps: 4,
        actions: &[W, L, H, W],
        setup: |_, _, _| {},
        on_step: None,
    },
    Scenario {
        name: "laptop",
        paper: "Fig. 5(c), §VII.A",
        description: "a person works on a laptop at a table, busy",
        place: PlaceKind::CommonRoom,
        steps: 4,
        actions: &[W, L, H, S],
        setup: |w, rng, b| {
            // The seat facing the robot, so that the laptop is in view.
            let s = w.place.work_spots[1];
            let i = person_at(w, rng, b, [s[0], s[1]], Intention::WorkLaptop);
            let p = &mut w.people[i];
            p.sitting = true;
            p.hands = Hands::Laptop;
            p.body_yaw = s[2];
            p.head_yaw = s[2] + 0.1;
            p.timer = 600.0;
        },
        on_step: None,
    },
    Scenario {
        name: "carrying",
        paper: "Fig. 5(d), §VII.A",
        description: "a person carrying a box with both hands walks up and stops in front of the robot",
        place: PlaceKind::Cafeteria,
        steps: 4,
        actions: &[W, L, S, W],
        setup: |w, rng, b| {
            let pos = [rng.random_range(-0.8..0.8), 2.8];
            let i = person_at(w, rng, b, pos, Intention::Approach);
            let p = &mut w.people[i];
            // Walks up with the box and stands in front, hands full.
            p.hands = Hands::Box;
            p.target = [rng.random_range(-0.2..0.2), rng.random_range(0.9..1.2)];
            p.speed = 0.7;
            p.body_yaw = yaw_towards(p.pos, p.target);
            p.head_yaw = p.body_yaw;
            p.attention = 0.3;
        },
        on_step: None,
    },
    Scenario {
        name: "group-walking-away",
        paper: "Fig. 5(e), §VII.B",
        description: "a group of three walks away from the robot",
        place: PlaceKind::Cafeteria,
        steps: 4,
        actions: &[L, L, H, L],
        setup: |w, rng, b| {
            for k in 0..3 {
                let x = -0.6 + 0.6 * k as f32;
                let i = person_at(w, rng, b, [x, 0.9 + 0.25 * k as f32], Intention::Leave);
                let p = &mut w.people[i];
                p.target = [x - 3.0, 8.6];
                p.speed = 0.6;
                p.group = Some(1);
                p.body_yaw = yaw_towards(p.pos, p.target);
                p.head_yaw = p.body_yaw;
                p.attention = 0.05;
            }
        },
        on_step: None,
    },
    Scenario {
        name: "coming-downstairs",
        paper: "Fig. 5(f), §VII.B",
        description: "a person comes down the stairs towards the robot, free, looking at it",
        place: PlaceKind::Reception,
        steps: 5,
        actions: &[L, H, H, S, W],
        setup: |w, rng, b| {
            // On the lower steps, coming down slowly.
            let i = person_at(w, rng, b, [-1.7, 4.0], Intention::Approach);
            let p = &mut w.people[i];
            p.target = [-0.5, 1.8];
            p.speed = 0.5;
            p.body_yaw = yaw_towards(p.pos, p.target);
            p.head_yaw = p.yaw_to_robot();
            p.attention = 0.5;
        },
        on_step: None,
    },
    Scenario {
        name: "looking-around",
        paper: "Fig. 5(g), Fig. 6 E, §VII.C",
        description: "a free person stands at a few metres with the head turned away from the robot",
        place: PlaceKind::Reception,
        steps: 4,
        actions: &[W, W, L, H],
        setup: |w, rng, b| {
            // Standing about (not come for the robot, which would turn
            // them towards it), the head turned away.
            let pos = [rng.random_range(-0.6..0.6), rng.random_range(2.0..2.8)];
            let i = person_at(w, rng, b, pos, Intention::Talk);
            let p = &mut w.people[i];
            p.body_yaw = p.yaw_to_robot() + 0.9;
            p.head_yaw = p.yaw_to_robot() + 1.4;
            p.attention = 0.05;
            p.timer = 40.0;
        },
        on_step: Some(|_, w, _, _| {
            for p in &mut w.people {
                p.attention = p.attention.min(0.3);
            }
        }),
    },
    Scenario {
        name: "photo",
        paper: "Fig. 5(h), Fig. 3(b), §VII.A",
        description: "a person stands in front of the robot taking its picture",
        place: PlaceKind::CommonRoom,
        steps: 4,
        actions: &[W, S, L, W],
        setup: |w, rng, b| {
            let pos = [rng.random_range(-0.3..0.3), rng.random_range(1.0..1.6)];
            let i = person_at(w, rng, b, pos, Intention::Photo);
            face_robot(w, i);
            let p = &mut w.people[i];
            p.hands = Hands::Camera;
            p.timer = 30.0;
        },
        on_step: None,
    },
    Scenario {
        name: "events-a-to-e",
        paper: "Fig. 6 (A–E)",
        description: "nobody (A); two people appear (B); the robot waves (C); a handshake (D); the head turns away (E)",
        place: PlaceKind::Reception,
        steps: 6,
        actions: &[W, L, H, H, S, L],
        setup: |_, _, _| {},
        on_step: Some(|step, w, rng, b| match step {
            2 => {
                for (k, x) in [(0, 3.2f32), (1, 3.7)] {
                    let p = w.make_person(rng, b, [x, 5.8 + k as f32 * 0.4], [0.15 * (1 - 2 * k) as f32 + 0.0, 1.9 + k as f32 * 0.5], Intention::Approach);
                    w.add_person(p);
                }
            }
            4 => {
                // The first has noticed the robot and comes close.
                if let Some(p) = w.people.first_mut() {
                    p.attention = 0.9;
                    p.intention = Intention::Engaged;
                    p.target = [0.05, 0.85];
                    p.timer = 30.0;
                }
            }
            6 => {
                // E: the head turns away.
                // They turn to each other and talk: heads away from the robot.
                for p in &mut w.people {
                    p.attention = 0.0;
                    p.intention = Intention::Talk;
                    p.group = Some(99);
                    p.target = p.pos;
                    p.timer = 30.0;
                    p.body_yaw = p.yaw_to_robot() + 1.2;
                    p.head_yaw = p.body_yaw;
                }
            }
            _ => {}
        }),
    },
    Scenario {
        name: "passing-by",
        paper: "§VII.B",
        description: "people walk across the room without paying attention",
        place: PlaceKind::Cafeteria,
        steps: 4,
        actions: &[L, L, W, L],
        setup: |w, rng, b| {
            for k in 0..2 {
                let z = 2.5 + 1.5 * k as f32;
                let i = person_at(w, rng, b, [-2.5 + k as f32, z], Intention::PassBy);
                let p = &mut w.people[i];
                p.speed = 0.9;
                p.target = [4.6, z + 0.5];
                p.body_yaw = yaw_towards(p.pos, p.target);
                p.head_yaw = p.body_yaw;
            }
        },
        on_step: None,
    },
    Scenario {
        name: "phone",
        paper: "§VII.A",
        description: "a person on the phone stands near the robot",
        place: PlaceKind::Reception,
        steps: 4,
        actions: &[W, L, S, W],
        setup: |w, rng, b| {
            let i = person_at(w, rng, b, [0.4, 1.5], Intention::Phone);
            face_robot(w, i);
            w.people[i].head_yaw += 0.5;
            w.people[i].timer = 40.0;
        },
        on_step: None,
    },
    Scenario {
        name: "talking-group",
        paper: "§VII.C",
        description: "two people talk to each other a few metres away",
        place: PlaceKind::CommonRoom,
        steps: 4,
        actions: &[W, L, H, L],
        setup: |w, rng, b| {
            let a = person_at(w, rng, b, [-0.5, 2.6], Intention::Talk);
            let c = person_at(w, rng, b, [0.4, 2.7], Intention::Talk);
            for (i, j) in [(a, c), (c, a)] {
                let y = yaw_towards(w.people[i].pos, w.people[j].pos);
                w.people[i].body_yaw = y;
                w.people[i].head_yaw = y;
                w.people[i].group = Some(7);
                w.people[i].timer = 60.0;
            }
        },
        on_step: None,
    },
];

/// A scenario by name.
pub fn find(name: &str) -> Option<&'static Scenario> {
    CATALOGUE.iter().find(|s| s.name == name)
}

/// The catalogue's names, in its order, comma-separated (for messages).
pub fn names() -> String {
    let names: Vec<&str> = CATALOGUE.iter().map(|s| s.name).collect();
    names.join(", ")
}

/// The place of a scenario.
pub fn place_of(s: &Scenario) -> Place {
    Place::new(s.place)
}
