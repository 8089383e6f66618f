//! The simulator: the behaviour model's rules, determinism, the depth
//! model, the ground truth of the catalogue, the behaviour file.

use mdqn_env::{Action, Environment};
use mdqn_sim::person::{Hands, Intention};
use mdqn_sim::place::{Place, PlaceKind};
use mdqn_sim::world::World;
use mdqn_sim::{scenario, Behaviour, FramesAt, SimConfig, Simulator};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn world_with(
    intention: Intention,
    hands: Hands,
    pos: [f32; 2],
    face_robot: bool,
) -> (World, Behaviour) {
    let b = Behaviour::default();
    let mut w = World::new(Place::new(PlaceKind::CommonRoom), 12.0);
    w.arrivals = false;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut p = w.make_person(&mut rng, &b, pos, pos, intention);
    p.hands = hands;
    if face_robot {
        p.body_yaw = p.yaw_to_robot();
        p.head_yaw = p.body_yaw;
    }
    p.attention = if intention == Intention::Engaged {
        0.9
    } else {
        0.1
    };
    p.timer = 100.0;
    w.add_person(p);
    (w, b)
}

fn handshake_successes(
    intention: Intention,
    hands: Hands,
    pos: [f32; 2],
    trials: u64,
) -> (u64, Vec<f64>) {
    let mut ok = 0;
    let mut readings = Vec::new();
    for seed in 0..trials {
        let (mut w, b) = world_with(intention, hands, pos, true);
        let r = w.resolve_handshake(&mut ChaCha8Rng::seed_from_u64(seed), &b);
        if r > 0.0 {
            ok += 1;
            readings.push(r);
        } else {
            assert_eq!(r, -1.0);
        }
    }
    (ok, readings)
}

#[test]
fn an_engaged_person_in_reach_takes_the_hand() {
    let (ok, readings) = handshake_successes(Intention::Engaged, Hands::Free, [0.1, 0.85], 200);
    assert!(ok >= 160, "{ok}/200 handshakes taken");
    let b = Behaviour::default();
    assert!(readings
        .iter()
        .all(|&r| r >= b.handshake.touch_min && r <= b.handshake.touch_max));
}

#[test]
fn a_person_with_both_hands_full_or_a_camera_does_not() {
    for hands in [Hands::Box, Hands::Camera, Hands::Phone] {
        let (ok, _) = handshake_successes(Intention::Engaged, hands, [0.0, 0.9], 100);
        assert_eq!(ok, 0, "{hands:?}");
    }
    // Out of reach nobody takes it either.
    let (ok, _) = handshake_successes(Intention::Engaged, Hands::Free, [0.0, 2.0], 100);
    assert_eq!(ok, 0);
}

#[test]
fn a_person_leaving_does_not_come_back_when_waved_at_from_far() {
    let (mut w, b) = world_with(Intention::Leave, Hands::Free, [0.5, 3.2], false);
    w.people[0].target = [3.4, 6.0];
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let d0 = w.people[0].distance();
    for _ in 0..5 {
        w.start_action(Action::Wave, &mut rng, &b);
        for _ in 0..35 {
            w.tick(&mut rng, &b);
        }
    }
    match w.people.first() {
        None => {} // gone through the exit
        Some(p) => {
            assert_eq!(p.intention, Intention::Leave);
            assert!(p.distance() > d0);
        }
    }
}

#[test]
fn waving_at_a_free_person_nearby_engages_them() {
    let mut engaged = 0;
    for seed in 0..10 {
        let (mut w, b) = world_with(Intention::Approach, Hands::Free, [0.4, 2.0], true);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for _ in 0..3 {
            w.start_action(Action::Wave, &mut rng, &b);
            for _ in 0..35 {
                w.tick(&mut rng, &b);
            }
        }
        if w.people
            .first()
            .is_some_and(|p| p.intention == Intention::Engaged || p.attention > 0.6)
        {
            engaged += 1;
        }
    }
    assert!(engaged >= 8, "{engaged}/10 engaged after three waves");
    // Waiting does not.
    let (mut w, b) = world_with(Intention::Approach, Hands::Free, [0.4, 2.0], true);
    w.people[0].attention = 0.1;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for _ in 0..3 {
        w.start_action(Action::Wait, &mut rng, &b);
        for _ in 0..30 {
            w.tick(&mut rng, &b);
        }
    }
    assert!(w
        .people
        .first()
        .is_none_or(|p| p.intention != Intention::Engaged));
}

