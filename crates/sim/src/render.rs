//! The robot's two cameras: a grey camera (Pepper's top camera) and a
//! structured-light depth camera, both 320×240, rendered by casting each
//! pixel's ray into the room and its furniture and people.
//!
//! The depth model: millimetres along the optical axis; no reading (0) below
//! 0.5 m and beyond 4 m; quantisation steps growing with the square of the
//! distance (2.85 mm at 1 m, 35 mm at 3.5 m) with noise of half a step;
//! dark and shiny surfaces (hair, laptops, phones, cameras, glass) lose
//! readings; depth edges drop out. The grey camera: reflectance × the
//! place's light (by time of day, brighter near the window) × a soft
//! directional term, plus sensor noise.

use crate::person::Person;
use crate::place::{Place, Solid};
use mdqn_frames::Frame;

/// Frame width.
pub const WIDTH: usize = 320;
/// Frame height.
pub const HEIGHT: usize = 240;

/// A pinhole camera on the robot's head.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    /// Horizontal field of view, radians.
    pub hfov: f32,
    /// Height above the floor.
    pub height: f32,
}

impl Camera {
    /// Pepper's top camera: about 56.3° × 43.7°, in the forehead.
    pub const GRAY: Camera = Camera {
        hfov: 0.9826,
        height: 1.15,
    };
    /// The depth sensor behind the eyes: about 58° × 45°.
    pub const DEPTH: Camera = Camera {
        hfov: 1.0123,
        height: 1.10,
    };

    fn focal(&self) -> f32 {
        (WIDTH as f32 / 2.0) / (self.hfov / 2.0).tan()
    }
}

/// What the renderer needs of the world at one instant.
pub struct Scene<'a> {
    /// The place.
    pub place: &'a Place,
    /// People present.
    pub people: &'a [Person],
    /// Head yaw and pitch.
    pub head: [f32; 2],
    /// Light level (time of day).
    pub light: f32,
}

struct Surface {
    albedo: f32,
    loss: f32,
    shade: f32,
}

struct Ray {
    o: [f32; 3],
    d: [f32; 3],
}

/// A person's head, with the facing for the face.
struct Head {
    c: [f32; 3],
    r: f32,
    yaw: f32,
    skin: f32,
    hair: f32,
}

const LIGHT_DIR: [f32; 3] = [-0.35, 0.8, -0.45];

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Ray against a yawed box: entry distance and the entry face's shading.
fn hit_box(ray: &Ray, s: &Solid) -> Option<(f32, f32)> {
    let (sn, cs) = s.yaw.sin_cos();
    // Into the box's frame: rotate by −yaw about y.
    let rel = [
        ray.o[0] - s.centre[0],
        ray.o[1] - s.centre[1],
        ray.o[2] - s.centre[2],
    ];
    let o = [cs * rel[0] - sn * rel[2], rel[1], sn * rel[0] + cs * rel[2]];
    let d = [
        cs * ray.d[0] - sn * ray.d[2],
        ray.d[1],
        sn * ray.d[0] + cs * ray.d[2],
    ];
    let (mut tn, mut tf, mut axis) = (f32::NEG_INFINITY, f32::INFINITY, 0usize);
    for k in 0..3 {
        let inv = 1.0 / d[k];
        let (mut t0, mut t1) = ((-s.half[k] - o[k]) * inv, (s.half[k] - o[k]) * inv);
        if t0 > t1 {
            std::mem::swap(&mut t0, &mut t1);
        }
        if t0 > tn {
            tn = t0;
            axis = k;
        }
        tf = tf.min(t1);
    }
    if tn > tf || tf <= 0.0 || tn <= 0.0 {
        return None;
    }
    // The face's normal back in the world, for shading.
    let sign = -d[axis].signum();
    let nl = match axis {
        0 => [sign, 0.0, 0.0],
        1 => [0.0, sign, 0.0],
        _ => [0.0, 0.0, sign],
    };
    let n = [cs * nl[0] + sn * nl[2], nl[1], -sn * nl[0] + cs * nl[2]];
    Some((tn, dot(n, LIGHT_DIR).max(0.0)))
}

