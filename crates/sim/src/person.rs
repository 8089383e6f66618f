//! People: what they intend, what their hands hold, where they look, and the
//! body the cameras see.

use crate::place::Solid;

/// What a person is about.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Intention {
    /// Walking through to another exit.
    PassBy,
    /// Coming towards the robot out of curiosity; stops at a distance.
    Approach,
    /// Working on a laptop at a table.
    WorkLaptop,
    /// Carrying something with both hands through the place.
    Carry,
    /// On the phone.
    Phone,
    /// Taking a photo of the robot.
    Photo,
    /// Standing and talking with their group.
    Talk,
    /// Engaged with the robot: comes in front of it and waits for it.
    Engaged,
    /// Leaving.
    Leave,
}

impl Intention {
    /// Whether the activity keeps hands or mind busy.
    pub fn busy(self) -> bool {
        matches!(
            self,
            Intention::WorkLaptop | Intention::Carry | Intention::Phone | Intention::Photo
        )
    }
}

/// What a person's hands hold.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Hands {
    /// Both free.
    Free,
    /// A box, with both hands, in front of the chest.
    Box,
    /// A laptop on the table.
    Laptop,
    /// A phone at the ear.
    Phone,
    /// A camera raised in front of the face.
    Camera,
}

/// A person in the scene.
#[derive(Clone, Debug, PartialEq)]
pub struct Person {
    /// Identifier, unique within an episode.
    pub id: u32,
    /// Group, if they came together.
    pub group: Option<u32>,
    /// Floor position (x, z).
    pub pos: [f32; 2],
    /// Where they walk to.
    pub target: [f32; 2],
    /// Walking speed when moving.
    pub speed: f32,
    /// Direction the body faces (0 = +z, towards the scene's far wall).
    pub body_yaw: f32,
    /// Direction the head faces.
    pub head_yaw: f32,
    /// Intention.
    pub intention: Intention,
    /// Hands.
    pub hands: Hands,
    /// Attention to the robot, 0…1.
    pub attention: f32,
    /// Annoyance at the robot's unwelcome waves and looks, 0…1: lowers the
    /// chance that they take its hand, and keeps them from engaging.
    pub annoyance: f32,
    /// Seconds left for the current activity (patience, work, photo…).
    pub timer: f32,
    /// Body height.
    pub height: f32,
    /// Shirt, trousers, skin and hair reflectance.
    pub tones: [f32; 4],
    /// Sitting (at a table).
    pub sitting: bool,
    /// Raises a hand (taking the robot's hand, or waving back), 0…1.
    pub hand_up: f32,
    /// Walking phase (for the legs), radians.
    pub gait: f32,
    /// Whether they walked since the last update.
    pub moving: bool,
    /// Left the place.
    pub gone: bool,
}

/// Yaw from `from` facing `to` (0 = +z).
pub fn yaw_towards(from: [f32; 2], to: [f32; 2]) -> f32 {
    (to[0] - from[0]).atan2(to[1] - from[1])
}

/// Smallest signed difference of two angles.
pub fn angle_diff(a: f32, b: f32) -> f32 {
    let mut d = a - b;
    while d > std::f32::consts::PI {
        d -= 2.0 * std::f32::consts::PI;
    }
    while d < -std::f32::consts::PI {
        d += 2.0 * std::f32::consts::PI;
    }
    d
}

impl Person {
    /// Distance to the robot (at the origin).
    pub fn distance(&self) -> f32 {
        (self.pos[0] * self.pos[0] + self.pos[1] * self.pos[1]).sqrt()
    }

    /// Yaw pointing at the robot.
    pub fn yaw_to_robot(&self) -> f32 {
        yaw_towards(self.pos, [0.0, 0.0])
    }

    /// Whether body and head both face the robot within `deg` degrees.
    pub fn facing_robot(&self, deg: f32) -> bool {
        let lim = deg.to_radians();
        let to = self.yaw_to_robot();
        angle_diff(self.body_yaw, to).abs() < lim && angle_diff(self.head_yaw, to).abs() < lim
    }

    /// Whether the head faces the robot within `deg` degrees.
    pub fn head_towards_robot(&self, deg: f32) -> bool {
        angle_diff(self.head_yaw, self.yaw_to_robot()).abs() < deg.to_radians()
    }