fn run(seed: u64, steps: usize) -> Vec<(Vec<u16>, Vec<u16>, f64)> {
    let mut sim = Simulator::new(SimConfig {
        seed,
        steps_per_episode: 100,
        ..SimConfig::default()
    })
    .unwrap();
    sim.reset(2).unwrap();
    (0..steps)
        .map(|i| {
            let o = sim.step(Action::ALL[i % 4]).unwrap();
            (
                o.observation.gray[7].pixels.clone(),
                o.observation.depth[3].pixels.clone(),
                o.raw_reward,
            )
        })
        .collect()
}

#[test]
fn deterministic_given_the_seed_on_any_number_of_threads() {
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(|| run(5, 4));
    let two = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap()
        .install(|| run(5, 4));
    assert!(
        one == two,
        "the same seed gave different steps on 1 and 2 threads"
    );
    assert!(
        run(6, 1) != one[..1].to_vec(),
        "another seed gives another day"
    );
}

#[test]
fn depth_has_the_sensors_range_and_invalid_pixels() {
    let mut sim = Simulator::new(SimConfig {
        scenario: Some("standing-in-front".into()),
        seed: 4,
        ..SimConfig::default()
    })
    .unwrap();
    sim.reset(0).unwrap();
    let o = sim.step(Action::Look).unwrap();
    let p = sim.world().people[0].clone();
    let d = &o.observation.depth[7];
    assert_eq!((d.width, d.height, d.bits), (320, 240, 16));
    // Every reading lies in the sensor's range (a quantisation step of slack).
    assert!(d
        .pixels
        .iter()
        .all(|&v| v == 0 || (480..=4100).contains(&v)));
    // The person in front is seen at their distance (the robot tracks them).
    let mut near: Vec<u16> = d
        .pixels
        .iter()
        .copied()
        .filter(|&v| v > 0 && v < 1500)
        .collect();
    near.sort_unstable();
    assert!(near.len() > 2000, "{} close readings", near.len());
    let median = near[near.len() / 2] as f32 / 1000.0;
    assert!(
        (median - p.distance()).abs() < 0.3,
        "median {median} m, person at {} m",
        p.distance()
    );
    // Holes: edges and dark surfaces lose readings; nothing beyond 4 m reads.
    let zeros = d.pixels.iter().filter(|&&v| v == 0).count();
    assert!(zeros > 500, "{zeros} invalid pixels");
    // The nobody scenario in the cafeteria: the far wall (9 m) gives no reading.
    let mut sim = Simulator::new(SimConfig {
        scenario: Some("nobody".into()),
        seed: 1,
        ..SimConfig::default()
    })
    .unwrap();
    sim.reset(0).unwrap();
    sim.world_mut().robot.target = [0.0, 0.0];
    let o = sim.step(Action::Look).unwrap();
    let d = &o.observation.depth[7];
    let centre_row = &d.pixels[120 * 320 + 100..120 * 320 + 220];
    assert!(
        centre_row.iter().all(|&v| v == 0),
        "far wall read: {centre_row:?}"
    );
    // Grey frames are not noise-free: two frames of a still scene differ.
    let g = &o.observation.gray;
    assert!(g[6].pixels != g[7].pixels);
}