fn hit_head(ray: &Ray, h: &Head) -> Option<(f32, Surface)> {
    let oc = [ray.o[0] - h.c[0], ray.o[1] - h.c[1], ray.o[2] - h.c[2]];
    let a = dot(ray.d, ray.d);
    let b = dot(oc, ray.d);
    let c = dot(oc, oc) - h.r * h.r;
    let disc = b * b - a * c;
    if disc < 0.0 {
        return None;
    }
    let t = (-b - disc.sqrt()) / a;
    if t <= 0.0 {
        return None;
    }
    let p = [
        ray.o[0] + t * ray.d[0],
        ray.o[1] + t * ray.d[1],
        ray.o[2] + t * ray.d[2],
    ];
    let n = [
        (p[0] - h.c[0]) / h.r,
        (p[1] - h.c[1]) / h.r,
        (p[2] - h.c[2]) / h.r,
    ];
    let f = [h.yaw.sin(), 0.0, h.yaw.cos()];
    let facing = dot(n, f);
    let shade = dot(n, LIGHT_DIR).max(0.0);
    // The face: skin on the side the head faces, with eyes and a mouth;
    // hair elsewhere (and on top).
    let surf = if facing > 0.3 && n[1] < 0.55 {
        let side = n[0] * f[2] - n[2] * f[0];
        let eye = n[1] > 0.08 && n[1] < 0.3 && (side.abs() - 0.33).abs() < 0.12;
        let mouth = n[1] < -0.28 && n[1] > -0.42 && side.abs() < 0.22;
        let albedo = if eye {
            0.08
        } else if mouth {
            0.25
        } else {
            h.skin
        };
        Surface {
            albedo,
            loss: 0.0,
            shade,
        }
    } else {
        Surface {
            albedo: h.hair,
            loss: 0.25,
            shade,
        }
    };
    Some((t, surf))
}

/// The room around the robot: distance along the ray to the walls, floor
/// or ceiling, and the surface there.
fn room(place: &Place, light: f32, ray: &Ray) -> (f32, Surface) {
    let [x0, x1, z0, z1] = place.room;
    let tx = if ray.d[0] > 0.0 {
        (x1 - ray.o[0]) / ray.d[0]
    } else {
        (x0 - ray.o[0]) / ray.d[0]
    };
    let ty = if ray.d[1] > 0.0 {
        (place.ceiling - ray.o[1]) / ray.d[1]
    } else {
        -ray.o[1] / ray.d[1]
    };
    let tz = if ray.d[2] > 0.0 {
        (z1 - ray.o[2]) / ray.d[2]
    } else {
        (z0 - ray.o[2]) / ray.d[2]
    };
    let t = tx.min(ty).min(tz);
    let p = [
        ray.o[0] + t * ray.d[0],
        ray.o[1] + t * ray.d[1],
        ray.o[2] + t * ray.d[2],
    ];
    // Brighter towards the window (left wall).
    let window_light = 1.0 + 0.35 * light * (1.0 - ((p[0] - x0) / (x1 - x0))).max(0.0);
    let surf = if t == ty && ray.d[1] < 0.0 {
        let tile = ((p[0] / 0.6).floor() as i32 + (p[2] / 0.6).floor() as i32) & 1;
        Surface {
            albedo: place.floor_albedo[tile as usize],
            loss: 0.0,
            shade: 0.7 * window_light,
        }
    } else if t == ty {
        let lamp = ((p[0] / 2.5).rem_euclid(1.0) - 0.5).abs() < 0.12
            && ((p[2] / 2.5).rem_euclid(1.0) - 0.5).abs() < 0.12;
        Surface {
            albedo: if lamp { 1.6 } else { 0.8 },
            loss: 0.0,
            shade: 0.75,
        }
    } else if t == tx && ray.d[0] < 0.0 {
        let [wz0, wz1, wy0, wy1] = place.window;
        if p[2] > wz0 && p[2] < wz1 && p[1] > wy0 && p[1] < wy1 {
            Surface {
                albedo: 1.3 * light + 0.2,
                loss: 0.95,
                shade: 1.0,
            }
        } else {
            Surface {
                albedo: place.wall_albedo,
                loss: 0.0,
                shade: 0.8 * window_light,
            }
        }
    } else {
        // Panels: darker seams every 1.2 m, a skirting board.
        let along = if t == tx { p[2] } else { p[0] };
        let seam = (along / 1.2).rem_euclid(1.0) < 0.02;
        let skirting = p[1] < 0.1;
        let albedo = if skirting {
            0.3
        } else if seam {
            place.wall_albedo * 0.8
        } else {
            place.wall_albedo
        };
        Surface {
            albedo,
            loss: 0.0,
            shade: 0.85 * window_light,
        }
    };
    (t, surf)
}

