//! Places: rooms with furniture, entries, stairs and light.
//!
//! The robot stands at the origin facing +z, its back 1 m from a wall.
//! x is to the robot's right, y up, z ahead; metres.

/// An axis-aligned or yawed box: furniture, and the parts of people.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Solid {
    /// Centre.
    pub centre: [f32; 3],
    /// Half extents along the box's own axes.
    pub half: [f32; 3],
    /// Rotation about the vertical axis, radians.
    pub yaw: f32,
    /// Reflectance for the grey camera, 0…1.
    pub albedo: f32,
    /// Chance that the depth sensor gets no reading (dark or shiny surfaces).
    pub depth_loss: f32,
}

/// The kinds of place of the paper's experiment.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PlaceKind {
    /// A cafeteria: tables, a counter, busy at noon.
    Cafeteria,
    /// A department reception: a desk, stairs coming down towards the robot.
    Reception,
    /// A common room: sofas, a table, people working and talking.
    CommonRoom,
}

impl PlaceKind {
    /// All kinds.
    pub const ALL: [PlaceKind; 3] = [
        PlaceKind::Cafeteria,
        PlaceKind::Reception,
        PlaceKind::CommonRoom,
    ];

    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            PlaceKind::Cafeteria => "cafeteria",
            PlaceKind::Reception => "reception",
            PlaceKind::CommonRoom => "common-room",
        }
    }
}

/// Where people come in or go out.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Entry {
    /// Floor position (x, z).
    pub at: [f32; 2],
    /// Whether it is the top of the stairs.
    pub stairs: bool,
}

/// Stairs descending towards the robot along −z.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stairs {
    /// x range.
    pub x: [f32; 2],
    /// z of the bottom step and of the top.
    pub z: [f32; 2],
    /// Height of the top.
    pub height: f32,
    /// Number of steps.
    pub steps: u32,
}

impl Stairs {
    /// Floor height at (x, z): on the stairs, the step's height; else 0.
    pub fn floor_at(&self, x: f32, z: f32) -> f32 {
        if x < self.x[0] || x > self.x[1] || z < self.z[0] {
            return 0.0;
        }
        let t = ((z - self.z[0]) / (self.z[1] - self.z[0])).clamp(0.0, 1.0);
        ((t * self.steps as f32).ceil() / self.steps as f32) * self.height
    }
}

/// A place as the simulator renders it.
#[derive(Clone, Debug, PartialEq)]
pub struct Place {
    /// Kind.
    pub kind: PlaceKind,
    /// Room extent: x from, x to, z from (behind the robot), z to.
    pub room: [f32; 4],
    /// Ceiling height.
    pub ceiling: f32,
    /// Wall reflectance.
    pub wall_albedo: f32,
    /// Floor reflectance (two tones of a tiled floor).
    pub floor_albedo: [f32; 2],
    /// Window on the left wall, as (z from, z to, y from, y to).
    pub window: [f32; 4],
    /// Furniture.
    pub furniture: Vec<Solid>,
    /// Entries and exits.
    pub entries: Vec<Entry>,
    /// Spots where people work on laptops (x, z of the seat, yaw they face).
    pub work_spots: Vec<[f32; 3]>,
    /// Stairs, if any.
    pub stairs: Option<Stairs>,
    /// Busyness: multiplies the arrival rate.
    pub busyness: f32,
}

fn table(x: f32, z: f32, w: f32, d: f32) -> Vec<Solid> {
    let top = Solid {
        centre: [x, 0.73, z],
        half: [w / 2.0, 0.02, d / 2.0],
        yaw: 0.0,
        albedo: 0.62,
        depth_loss: 0.0,
    };
    let leg = Solid {
        centre: [x, 0.36, z],
        half: [0.05, 0.36, 0.05],
        yaw: 0.0,
        albedo: 0.3,
        depth_loss: 0.05,
    };
    vec![top, leg]
}