#[test]
fn the_catalogue_has_its_ground_truth() {
    let want = [
        ("standing-in-front", "S"),
        ("nobody", "W"),
        ("laptop", "W"),
        ("carrying", "W"),
        ("group-walking-away", "W"),
        ("photo", "WL"),
    ];
    for (name, letters) in want {
        let mut sim = Simulator::new(SimConfig {
            scenario: Some(name.into()),
            seed: 2,
            ..SimConfig::default()
        })
        .unwrap();
        let (_, truth) = sim.reset(0).unwrap();
        assert_eq!(truth.unwrap().appropriate.letters(), letters, "{name}");
    }
    // Looking around: look is appropriate; coming down the stairs: wave.
    let first = |name: &str, action: Action| {
        let mut sim = Simulator::new(SimConfig {
            scenario: Some(name.into()),
            seed: 2,
            ..SimConfig::default()
        })
        .unwrap();
        sim.reset(0).unwrap();
        sim.step(action).unwrap().truth.unwrap().appropriate
    };
    assert!(first("looking-around", Action::Look).contains(Action::Look));
    // Coming down the stairs: wave at first sight; a look engages them,
    // and a step later they stand in reach for a handshake.
    let mut sim = Simulator::new(SimConfig {
        scenario: Some("coming-downstairs".into()),
        seed: 2,
        ..SimConfig::default()
    })
    .unwrap();
    let (_, truth) = sim.reset(0).unwrap();
    assert!(truth.unwrap().appropriate.contains(Action::Wave));
    assert!(first("coming-downstairs", Action::Look).contains(Action::Handshake));
    assert_eq!(scenario::CATALOGUE.len(), 12);
}

#[test]
fn the_judge_reads_what_the_frame_shows() {
    use mdqn_sim::render::{coverage, Camera, Scene};
    let mut sim = Simulator::new(SimConfig {
        scenario: Some("standing-in-front".into()),
        seed: 3,
        ..SimConfig::default()
    })
    .unwrap();
    let (_, truth) = sim.reset(0).unwrap();
    assert_eq!(truth.unwrap().appropriate.letters(), "S");
    let cov = |w: &mdqn_sim::world::World| {
        coverage(
            &Scene {
                place: &w.place,
                people: &w.people,
                head: [w.robot.yaw, w.robot.pitch],
                light: w.light(),
            },
            Camera::GRAY,
        )[0]
    };
    // The scene's first view is of the person's face, whole.
    let c = cov(sim.world());
    assert!(c.face > 3 * c.hair && c.body > 5000, "{c:?}");
    // Turned round: the back of the head; no handshake for a back.
    sim.world_mut().people[0].head_yaw += std::f32::consts::PI;
    sim.world_mut().people[0].body_yaw += std::f32::consts::PI;
    let c = cov(sim.world());
    assert!(c.hair > 3 * c.face, "{c:?}");
    assert!(!sim.truth().appropriate.contains(Action::Handshake));
    // The head turned away from the person: nobody in view, though they
    // stand within reach.
    sim.world_mut().people[0].head_yaw -= std::f32::consts::PI;
    sim.world_mut().people[0].body_yaw -= std::f32::consts::PI;
    sim.world_mut().robot.yaw = 1.6;
    assert_eq!(cov(sim.world()).total(), 0);
    let t = sim.truth();
    assert_eq!(
        (t.appropriate.letters().as_str(), t.reason.as_str()),
        ("W", "nobody in view")
    );
}