/// A small, fast, seedable generator for sensor noise.
struct Noise(u64);

impl Noise {
    fn next(&mut self) -> u32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 32) as u32
    }
    /// Uniform in [0, 1).
    fn unit(&mut self) -> f32 {
        (self.next() >> 8) as f32 / (1u32 << 24) as f32
    }
    /// Roughly normal, mean 0, sd 1.
    fn normal(&mut self) -> f32 {
        (self.unit() + self.unit() + self.unit() - 1.5) * 2.0
    }
}

/// Both frames of one instant: grey (8-bit) and depth (16-bit mm).
pub fn render(scene: &Scene, noise_seed: u64) -> (Frame, Frame) {
    (
        render_camera(scene, Camera::GRAY, noise_seed, false),
        render_camera(scene, Camera::DEPTH, noise_seed ^ 0x5bd1_e995, true),
    )
}

fn render_camera(scene: &Scene, cam: Camera, seed: u64, depth: bool) -> Frame {
    let f = cam.focal();
    let (cx, cy) = (WIDTH as f32 / 2.0 - 0.5, HEIGHT as f32 / 2.0 - 0.5);
    let [yaw, pitch] = scene.head;
    let (sy, cyw) = yaw.sin_cos();
    let (sp, cp) = pitch.sin_cos();
    // Camera axes in the world: right, up, forward (yaw about y, then pitch).
    let fwd = [sy * cp, sp, cyw * cp];
    let right = [cyw, 0.0, -sy];
    let up = [-sy * sp, cp, -cyw * sp];
    let o = [0.0, cam.height, 0.0];
    // Everything that can be hit, with its screen bounds.
    let mut solids: Vec<&Solid> = scene.place.furniture.iter().collect();
    let mut bodies: Vec<Solid> = Vec::new();
    let mut heads: Vec<Head> = Vec::new();
    for p in scene.people {
        let floor = scene.place.floor_at(p.pos[0], p.pos[1]);
        let (parts, c, r) = p.body(floor);
        bodies.extend(parts);
        heads.push(Head {
            c,
            r,
            yaw: p.head_yaw,
            skin: p.tones[2],
            hair: p.tones[3],
        });
    }
    solids.extend(bodies.iter());
    let project = |q: [f32; 3]| -> Option<(f32, f32)> {
        let rel = [q[0] - o[0], q[1] - o[1], q[2] - o[2]];
        let z = dot(rel, fwd);
        if z < 0.05 {
            return None;
        }
        Some((cx + f * dot(rel, right) / z, cy - f * dot(rel, up) / z))
    };
    let bounds = |pts: &[[f32; 3]]| -> Option<[usize; 4]> {
        let (mut u0, mut u1, mut v0, mut v1) = (
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::INFINITY,
            f32::NEG_INFINITY,
        );
        for &q in pts {
            match project(q) {
                Some((u, v)) => {
                    u0 = u0.min(u);
                    u1 = u1.max(u);
                    v0 = v0.min(v);
                    v1 = v1.max(v);
                }
                // Partly behind the camera: test the whole frame.
                None => return Some([0, WIDTH, 0, HEIGHT]),
            }
        }
        let cl = |x: f32, m: usize| (x.max(0.0) as usize).min(m);
        let b = [
            cl(u0.floor() - 1.0, WIDTH),
            cl(u1.ceil() + 2.0, WIDTH),
            cl(v0.floor() - 1.0, HEIGHT),
            cl(v1.ceil() + 2.0, HEIGHT),
        ];
        (b[0] < b[1] && b[2] < b[3]).then_some(b)
    };
    let box_corners = |s: &Solid| -> [[f32; 3]; 8] {
        let (sn, cs) = s.yaw.sin_cos();
        let mut out = [[0.0; 3]; 8];
        for (i, c) in out.iter_mut().enumerate() {
            let l = [
                if i & 1 == 0 { -s.half[0] } else { s.half[0] },
                if i & 2 == 0 { -s.half[1] } else { s.half[1] },
                if i & 4 == 0 { -s.half[2] } else { s.half[2] },
            ];
            *c = [
                s.centre[0] + cs * l[0] + sn * l[2],
                s.centre[1] + l[1],
                s.centre[2] - sn * l[0] + cs * l[2],
            ];
        }
        out
    };
    let ray_at = |u: usize, v: usize| -> Ray {
        let a = (u as f32 - cx) / f;
        let b = (cy - v as f32) / f;
        Ray {
            o,
            d: [
                fwd[0] + a * right[0] + b * up[0],
                fwd[1] + a * right[1] + b * up[1],
                fwd[2] + a * right[2] + b * up[2],
            ],
        }
    };
    // The room first, then each object within its bounds, nearest wins.
    let n = WIDTH * HEIGHT;
    let mut zbuf = vec![0.0f32; n];
    let mut albedo = vec![0.0f32; n];
    let mut loss = vec![0.0f32; n];
    let mut shade = vec![0.0f32; n];
    for v in 0..HEIGHT {
        for u in 0..WIDTH {
            let (t, s) = room(scene.place, scene.light, &ray_at(u, v));
            let i = v * WIDTH + u;
            zbuf[i] = t;
            albedo[i] = s.albedo;
            loss[i] = s.loss;
            shade[i] = s.shade;
        }
    }
    for s in &solids {
        let Some([u0, u1, v0, v1]) = bounds(&box_corners(s)) else {
            continue;
        };
        for v in v0..v1 {
            for u in u0..u1 {
                let i = v * WIDTH + u;
                if let Some((t, sh)) = hit_box(&ray_at(u, v), s) {
                    if t < zbuf[i] {
                        zbuf[i] = t;
                        albedo[i] = s.albedo;
                        loss[i] = s.depth_loss;
                        shade[i] = 0.55 + 0.45 * sh;
                    }
                }
            }
        }
    }
    for h in &heads {
        let r = h.r;
        let pts: Vec<[f32; 3]> = (0..8)
            .map(|i| {
                [
                    h.c[0] + if i & 1 == 0 { -r } else { r },
                    h.c[1] + if i & 2 == 0 { -r } else { r },
                    h.c[2] + if i & 4 == 0 { -r } else { r },
                ]
            })
            .collect();
        let Some([u0, u1, v0, v1]) = bounds(&pts) else {
            continue;
        };
        for v in v0..v1 {
            for u in u0..u1 {
                let i = v * WIDTH + u;
                if let Some((t, s)) = hit_head(&ray_at(u, v), h) {
                    if t < zbuf[i] {
                        zbuf[i] = t;
                        albedo[i] = s.albedo;
                        loss[i] = s.loss;
                        shade[i] = 0.55 + 0.45 * s.shade;
                    }
                }
            }
        }
    }
    let mut rng = Noise(seed | 1);
    let pixels: Vec<u16> = if depth {
        let mut mm = vec![0u16; n];
        for i in 0..n {
            // t is the distance along the optical axis (the ray's forward
            // component is 1).
            let z = zbuf[i];
            if !(0.5..=4.0).contains(&z) || rng.unit() < loss[i] {
                continue;
            }
            let step = 0.00285 * z * z;
            let zq = ((z + 0.5 * step * rng.normal()) / step).round() * step;
            mm[i] = (zq * 1000.0).round() as u16;
        }
        // Edge dropout: where depth jumps, the pattern is lost.
        let mut out = mm.clone();
        for v in 1..HEIGHT {
            for u in 1..WIDTH {
                let i = v * WIDTH + u;
                let jump = |j: usize| (zbuf[i] - zbuf[j]).abs() > 0.12;
                if (jump(i - 1) || jump(i - WIDTH)) && rng.unit() < 0.6 {
                    out[i] = 0;
                }
            }
        }
        out
    } else {
        (0..n)
            .map(|i| {
                let v = 255.0 * albedo[i] * shade[i] * scene.light * 0.85 + 2.5 * rng.normal();
                v.round().clamp(0.0, 255.0) as u16
            })
            .collect()
    };
    Frame {
        width: WIDTH,
        height: HEIGHT,
        bits: if depth { 16 } else { 8 },
        pixels,
    }
}