impl Place {
    /// The built-in place of a kind.
    pub fn new(kind: PlaceKind) -> Place {
        match kind {
            PlaceKind::Cafeteria => {
                let mut furniture = Vec::new();
                for (x, z) in [(-2.2, 2.8), (1.9, 3.2), (-1.0, 5.5), (2.4, 6.0)] {
                    furniture.extend(table(x, z, 1.2, 0.8));
                }
                // The counter along the far wall.
                furniture.push(Solid {
                    centre: [0.5, 0.55, 8.2],
                    half: [2.5, 0.55, 0.4],
                    yaw: 0.0,
                    albedo: 0.45,
                    depth_loss: 0.0,
                });
                Place {
                    kind,
                    room: [-5.0, 5.0, -1.0, 9.0],
                    ceiling: 3.2,
                    wall_albedo: 0.72,
                    floor_albedo: [0.5, 0.42],
                    window: [1.0, 7.0, 0.9, 2.6],
                    furniture,
                    entries: vec![
                        Entry {
                            at: [-4.6, 1.5],
                            stairs: false,
                        },
                        Entry {
                            at: [4.6, 4.0],
                            stairs: false,
                        },
                        Entry {
                            at: [-3.5, 8.6],
                            stairs: false,
                        },
                    ],
                    work_spots: vec![
                        [-2.2, 2.3, 0.0],
                        [1.9, 3.7, std::f32::consts::PI],
                        [-1.0, 6.0, std::f32::consts::PI],
                    ],
                    stairs: None,
                    busyness: 1.2,
                }
            }
            PlaceKind::Reception => {
                let mut furniture = vec![
                    // The reception desk to the right.
                    Solid {
                        centre: [2.6, 0.55, 2.5],
                        half: [0.9, 0.55, 0.35],
                        yaw: 0.3,
                        albedo: 0.35,
                        depth_loss: 0.0,
                    },
                    // A notice board.
                    Solid {
                        centre: [3.9, 1.5, 5.0],
                        half: [0.03, 0.5, 0.8],
                        yaw: 0.0,
                        albedo: 0.85,
                        depth_loss: 0.0,
                    },
                ];
                let stairs = Stairs {
                    x: [-2.6, -0.8],
                    z: [3.5, 7.0],
                    height: 2.2,
                    steps: 13,
                };
                for i in 0..stairs.steps {
                    let h = (i + 1) as f32 / stairs.steps as f32 * stairs.height;
                    let z0 =
                        stairs.z[0] + i as f32 * (stairs.z[1] - stairs.z[0]) / stairs.steps as f32;
                    let zd = (stairs.z[1] - stairs.z[0]) / stairs.steps as f32;
                    furniture.push(Solid {
                        centre: [(stairs.x[0] + stairs.x[1]) / 2.0, h / 2.0, z0 + zd / 2.0],
                        half: [(stairs.x[1] - stairs.x[0]) / 2.0, h / 2.0, zd / 2.0],
                        yaw: 0.0,
                        albedo: if i % 2 == 0 { 0.55 } else { 0.5 },
                        depth_loss: 0.0,
                    });
                }
                furniture.extend(table(1.5, 5.5, 0.8, 0.8));
                Place {
                    kind,
                    room: [-4.0, 4.0, -1.0, 8.0],
                    ceiling: 4.5,
                    wall_albedo: 0.8,
                    floor_albedo: [0.6, 0.56],
                    window: [5.0, 7.5, 1.0, 3.5],
                    furniture,
                    entries: vec![
                        Entry {
                            at: [-1.7, 6.9],
                            stairs: true,
                        },
                        Entry {
                            at: [3.6, 6.5],
                            stairs: false,
                        },
                        Entry {
                            at: [-3.6, 1.2],
                            stairs: false,
                        },
                    ],
                    work_spots: vec![[1.5, 5.0, 0.0]],
                    stairs: Some(stairs),
                    busyness: 0.9,
                }
            }
            PlaceKind::CommonRoom => {
                let mut furniture = vec![
                    // Sofas.
                    Solid {
                        centre: [-2.8, 0.4, 4.0],
                        half: [0.45, 0.4, 1.1],
                        yaw: 0.0,
                        albedo: 0.25,
                        depth_loss: 0.1,
                    },
                    Solid {
                        centre: [2.9, 0.4, 3.5],
                        half: [0.45, 0.4, 1.0],
                        yaw: 0.0,
                        albedo: 0.3,
                        depth_loss: 0.1,
                    },
                    // A shelf.
                    Solid {
                        centre: [0.0, 0.9, 6.8],
                        half: [1.5, 0.9, 0.25],
                        yaw: 0.0,
                        albedo: 0.4,
                        depth_loss: 0.0,
                    },
                ];
                furniture.extend(table(0.3, 3.6, 1.4, 0.9));
                Place {
                    kind,
                    room: [-3.8, 3.8, -1.0, 7.2],
                    ceiling: 2.7,
                    wall_albedo: 0.66,
                    floor_albedo: [0.38, 0.34],
                    window: [2.0, 5.5, 1.0, 2.2],
                    furniture,
                    entries: vec![
                        Entry {
                            at: [-3.4, 1.0],
                            stairs: false,
                        },
                        Entry {
                            at: [3.4, 6.0],
                            stairs: false,
                        },
                    ],
                    work_spots: vec![[0.3, 3.0, 0.0], [-0.5, 4.2, std::f32::consts::PI]],
                    stairs: None,
                    busyness: 0.8,
                }
            }
        }
    }

    /// Floor height at a floor position.
    pub fn floor_at(&self, x: f32, z: f32) -> f32 {
        self.stairs.map_or(0.0, |s| s.floor_at(x, z))
    }
}