#[test]
fn behaviour_files_override_and_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("b.toml");
    std::fs::write(&p, "[handshake]\ntake_chance = 0.5\n").unwrap();
    let b = Behaviour::from_file(&p).unwrap();
    assert_eq!(b.handshake.take_chance, 0.5);
    assert_eq!(b.handshake.reach, Behaviour::default().handshake.reach);
    // The error of a file holding `text`.
    let refused = |text: &str| {
        std::fs::write(&p, text).unwrap();
        Behaviour::from_file(&p).unwrap_err().to_string()
    };
    let e = refused("[handshake]\ntake_chanse = 0.5\n");
    assert!(e.contains("b.toml") && e.contains("take_chanse"), "{e}");
    let e = refused("[intentions]\napproach_hands_full = 1.5\n");
    assert!(
        e.contains("b.toml") && e.contains("intentions.approach_hands_full = 1.5"),
        "{e}"
    );
    let e = refused("[activities]\nphoto_min = 9.0\n");
    assert!(
        e.contains("b.toml") && e.contains("activities.photo_min = 9"),
        "{e}"
    );
    let e = refused("[activities]\nphoto_max = inf\n");
    assert!(e.contains("activities.photo_max = inf"), "{e}");
    let e = refused("[motion]\ntalk_distance_max = 2.0\n");
    assert!(e.contains("motion.talk_distance_max = 2"), "{e}");
    let e = refused("[motion]\nphoto_distance_min = 0\n");
    assert!(e.contains("motion.photo_distance_min = 0"), "{e}");
    let e = refused("[motion]\nphone_distance_max = 0.5\n");
    assert!(e.contains("motion.phone_distance_max = 0.5"), "{e}");
    let e = refused("[motion]\nfront_angle_max = 0\n");
    assert!(e.contains("motion.front_angle_max = 0: radians"), "{e}");
    let e = refused("[motion]\nsideways_max = nan\n");
    assert!(e.contains("motion.sideways_max = NaN: metres"), "{e}");
    // A value that is 0 once drawn in f32 is refused too.
    let e = refused("[motion]\nsideways_max = 1e-50\n");
    assert!(e.contains("motion.sideways_max = 0.0000"), "{e}");
    let e = refused("[motion]\nstop_distance_max = 0.5\n");
    assert!(e.contains("motion.stop_distance_max = 0.5"), "{e}");
    assert_eq!(Behaviour::default().check(), Ok(()));
}

/// `b` with every arrival alone and coming for `intention`.
fn only(b: &Behaviour, intention: Intention) -> Behaviour {
    let mut b = b.clone();
    let i = &mut b.intentions;
    for (w, k) in [
        (&mut i.pass_by, Intention::PassBy),
        (&mut i.approach, Intention::Approach),
        (&mut i.work_laptop, Intention::WorkLaptop),
        (&mut i.carry, Intention::Carry),
        (&mut i.phone, Intention::Phone),
        (&mut i.photo, Intention::Photo),
        (&mut i.talk, Intention::Talk),
    ] {
        *w = if k == intention { 1.0 } else { 0.0 };
    }
    b.arrivals.group_chance = 0.0;
    b
}

/// For 20 arrivals of people who all come for `intention`, alone, the
/// seconds each holds `hands` before leaving.
fn seconds_holding(b: &Behaviour, intention: Intention, hands: Hands) -> Vec<f32> {
    let b = only(b, intention);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    (0..20)
        .map(|_| {
            let mut w = World::new(Place::new(PlaceKind::CommonRoom), 12.0);
            w.arrivals = false;
            w.spawn(&mut rng, &b);
            let mut held = 0.0;
            for _ in 0..6000 {
                w.tick(&mut rng, &b);
                let p = &w.people[0];
                if p.gone || p.intention == Intention::Leave {
                    break;
                }
                if p.hands == hands {
                    held += mdqn_sim::world::DT;
                }
            }
            held
        })
        .collect()
}

#[test]
fn people_take_pictures_and_work_for_as_long_as_the_behaviour_says() {
    let mut b = Behaviour::default();
    b.activities.photo_min = 20.0;
    b.activities.photo_max = 25.0;
    b.activities.laptop_min = 30.0;
    b.activities.laptop_max = 40.0;
    for s in seconds_holding(&b, Intention::Photo, Hands::Camera) {
        assert!((19.9..25.2).contains(&s), "camera up for {s} s");
    }
    for s in seconds_holding(&b, Intention::WorkLaptop, Hands::Laptop) {
        assert!((29.9..40.2).contains(&s), "at the laptop for {s} s");
    }
}