    /// Height of the head's centre above the floor (standing or sitting).
    pub fn head_height(&self) -> f32 {
        let hip = if self.sitting {
            0.46
        } else {
            0.5 * self.height
        };
        hip + 0.32 * self.height + 0.105 * self.height
    }

    /// Whether the hands are free to take another's.
    pub fn hands_free(&self) -> bool {
        self.hands == Hands::Free
    }

    /// Whether the person would notice the robot wave: the head within 50°
    /// of it (about where a judge sees their face rather than their hair).
    pub fn sees_robot(&self) -> bool {
        self.head_towards_robot(50.0)
    }

    /// Whether the robot's attempts to engage are unwelcome: busy, hands
    /// full, or in a conversation.
    pub fn unwelcome(&self) -> bool {
        !self.hands_free() || self.intention.busy() || self.in_conversation()
    }

    /// Standing and talking with others: a conversation's closed circle
    /// (Kendon's F-formation), which a robot should not break into; the
    /// paper's Fig. 5(e) and §VII.A have the agent wait for activities in
    /// progress.
    pub fn in_conversation(&self) -> bool {
        self.intention == Intention::Talk && self.group.is_some() && !self.moving
    }

    /// Whether the person walks towards the robot (within 60° of it).
    pub fn coming_closer(&self) -> bool {
        self.moving && angle_diff(self.body_yaw, self.yaw_to_robot()).abs() < 1.05
    }

    /// Whether the person walks away from the robot.
    pub fn walking_away(&self) -> bool {
        self.moving && angle_diff(self.body_yaw, self.yaw_to_robot()).abs() > 2.0
    }