#[test]
fn people_stand_where_the_behaviour_says() {
    let mut b = Behaviour::default();
    b.motion.photo_distance_min = 3.0;
    b.motion.photo_distance_max = 3.5;
    b.motion.talk_distance_min = 6.0;
    b.motion.talk_distance_max = 6.5;
    b.motion.phone_distance_min = 4.0;
    b.motion.phone_distance_max = 4.5;
    b.motion.front_angle_max = 0.05;
    b.motion.sideways_max = 0.5;
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    for (intention, lo, hi) in [
        (Intention::Photo, 3.0, 3.5),
        (Intention::Talk, 6.0, 6.5),
        (Intention::Phone, 4.0, 4.5),
    ] {
        let b = only(&b, intention);
        for _ in 0..30 {
            let mut w = World::new(Place::new(PlaceKind::Cafeteria), 12.0);
            w.spawn(&mut rng, &b);
            let p = &w.people[0];
            assert_eq!(p.intention, intention);
            // Photo spots lie at that distance, within the front angle;
            // talk and phone spots that far ahead, within the sideways span.
            let [x, y] = p.target;
            let (d, side, most) = if intention == Intention::Photo {
                (x.hypot(y), x.atan2(y), 0.05)
            } else {
                (y, x, 0.5)
            };
            assert!((lo..hi + 1e-4).contains(&d), "{intention:?} at {d} m");
            assert!(side.abs() <= most + 1e-4, "{intention:?} {side} aside");
        }
    }
}

/// Of `arrivals` arrivals, the curious ones with a box, and where people on
/// the phone stop (their distance from the robot).
fn arrivals(b: &Behaviour, n: usize) -> (usize, usize, Vec<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (mut curious, mut boxed, mut phone) = (0, 0, Vec::new());
    for _ in 0..n {
        let mut w = World::new(Place::new(PlaceKind::Cafeteria), 12.0);
        w.spawn(&mut rng, b);
        for p in &w.people {
            match p.intention {
                Intention::Approach => {
                    curious += 1;
                    boxed += usize::from(p.hands == Hands::Box);
                }
                Intention::Phone => phone.push((p.target[0].powi(2) + p.target[1].powi(2)).sqrt()),
                _ => {}
            }
        }
    }
    (curious, boxed, phone)
}

#[test]
fn ordinary_days_bring_full_hands_up_to_the_robot() {
    // The test scenarios put a box and a phone in front of the robot
    // (Fig. 5(d), §VII.A); the days it learns in must too.
    let b = Behaviour::default();
    let (curious, boxed, phone) = arrivals(&b, 2000);
    let share = boxed as f64 / curious as f64;
    assert!(
        (share - b.intentions.approach_hands_full).abs() < 0.05,
        "{boxed}/{curious}"
    );
    assert!(phone.iter().all(|&d| d >= 1.0), "{phone:?}");
    // A quarter of them within 2.5 m, where none stopped before.
    let near = phone.iter().filter(|&&d| d < 2.5).count();
    assert!(near * 100 >= 15 * phone.len(), "{near} of {}", phone.len());
    let mut none = b.clone();
    none.intentions.approach_hands_full = 0.0;
    none.motion.phone_distance_min = 2.5;
    let (_, boxed, phone) = arrivals(&none, 500);
    assert_eq!(boxed, 0);
    assert!(phone.iter().all(|&d| d >= 2.5), "{phone:?}");
}

#[test]
fn a_day_has_people_doing_different_things() {
    let mut sim = Simulator::new(SimConfig {
        seed: 9,
        steps_per_episode: 200,
        ..SimConfig::default()
    })
    .unwrap();
    sim.reset(0).unwrap();
    let mut seen = std::collections::HashSet::new();
    let mut successes = 0;
    for i in 0..200 {
        let o = sim
            .step(if i % 3 == 2 {
                Action::Handshake
            } else {
                Action::Wave
            })
            .unwrap();
        successes += (o.raw_reward > 0.0) as u32;
        for p in &sim.world().people {
            seen.insert(format!("{:?}", p.intention));
        }
    }
    assert!(seen.len() >= 3, "intentions seen: {seen:?}");
    assert!(successes >= 1, "no handshake succeeded in a day of waving");
}

#[test]
fn resume_reaches_the_state_of_an_uninterrupted_run() {
    let actions = [Action::Look, Action::Wave, Action::Handshake, Action::Wait];
    let mut a = Simulator::new(SimConfig {
        seed: 12,
        steps_per_episode: 50,
        ..SimConfig::default()
    })
    .unwrap();
    a.reset(3).unwrap();
    let mut last = None;
    for &x in &actions {
        last = Some(a.step(x).unwrap());
    }
    let mut b = Simulator::new(SimConfig {
        seed: 12,
        steps_per_episode: 50,
        ..SimConfig::default()
    })
    .unwrap();
    let (obs, truth) = b.resume(3, &actions).unwrap();
    let last = last.unwrap();
    assert!(obs == last.observation && truth == last.truth);
    // And they go on identically.
    assert!(a.step(Action::Wave).unwrap() == b.step(Action::Wave).unwrap());
}

#[test]
fn a_wave_reaches_those_who_see_or_hear_it_and_annoys_the_busy() {
    // Three waves (or looks: a wave also turns the head to the person) at
    // someone 3 m away.
    let acted = |action: Action, face: bool, hands: Hands, intention: Intention| {
        let (mut w, b) = world_with(intention, hands, [0.3, 3.0], face);
        if !face {
            w.people[0].head_yaw = w.people[0].yaw_to_robot() + 1.6;
            w.people[0].body_yaw = w.people[0].head_yaw;
        }
        w.people[0].attention = 0.1;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..3 {
            w.start_action(action, &mut rng, &b);
            for _ in 0..35 {
                w.tick(&mut rng, &b);
            }
        }
        w.people[0].clone()
    };
    let waved = |face, hands, intention| acted(Action::Wave, face, hands, intention);
    let looked = |face| acted(Action::Look, face, Hands::Free, Intention::Talk);
    // Facing the robot, they see the wave: more than a look gives.
    let facing = waved(true, Hands::Free, Intention::Talk);
    assert!(
        facing.attention > looked(true).attention + 0.1,
        "{facing:?}"
    );
    // Turned away beyond hearing, the wave itself goes unnoticed: no more
    // than the look that comes with it.
    let away = waved(false, Hands::Free, Intention::Talk);
    assert!(
        (away.attention - looked(false).attention).abs() < 1e-6,
        "{away:?}"
    );
    // On the phone: the waves are unwelcome.
    let busy = waved(true, Hands::Phone, Intention::Phone);
    assert!(busy.annoyance > 0.2 && busy.attention < 0.1, "{busy:?}");
    // Standing in a conversation: unwelcome too, though facing the robot;
    // alone, the same person is glad of it.
    let talking = {
        let (mut w, b) = world_with(Intention::Talk, Hands::Free, [0.3, 3.0], true);
        w.people[0].group = Some(7);
        w.people[0].attention = 0.1;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..3 {
            w.start_action(Action::Wave, &mut rng, &b);
            for _ in 0..35 {
                w.tick(&mut rng, &b);
            }
        }
        w.people[0].clone()
    };
    assert!(talking.in_conversation(), "{talking:?}");
    assert!(
        talking.annoyance > 0.2 && talking.attention < 0.1,
        "{talking:?}"
    );
    // An annoyed person in reach is less likely to take the hand.
    let (ok_calm, _) = handshake_successes(Intention::Approach, Hands::Free, [0.0, 1.0], 400);
    let mut ok_annoyed = 0;
    for seed in 0..400 {
        let (mut w, b) = world_with(Intention::Approach, Hands::Free, [0.0, 1.0], true);
        w.people[0].annoyance = 0.8;
        ok_annoyed += (w.resolve_handshake(&mut ChaCha8Rng::seed_from_u64(seed), &b) > 0.0) as u64;
    }
    assert!(
        ok_annoyed * 3 < ok_calm,
        "{ok_annoyed} annoyed, {ok_calm} calm"
    );
}