    /// The solids of the body and held objects, and the head, on a floor
    /// at height `floor`.
    pub fn body(&self, floor: f32) -> Body {
        let (x, z) = (self.pos[0], self.pos[1]);
        let h = self.height;
        let yaw = self.body_yaw;
        let (s, c) = yaw.sin_cos();
        // A point `f` ahead of the body's centre and `r` to its right.
        let at = |f: f32, r: f32, y: f32| [x + s * f + c * r, floor + y, z + c * f - s * r];
        let [shirt, trousers, skin, _hair] = self.tones;
        let mut parts = Vec::with_capacity(8);
        let seat = if self.sitting { 0.45 } else { 0.0 };
        let leg_len = 0.5 * h;
        let hip = if self.sitting { 0.46 } else { leg_len };
        // Legs, swinging when walking.
        let swing = if self.moving {
            0.18 * self.gait.sin()
        } else {
            0.0
        };
        for (side, sw) in [(-1.0f32, swing), (1.0, -swing)] {
            let (l, fwd) = if self.sitting {
                (0.23, 0.25)
            } else {
                (leg_len / 2.0, sw)
            };
            parts.push(Solid {
                centre: at(fwd, side * 0.1, if self.sitting { 0.23 } else { l }),
                half: [0.075, l, 0.08],
                yaw,
                albedo: trousers,
                depth_loss: 0.02,
            });
        }
        let torso_h = 0.32 * h;
        let torso_y = hip + torso_h / 2.0 + seat * 0.0;
        parts.push(Solid {
            centre: at(0.0, 0.0, torso_y),
            half: [0.2, torso_h / 2.0, 0.12],
            yaw,
            albedo: shirt,
            depth_loss: 0.0,
        });
        let shoulder = hip + torso_h;
        let head_r = 0.065 * h;
        let head = at(0.0, 0.0, shoulder + 0.04 * h + head_r);
        // Arms by what the hands do.
        let arm = |f: f32, r: f32, y: f32, hx: f32, hy: f32, hz: f32, a: f32| Solid {
            centre: at(f, r, y),
            half: [hx, hy, hz],
            yaw,
            albedo: a,
            depth_loss: 0.0,
        };
        // Nothing held: the held parts begin past the end.
        let mut held_from = usize::MAX;
        match self.hands {
            Hands::Free => {
                for side in [-1.0f32, 1.0] {
                    let up = if side > 0.0 { self.hand_up } else { 0.0 };
                    if up > 0.5 {
                        // Reaching forward (for a handshake, or waving back).
                        parts.push(arm(
                            0.3,
                            side * 0.24,
                            shoulder - 0.12,
                            0.05,
                            0.05,
                            0.3,
                            shirt,
                        ));
                        parts.push(arm(
                            0.62,
                            side * 0.22,
                            shoulder - 0.14,
                            0.05,
                            0.05,
                            0.05,
                            skin,
                        ));
                    } else {
                        let sw = if self.moving {
                            -0.12 * side * self.gait.sin()
                        } else {
                            0.0
                        };
                        parts.push(arm(sw, side * 0.26, shoulder - 0.3, 0.05, 0.3, 0.05, shirt));
                    }
                }
            }
            Hands::Box => {
                for side in [-1.0f32, 1.0] {
                    parts.push(arm(
                        0.18,
                        side * 0.22,
                        shoulder - 0.2,
                        0.05,
                        0.05,
                        0.18,
                        shirt,
                    ));
                }
                // Cardboard, with a dark tape band round it: not a shirt.
                held_from = parts.len();
                parts.push(Solid {
                    centre: at(0.36, 0.0, shoulder - 0.22),
                    half: [0.24, 0.2, 0.17],
                    yaw,
                    albedo: 0.52,
                    depth_loss: 0.0,
                });
                parts.push(Solid {
                    centre: at(0.36, 0.0, shoulder - 0.22),
                    half: [0.245, 0.035, 0.175],
                    yaw,
                    albedo: 0.1,
                    depth_loss: 0.0,
                });
            }
            Hands::Laptop => {
                for side in [-1.0f32, 1.0] {
                    parts.push(arm(
                        0.2,
                        side * 0.2,
                        shoulder - 0.25,
                        0.05,
                        0.05,
                        0.2,
                        shirt,
                    ));
                }
                // On the table in front: dark, shiny (holes in depth).
                held_from = parts.len();
                parts.push(Solid {
                    centre: at(0.45, 0.0, 0.78 - floor * 0.0),
                    half: [0.17, 0.012, 0.12],
                    yaw,
                    albedo: 0.12,
                    depth_loss: 0.7,
                });
                parts.push(Solid {
                    centre: at(0.56, 0.0, 0.9),
                    half: [0.17, 0.12, 0.01],
                    yaw,
                    albedo: 0.2,
                    depth_loss: 0.7,
                });
            }
            Hands::Phone => {
                parts.push(arm(0.0, 0.26, shoulder - 0.3, 0.05, 0.3, 0.05, shirt));
                parts.push(arm(0.05, -0.2, shoulder - 0.05, 0.05, 0.15, 0.05, shirt));
                held_from = parts.len();
                parts.push(Solid {
                    centre: at(0.02, -0.13, shoulder + 0.16),
                    half: [0.015, 0.07, 0.035],
                    yaw,
                    albedo: 0.08,
                    depth_loss: 0.8,
                });
            }
            Hands::Camera => {
                for side in [-1.0f32, 1.0] {
                    parts.push(arm(
                        0.12,
                        side * 0.14,
                        shoulder + 0.02,
                        0.05,
                        0.05,
                        0.12,
                        shirt,
                    ));
                }
                // The camera in front of the face, held by both hands.
                let eye = shoulder + 0.1 * h;
                held_from = parts.len();
                parts.push(Solid {
                    centre: at(0.24, 0.0, eye),
                    half: [0.07, 0.05, 0.035],
                    yaw,
                    albedo: 0.06,
                    depth_loss: 0.85,
                });
                parts.push(Solid {
                    centre: at(0.29, 0.0, eye),
                    half: [0.025, 0.025, 0.02],
                    yaw,
                    albedo: 0.9,
                    depth_loss: 0.9,
                });
            }
        }
        Body {
            held_from: held_from.min(parts.len()),
            parts,
            head,
            head_r,
        }
    }
}

/// The solids a person is drawn with.
pub struct Body {
    /// Legs, torso, arms, then what the hands hold.
    pub parts: Vec<Solid>,
    /// Where in `parts` the held objects begin.
    pub held_from: usize,
    /// The head's centre.
    pub head: [f32; 3],
    /// The head's radius.
    pub head_r: f32,
}