#[test]
fn a_wait_keeps_a_person_in_reach_in_view() {
    // The glance of a wait is random, but someone in reach holds the gaze:
    // after any wait they are still in the grey camera's frame.
    for seed in 0..8 {
        let (mut w, b) = world_with(Intention::Engaged, Hands::Free, [0.35, 0.9], true);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        w.start_action(Action::Wait, &mut rng, &b);
        for _ in 0..30 {
            w.tick(&mut rng, &b);
        }
        let seen = mdqn_sim::truth::seen_people(&w);
        assert_eq!(
            seen.len(),
            1,
            "seed {seed}: head {:?}",
            [w.robot.yaw, w.robot.pitch]
        );
    }
}

#[test]
fn a_hand_held_out_is_taken_only_by_those_near_when_it_is_offered() {
    // An engaged person 0.8 m beyond reach, facing the robot, and one in reach.
    let taken = |pos: [f32; 2], offer_reach: f64| {
        let mut ok = 0;
        for seed in 0..100 {
            let (mut w, mut b) = world_with(Intention::Engaged, Hands::Free, pos, true);
            b.handshake.offer_reach = offer_reach;
            w.start_action(Action::Handshake, &mut ChaCha8Rng::seed_from_u64(seed), &b);
            // They walk into reach before the handshake resolves.
            w.people[0].pos = [0.1, 0.85];
            if w.resolve_handshake(&mut ChaCha8Rng::seed_from_u64(seed), &b) > 0.0 {
                ok += 1;
            }
        }
        ok
    };
    let default = Behaviour::default().handshake.offer_reach;
    assert_eq!(
        taken([0.1, 2.05], default),
        0,
        "not near enough when offered"
    );
    assert!(
        taken([0.1, 0.85], default) >= 80,
        "near enough when offered"
    );
    assert!(
        taken([0.1, 2.05], 100.0) >= 80,
        "anyone may, if offer_reach says so"
    );
}

#[test]
fn the_frames_show_the_scene_the_next_action_meets() {
    // Someone walking up from 5.5-10 m, then a wait, then a handshake. With
    // the frames just before the decision, a hand is taken only by someone
    // the state showed in reach; with them during the action, people walk
    // into reach unseen in the pause.
    let unseen_takers = |at: FramesAt| {
        let (mut taken, mut unseen) = (0, 0);
        for seed in 0..60u64 {
            let mut behaviour = Behaviour::default();
            behaviour.actions.frames_at = at;
            let reach = behaviour.handshake.reach as f32;
            let mut sim = Simulator::new(SimConfig {
                behaviour: behaviour.clone(),
                steps_per_episode: 10,
                scenario: None,
                seed,
            })
            .unwrap();
            sim.reset(0).unwrap();
            let w = sim.world_mut();
            w.arrivals = false;
            w.people.clear();
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let d = 5.5 + 4.5 * (seed as f32 / 60.0);
            let mut p = w.make_person(
                &mut rng,
                &behaviour,
                [0.0, d],
                [0.0, 0.8],
                Intention::Engaged,
            );
            p.attention = 0.9;
            p.timer = 100.0;
            p.speed = 0.9;
            w.add_person(p);
            sim.step(Action::Wait).unwrap();
            let seen_in_reach = sim.world().people.iter().any(|p| p.distance() <= reach);
            if sim.step(Action::Handshake).unwrap().raw_reward > 0.0 {
                taken += 1;
                unseen += u32::from(!seen_in_reach);
            }
        }
        (taken, unseen)
    };
    let (taken, unseen) = unseen_takers(FramesAt::Decision);
    assert!(taken > 10, "{taken} hands taken");
    assert_eq!(
        unseen, 0,
        "no hand taken by someone the frames showed out of reach"
    );
    let (_, unseen) = unseen_takers(FramesAt::Action);
    assert!(
        unseen > 0,
        "with the pause after the frames, people walk up unseen"
    );
}
