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

use crate::person::{Body, Person};
use crate::place::{Place, Solid};
use mdqn_frames::{vector_dispatch, Frame, VectorBuild};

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

/// A solid prepared for one frame: the camera's origin in the box's frame,
/// the rotation into it, the shading of each face.
struct Prepared {
    o: [f32; 3],
    cs: f32,
    sn: f32,
    half: [f32; 3],
    /// Shading of the faces whose outward normal is −x, +x, −y, +y, −z, +z.
    face_shade: [f32; 6],
    albedo: f32,
    loss: f32,
    bounds: [usize; 4],
}

/// A person's head prepared for one frame.
struct Head {
    c: [f32; 3],
    r: f32,
    fwd: [f32; 3],
    skin: f32,
    hair: f32,
    bounds: [usize; 4],
}

const LIGHT_DIR: [f32; 3] = [-0.35, 0.8, -0.45];

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// A counter-based hash: independent noise for every pixel, so that the
/// loops vectorise and any thread renders the same frame.
#[inline(always)]
fn hash(seed: u32, i: u32) -> u32 {
    let mut x = seed ^ i.wrapping_mul(0x9E37_79B9);
    x = (x ^ (x >> 16)).wrapping_mul(0x85EB_CA6B);
    x = (x ^ (x >> 13)).wrapping_mul(0xC2B2_AE35);
    x ^ (x >> 16)
}

/// Per-pixel ray directions of a camera in its own frame: (a_u, b_v, 1).
fn pixel_offsets(f: f32) -> (Vec<f32>, Vec<f32>) {
    let (cx, cy) = (WIDTH as f32 / 2.0 - 0.5, HEIGHT as f32 / 2.0 - 0.5);
    (
        (0..WIDTH).map(|u| (u as f32 - cx) / f).collect(),
        (0..HEIGHT).map(|v| (cy - v as f32) / f).collect(),
    )
}

/// The camera's axes (right, up, forward) for a head's yaw and pitch: yaw
/// about the vertical, then pitch.
fn head_axes([yaw, pitch]: [f32; 2]) -> [[f32; 3]; 3] {
    let (sy, cyw) = yaw.sin_cos();
    let (sp, cp) = pitch.sin_cos();
    let fwd = [sy * cp, sp, cyw * cp];
    let right = [cyw, 0.0, -sy];
    let up = [-sy * sp, cp, -cyw * sp];
    [right, up, fwd]
}

/// Every pixel's ray direction in the world, component by component (the
/// forward component along the optical axis is 1, so a ray's t is the
/// depth along that axis).
fn fill_rays(axes: &[[f32; 3]; 3], f: f32, dx: &mut [f32], dy: &mut [f32], dz: &mut [f32]) {
    let [right, up, fwd] = *axes;
    let (au, bv) = pixel_offsets(f);
    for (v, &b) in bv.iter().enumerate() {
        let row = v * WIDTH..(v + 1) * WIDTH;
        let base = [fwd[0] + b * up[0], fwd[1] + b * up[1], fwd[2] + b * up[2]];
        for ((x, (y, z)), &a) in dx[row.clone()]
            .iter_mut()
            .zip(dy[row.clone()].iter_mut().zip(dz[row.clone()].iter_mut()))
            .zip(&au)
        {
            *x = base[0] + a * right[0];
            *y = base[1] + a * right[1];
            *z = base[2] + a * right[2];
        }
    }
}

fn prepare_head(
    p: &Person,
    body: &Body,
    o: [f32; 3],
    axes: &[[f32; 3]; 3],
    f: f32,
) -> Option<Head> {
    let (c, r) = (body.head, body.head_r);
    let pts: Vec<[f32; 3]> = (0..8)
        .map(|i| {
            [
                c[0] + if i & 1 == 0 { -r } else { r },
                c[1] + if i & 2 == 0 { -r } else { r },
                c[2] + if i & 4 == 0 { -r } else { r },
            ]
        })
        .collect();
    bounds(&pts, o, axes, f).map(|b| Head {
        c,
        r,
        fwd: [p.head_yaw.sin(), 0.0, p.head_yaw.cos()],
        skin: p.tones[2],
        hair: p.tones[3],
        bounds: b,
    })
}

/// What one frame of a camera shows of one person, in pixels.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Coverage {
    /// Body and arms.
    pub body: u32,
    /// What the hands hold (box, laptop, phone, camera).
    pub held: u32,
    /// The face (the front of the head; its eyes and mouth aside).
    pub face: u32,
    /// The rest of the head (hair, the back and sides).
    pub hair: u32,
}

impl Coverage {
    /// All the person's pixels.
    pub fn total(&self) -> u32 {
        self.body + self.held + self.face + self.hair
    }

    /// The head's pixels.
    pub fn head(&self) -> u32 {
        self.face + self.hair
    }
}

/// What a frame of `cam` shows of each of the scene's people (in the
/// scene's order): the renderer's own geometry and occlusion, each surface
/// labelled with whose it is instead of its reflectance.
pub fn coverage(scene: &Scene, cam: Camera) -> Vec<Coverage> {
    coverage_in(VectorBuild::detected(), scene, cam)
}

vector_dispatch! {
    /// [`coverage`] in a given build; panics where the CPU cannot run it.
    fn coverage_in(scene: &Scene, cam: Camera) -> Vec<Coverage> => coverage_impl
}

// As `render_camera`'s: the same code for wider vectors, the same counts.
#[inline(always)]
fn coverage_impl(_: VectorBuild, scene: &Scene, cam: Camera) -> Vec<Coverage> {
    const NOBODY: f32 = -1.0;
    // Labels 1 + 4·person + part (body, held, face, hair); the eyes and
    // mouth keep their reflectance (below 1) and are not counted.
    let label = |i: usize, part: usize| 1.0 + (4 * i + part) as f32;
    let f = cam.focal();
    let axes = head_axes(scene.head);
    let o = [0.0, cam.height, 0.0];
    // The thread's own rays and buffers, reused: `fill_rays`, `room_depth`
    // and the fill below overwrite every pixel of the rays, depth and
    // labels (the only buffers read here), so nothing of the last call
    // shows through.
    let mut scratch = COVERAGE_SCRATCH
        .with(|s| s.borrow_mut().take())
        .unwrap_or_else(Scratch::new);
    let Scratch {
        dx, dy, dz, buf, ..
    } = &mut scratch;
    let (dx, dy, dz): (&[f32], &[f32], &[f32]) = {
        fill_rays(&axes, f, dx, dy, dz);
        (dx, dy, dz)
    };
    // Only the room's depth matters here; its surfaces are nobody's.
    room_depth(scene.place, o, dx, dy, dz, &mut buf.z);
    buf.albedo.fill(NOBODY);
    for mut s in scene
        .place
        .furniture
        .iter()
        .filter_map(|s| prepare(s, o, &axes, f))
    {
        s.albedo = NOBODY;
        draw_box(&s, dx, dy, dz, buf);
    }
    for (i, p) in scene.people.iter().enumerate() {
        let body = p.body(scene.place.floor_at(p.pos[0], p.pos[1]));
        for (k, part) in body.parts.iter().enumerate() {
            if let Some(mut s) = prepare(part, o, &axes, f) {
                s.albedo = label(i, (k >= body.held_from) as usize);
                draw_box(&s, dx, dy, dz, buf);
            }
        }
        if let Some(mut h) = prepare_head(p, &body, o, &axes, f) {
            h.skin = label(i, 2);
            h.hair = label(i, 3);
            draw_head(&h, o, dx, dy, dz, buf);
        }
    }
    let mut out = vec![Coverage::default(); scene.people.len()];
    for &a in &buf.albedo {
        if a >= 1.0 {
            let k = (a - 1.0).round() as usize;
            let c = &mut out[k / 4];
            match k % 4 {
                0 => c.body += 1,
                1 => c.held += 1,
                2 => c.face += 1,
                _ => c.hair += 1,
            }
        }
    }
    COVERAGE_SCRATCH.with(|s| *s.borrow_mut() = Some(scratch));
    out
}

/// Both frames of one instant: grey (8-bit) and depth (16-bit mm).
pub fn render(scene: &Scene, noise_seed: u64) -> (Frame, Frame) {
    (
        render_camera(scene, Camera::GRAY, noise_seed, false),
        render_camera(scene, Camera::DEPTH, noise_seed ^ 0x5bd1_e995_1234, true),
    )
}

/// Screen bounds of a set of world points, or the whole frame when some lie
/// behind the camera; `None` when it is all off screen.
fn bounds(pts: &[[f32; 3]], o: [f32; 3], axes: &[[f32; 3]; 3], f: f32) -> Option<[usize; 4]> {
    let (cx, cy) = (WIDTH as f32 / 2.0 - 0.5, HEIGHT as f32 / 2.0 - 0.5);
    let [right, up, fwd] = axes;
    let (mut u0, mut u1, mut v0, mut v1) = (
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::INFINITY,
        f32::NEG_INFINITY,
    );
    for &q in pts {
        let rel = [q[0] - o[0], q[1] - o[1], q[2] - o[2]];
        let z = dot(rel, *fwd);
        if z < 0.05 {
            if pts
                .iter()
                .all(|q| dot([q[0] - o[0], q[1] - o[1], q[2] - o[2]], *fwd) < 0.05)
            {
                return None;
            }
            return Some([0, WIDTH, 0, HEIGHT]);
        }
        let (u, v) = (cx + f * dot(rel, *right) / z, cy - f * dot(rel, *up) / z);
        u0 = u0.min(u);
        u1 = u1.max(u);
        v0 = v0.min(v);
        v1 = v1.max(v);
    }
    let cl = |x: f32, m: usize| (x.max(0.0) as usize).min(m);
    let b = [
        cl(u0.floor() - 1.0, WIDTH),
        cl(u1.ceil() + 2.0, WIDTH),
        cl(v0.floor() - 1.0, HEIGHT),
        cl(v1.ceil() + 2.0, HEIGHT),
    ];
    (b[0] < b[1] && b[2] < b[3]).then_some(b)
}

fn prepare(s: &Solid, o: [f32; 3], axes: &[[f32; 3]; 3], f: f32) -> Option<Prepared> {
    let (sn, cs) = s.yaw.sin_cos();
    let mut corners = [[0.0f32; 3]; 8];
    for (i, c) in corners.iter_mut().enumerate() {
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
    let b = bounds(&corners, o, axes, f)?;
    let rel = [o[0] - s.centre[0], o[1] - s.centre[1], o[2] - s.centre[2]];
    // World normals of the box's faces, lit.
    let lx = [cs, 0.0, -sn];
    let lz = [sn, 0.0, cs];
    let lit = |n: [f32; 3], sign: f32| 0.55 + 0.45 * (sign * dot(n, LIGHT_DIR)).max(0.0);
    Some(Prepared {
        o: [cs * rel[0] - sn * rel[2], rel[1], sn * rel[0] + cs * rel[2]],
        cs,
        sn,
        half: s.half,
        face_shade: [
            lit(lx, -1.0),
            lit(lx, 1.0),
            lit([0.0, 1.0, 0.0], -1.0),
            lit([0.0, 1.0, 0.0], 1.0),
            lit(lz, -1.0),
            lit(lz, 1.0),
        ],
        albedo: s.albedo,
        loss: s.depth_loss,
        bounds: b,
    })
}

impl Buffers {
    /// The four buffers' pixels in `r`, each its own slice.
    fn rows(&mut self, r: std::ops::Range<usize>) -> [&mut [f32]; 4] {
        [
            &mut self.z[r.clone()],
            &mut self.albedo[r.clone()],
            &mut self.loss[r.clone()],
            &mut self.shade[r],
        ]
    }

    fn copy_from(&mut self, o: &Buffers) {
        self.z.copy_from_slice(&o.z);
        self.albedo.copy_from_slice(&o.albedo);
        self.loss.copy_from_slice(&o.loss);
        self.shade.copy_from_slice(&o.shade);
    }
}

/// What a whole frame's geometry was drawn for: the background's key and
/// a hash of the people.
type FullKey = ([u32; 10], u64);

/// Per-thread buffers of a frame: ray directions and the frame's buffers.
struct Scratch {
    dx: Vec<f32>,
    dy: Vec<f32>,
    dz: Vec<f32>,
    buf: Buffers,
    /// The room and furniture as last drawn for each camera, and what they
    /// were drawn for: while the head is still (most of a step's last
    /// frames), the background is copied rather than traced again.
    background: [Option<([u32; 10], Buffers)>; 2],
    /// The whole frame's geometry as last drawn for each camera, with the
    /// background key and a hash of the people drawn: a still scene seen by
    /// a still head is copied (the sensor noise is drawn afresh anyway).
    full: [Option<(FullKey, Buffers)>; 2],
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Option<Scratch>> = const { std::cell::RefCell::new(None) };
    /// [`coverage`]'s own (its labels would spoil the rendering caches).
    static COVERAGE_SCRATCH: std::cell::RefCell<Option<Scratch>> = const { std::cell::RefCell::new(None) };
}

impl Scratch {
    fn new() -> Scratch {
        let n = WIDTH * HEIGHT;
        Scratch {
            dx: vec![0.0; n],
            dy: vec![0.0; n],
            dz: vec![0.0; n],
            buf: Buffers {
                z: vec![0.0; n],
                albedo: vec![0.0; n],
                loss: vec![0.0; n],
                shade: vec![0.0; n],
            },
            background: [None, None],
            full: [None, None],
        }
    }
}

/// Keeps a copy of `buf` in a cache slot, under `key`: into the slot's own
/// buffers where it has them (a fresh copy would cost page faults).
fn keep<K>(slot: &mut Option<(K, Buffers)>, key: K, buf: &Buffers) {
    match slot {
        Some((k, b)) => {
            *k = key;
            b.copy_from(buf);
        }
        None => *slot = Some((key, buf.clone())),
    }
}

/// The frame's buffers: distance along the optical axis, reflectance, the
/// chance of a lost depth reading, shading.
#[derive(Clone)]
struct Buffers {
    z: Vec<f32>,
    albedo: Vec<f32>,
    loss: Vec<f32>,
    shade: Vec<f32>,
}

fn render_camera(scene: &Scene, cam: Camera, seed: u64, depth: bool) -> Frame {
    render_camera_in(VectorBuild::detected(), scene, cam, seed, depth)
}

vector_dispatch! {
    /// [`render_camera`] in a given build; panics where the CPU cannot run it.
    fn render_camera_in(scene: &Scene, cam: Camera, seed: u64, depth: bool) -> Frame
        => render_camera_impl
}

// The same code compiled for wider vectors; results are identical (no
// operation is reordered or fused), only faster.
#[inline(always)]
fn render_camera_impl(_: VectorBuild, scene: &Scene, cam: Camera, seed: u64, depth: bool) -> Frame {
    let seed = (seed ^ (seed >> 32)) as u32;
    let f = cam.focal();
    let [yaw, pitch] = scene.head;
    let axes = head_axes(scene.head);
    let o = [0.0, cam.height, 0.0];
    // Ray directions, component by component (the forward component along
    // the optical axis is 1, so a ray's t is the depth along that axis).
    // Buffers are kept per thread: fresh ones would cost page faults at
    // every frame.
    let mut scratch = SCRATCH
        .with(|s| s.borrow_mut().take())
        .unwrap_or_else(Scratch::new);
    let Scratch {
        dx,
        dy,
        dz,
        buf,
        background,
        full,
    } = &mut scratch;
    fill_rays(&axes, f, dx, dy, dz);
    let r = scene.place.room;
    let key = [
        cam.hfov.to_bits(),
        cam.height.to_bits(),
        yaw.to_bits(),
        pitch.to_bits(),
        scene.light.to_bits(),
        scene.place.kind as u32,
        r[0].to_bits(),
        r[1].to_bits(),
        r[2].to_bits(),
        r[3].to_bits(),
    ];
    // People.
    let mut solids: Vec<Prepared> = Vec::new();
    let mut heads = Vec::new();
    for p in scene.people {
        let body = p.body(scene.place.floor_at(p.pos[0], p.pos[1]));
        solids.extend(body.parts.iter().filter_map(|s| prepare(s, o, &axes, f)));
        heads.extend(prepare_head(p, &body, o, &axes, f));
    }
    // What the people look like, hashed (FNV-1a over the parts' numbers).
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    let mut eat = |v: f32| {
        h ^= v.to_bits() as u64;
        h = h.wrapping_mul(0x100_0000_01b3);
    };
    for s in &solids {
        s.o.iter()
            .chain(&s.half)
            .chain(&[s.cs, s.sn, s.albedo, s.loss])
            .chain(&s.face_shade)
            .for_each(|&v| eat(v));
        s.bounds.iter().for_each(|&b| eat(b as f32));
    }
    for hd in &heads {
        hd.c.iter()
            .chain(&hd.fwd)
            .chain(&[hd.r, hd.skin, hd.hair])
            .for_each(|&v| eat(v));
    }
    let people_hash = h;
    let full_slot = &mut full[depth as usize];
    let still = full_slot
        .as_ref()
        .is_some_and(|(k, _)| *k == (key, people_hash));
    if !still {
        let slot = &mut background[depth as usize];
        match slot {
            Some((k, bg)) if *k == key => buf.copy_from(bg),
            _ => {
                room(scene.place, scene.light, o, dx, dy, dz, buf);
                for s in scene
                    .place
                    .furniture
                    .iter()
                    .filter_map(|s| prepare(s, o, &axes, f))
                {
                    draw_box(&s, dx, dy, dz, buf);
                }
                keep(slot, key, buf);
            }
        }
        for s in &solids {
            draw_box(s, dx, dy, dz, buf);
        }
        for hd in &heads {
            draw_head(hd, o, dx, dy, dz, buf);
        }
        // The frame becomes the cache by a swap, not a copy: the cache's
        // old buffers are drawn over next time (the background, copied or
        // traced, writes every pixel).
        match full_slot {
            Some((k, b)) => {
                *k = (key, people_hash);
                std::mem::swap(b, buf);
            }
            None => *full_slot = Some(((key, people_hash), buf.clone())),
        }
    }
    // The sensors read the cached frame where it is.
    let drawn = &full_slot.as_ref().expect("drawn above or still").1;
    let pixels = if depth {
        depth_sensor(drawn, seed)
    } else {
        grey_sensor(drawn, scene.light, seed)
    };
    SCRATCH.with(|s| *s.borrow_mut() = Some(scratch));
    Frame {
        width: WIDTH,
        height: HEIGHT,
        bits: if depth { 16 } else { 8 },
        pixels,
    }
}

/// Where a ray from `o` along `d` leaves the room: its t (the nearest of
/// the walls', the floor's or ceiling's), and the t of the side walls and of
/// floor or ceiling, which say which surface it hit.
#[inline(always)]
fn room_hit(place: &Place, o: [f32; 3], [x, y, z]: [f32; 3]) -> [f32; 3] {
    let [x0, x1, z0, z1] = place.room;
    let tx = (if x > 0.0 { x1 } else { x0 } - o[0]) / x;
    let ty = (if y > 0.0 { place.ceiling } else { 0.0 } - o[1]) / y;
    let tz = (if z > 0.0 { z1 } else { z0 } - o[2]) / z;
    [tx.min(ty).min(tz), tx, ty]
}

/// The room's distance alone along each ray, as [`room`] draws it (what
/// [`coverage`] needs of it: what hides people).
#[inline(always)]
fn room_depth(place: &Place, o: [f32; 3], dx: &[f32], dy: &[f32], dz: &[f32], out: &mut [f32]) {
    let n = dx.len();
    let (dx, dy, dz, out) = (&dx[..n], &dy[..n], &dz[..n], &mut out[..n]);
    for i in 0..n {
        out[i] = room_hit(place, o, [dx[i], dy[i], dz[i]])[0];
    }
}

/// The room: distance to the walls, floor or ceiling along each ray, and
/// the surface there. Written without branches so that it vectorises.
#[inline(always)]
fn room(
    place: &Place,
    light: f32,
    o: [f32; 3],
    dx: &[f32],
    dy: &[f32],
    dz: &[f32],
    out: &mut Buffers,
) {
    let [x0, x1, ..] = place.room;
    let [wz0, wz1, wy0, wy1] = place.window;
    let (fa0, fa1, wall) = (
        place.floor_albedo[0],
        place.floor_albedo[1],
        place.wall_albedo,
    );
    let n = dx.len();
    let (dx, dy, dz) = (&dx[..n], &dy[..n], &dz[..n]);
    let (oz, oa, ol, os) = (
        &mut out.z[..n],
        &mut out.albedo[..n],
        &mut out.loss[..n],
        &mut out.shade[..n],
    );
    for i in 0..n {
        let (x, y, z) = (dx[i], dy[i], dz[i]);
        let [t, tx, ty] = room_hit(place, o, [x, y, z]);
        let p = [o[0] + t * x, o[1] + t * y, o[2] + t * z];
        let window_light = 1.0 + 0.35 * light * (1.0 - (p[0] - x0) / (x1 - x0)).max(0.0);
        // (A single instruction where SSE4.1 or better is enabled, as in
        // the vector builds of this function.)
        let frac = |v: f32| v - v.floor();
        // Floor tiles of 0.6 m, two tones.
        let tile = (frac(p[0] / 1.2) < 0.5) != (frac(p[2] / 1.2) < 0.5);
        let floor_albedo = if tile { fa1 } else { fa0 };
        // Ceiling lamps every 2.5 m.
        let lamp =
            ((frac(p[0] / 2.5) - 0.5).abs() < 0.12) & ((frac(p[2] / 2.5) - 0.5).abs() < 0.12);
        // Wall panels with seams every 1.2 m, a skirting board.
        let along = if t == tx { p[2] } else { p[0] };
        let seam = frac(along / 1.2) < 0.02;
        let wall_albedo = if p[1] < 0.1 {
            0.3
        } else if seam {
            wall * 0.8
        } else {
            wall
        };
        let window =
            (t == tx) & (x < 0.0) & (p[2] > wz0) & (p[2] < wz1) & (p[1] > wy0) & (p[1] < wy1);
        let is_floor = (t == ty) & (y < 0.0);
        let is_ceiling = (t == ty) & (y >= 0.0);
        let albedo = if is_floor {
            floor_albedo
        } else if is_ceiling {
            if lamp {
                1.6
            } else {
                0.8
            }
        } else if window {
            1.3 * light + 0.2
        } else {
            wall_albedo
        };
        let shade = if is_floor {
            0.7 * window_light
        } else if is_ceiling {
            0.75
        } else if window {
            1.0
        } else {
            0.85 * window_light
        };
        oz[i] = t;
        oa[i] = albedo;
        ol[i] = if window { 0.95 } else { 0.0 };
        os[i] = shade;
    }
}

#[inline(always)]
fn draw_box(s: &Prepared, dx: &[f32], dy: &[f32], dz: &[f32], out: &mut Buffers) {
    let [u0, u1, v0, v1] = s.bounds;
    for v in v0..v1 {
        let (r, n) = padded_row(v, u0, u1);
        let [zb, ab, lb, sb] = out.rows(r.clone());
        box_row(s, n, &dx[r.clone()], &dy[r.clone()], &dz[r], zb, ab, lb, sb);
    }
}

/// Row `v`'s pixels `u0..u1` (how many: the second value), the range
/// carried on to a multiple of [`LANES`] pixels where the frame allows:
/// the row loops leave the pixels past `u1` as they were, and whole vectors
/// spare them a scalar tail (most boxes are a few vectors wide).
fn padded_row(v: usize, u0: usize, u1: usize) -> (std::ops::Range<usize>, usize) {
    let (start, n) = (v * WIDTH + u0, u1 - u0);
    (
        start..(start + n.next_multiple_of(LANES)).min(WIDTH * HEIGHT),
        n,
    )
}

/// Pixels in an AVX2 vector. The AVX-512 build, 16 wide, is left a tail of
/// at most 8 (up to 15 before); 16 here cost AVX2 a little (not measured
/// on AVX-512).
const LANES: usize = 8;

/// One row of [`draw_box`], its first `inside` pixels. Each buffer is a
/// slice argument of its own, which tells the compiler that they do not
/// overlap: the loop then vectorises (borrowed from one `&mut Buffers`, it
/// did not in the AVX2 build).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn box_row(
    s: &Prepared,
    inside: usize,
    dx: &[f32],
    dy: &[f32],
    dz: &[f32],
    zb: &mut [f32],
    ab: &mut [f32],
    lb: &mut [f32],
    sb: &mut [f32],
) {
    // The box's numbers as locals: read through `s` inside the loop, one
    // of the two places that draw boxes was left scalar.
    let (fs, o, half, cs, sn, albedo, loss) =
        (s.face_shade, s.o, s.half, s.cs, s.sn, s.albedo, s.loss);
    let n = zb.len();
    // Slices of one length, so that the loop has no bounds checks.
    let (dx, dy, dz, ab, lb, sb) = (
        &dx[..n],
        &dy[..n],
        &dz[..n],
        &mut ab[..n],
        &mut lb[..n],
        &mut sb[..n],
    );
    for j in 0..n {
        // The ray's direction in the box's frame, then the slab test.
        let d = [cs * dx[j] - sn * dz[j], dy[j], sn * dx[j] + cs * dz[j]];
        let slab = |k: usize| {
            let inv = 1.0 / d[k];
            let a = (-half[k] - o[k]) * inv;
            let b = (half[k] - o[k]) * inv;
            (a.min(b), a.max(b))
        };
        let (l0, h0) = slab(0);
        let (l1, h1) = slab(1);
        let (l2, h2) = slab(2);
        let tn = l0.max(l1).max(l2);
        let tf = h0.min(h1).min(h2);
        // The face it enters through: the axis of the latest entry, its side
        // by the direction of travel.
        let (s0, s1, s2) = (
            if d[0] < 0.0 { fs[1] } else { fs[0] },
            if d[1] < 0.0 { fs[3] } else { fs[2] },
            if d[2] < 0.0 { fs[5] } else { fs[4] },
        );
        let shade = if tn == l0 {
            s0
        } else if tn == l1 {
            s1
        } else {
            s2
        };
        let hit = (j < inside) & (tn <= tf) & (tn > 0.0) & (tn < zb[j]);
        zb[j] = if hit { tn } else { zb[j] };
        ab[j] = if hit { albedo } else { ab[j] };
        lb[j] = if hit { loss } else { lb[j] };
        sb[j] = if hit { shade } else { sb[j] };
    }
}

#[inline(always)]
fn draw_head(h: &Head, o: [f32; 3], dx: &[f32], dy: &[f32], dz: &[f32], out: &mut Buffers) {
    let [u0, u1, v0, v1] = h.bounds;
    let oc = [o[0] - h.c[0], o[1] - h.c[1], o[2] - h.c[2]];
    let c = dot(oc, oc) - h.r * h.r;
    for v in v0..v1 {
        let (r, n) = padded_row(v, u0, u1);
        let [zb, ab, lb, sb] = out.rows(r.clone());
        head_row(
            h,
            oc,
            c,
            n,
            &dx[r.clone()],
            &dy[r.clone()],
            &dz[r],
            zb,
            ab,
            lb,
            sb,
        );
    }
}

/// One row of [`draw_head`], its first `inside` pixels; its buffers apart
/// as in [`box_row`].
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn head_row(
    h: &Head,
    oc: [f32; 3],
    c: f32,
    inside: usize,
    dx: &[f32],
    dy: &[f32],
    dz: &[f32],
    zb: &mut [f32],
    ab: &mut [f32],
    lb: &mut [f32],
    sb: &mut [f32],
) {
    // As in [`box_row`], the head's numbers as locals.
    let (radius, fwd, head_skin, hair) = (h.r, h.fwd, h.skin, h.hair);
    let n = zb.len();
    let (dx, dy, dz, ab, lb, sb) = (
        &dx[..n],
        &dy[..n],
        &dz[..n],
        &mut ab[..n],
        &mut lb[..n],
        &mut sb[..n],
    );
    for i in 0..n {
        let d = [dx[i], dy[i], dz[i]];
        let a = dot(d, d);
        let b = dot(oc, d);
        let disc = b * b - a * c;
        let t = (-b - disc.max(0.0).sqrt()) / a;
        let hit = (i < inside) & (disc >= 0.0) & (t > 0.0) & (t < zb[i]);
        let nrm = [
            (oc[0] + t * d[0]) / radius,
            (oc[1] + t * d[1]) / radius,
            (oc[2] + t * d[2]) / radius,
        ];
        let facing = dot(nrm, fwd);
        // The face: skin on the side the head faces, with eyes and a
        // mouth; hair elsewhere and on top.
        let side = nrm[0] * fwd[2] - nrm[2] * fwd[0];
        let face = (facing > 0.3) & (nrm[1] < 0.55);
        let eye = (nrm[1] > 0.08) & (nrm[1] < 0.3) & ((side.abs() - 0.33).abs() < 0.12);
        let mouth = (nrm[1] < -0.28) & (nrm[1] > -0.42) & (side.abs() < 0.22);
        let skin = if eye {
            0.08
        } else if mouth {
            0.25
        } else {
            head_skin
        };
        let albedo = if face { skin } else { hair };
        let loss = if face { 0.0 } else { 0.25 };
        let shade = 0.55 + 0.45 * dot(nrm, LIGHT_DIR).max(0.0);
        zb[i] = if hit { t } else { zb[i] };
        ab[i] = if hit { albedo } else { ab[i] };
        lb[i] = if hit { loss } else { lb[i] };
        sb[i] = if hit { shade } else { sb[i] };
    }
}

/// Sensor noise: a fixed table of uniforms in [0, 1), read from an offset
/// that the frame's seed picks. Cheaper than hashing every pixel, and as
/// reproducible.
fn noise_table() -> &'static [f32] {
    static TABLE: std::sync::OnceLock<Vec<f32>> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        (0..NOISE_LEN as u32 + 4 * (WIDTH * HEIGHT) as u32)
            .map(|i| (hash(0x5EED, i) >> 8) as f32 / (1u32 << 24) as f32)
            .collect()
    })
}

const NOISE_LEN: usize = 1 << 20;

/// A frame's window of the noise table for one use.
fn noise(seed: u32, k: u32) -> &'static [f32] {
    let off = (hash(seed, k) as usize) % NOISE_LEN;
    &noise_table()[off..off + WIDTH * HEIGHT]
}

#[inline(always)]
fn grey_sensor(b: &Buffers, light: f32, seed: u32) -> Vec<u16> {
    let gain = 255.0 * light * 0.85;
    let n = b.z.len();
    let (al, sh) = (&b.albedo[..n], &b.shade[..n]);
    let (n1, n2) = (&noise(seed, 1)[..n], &noise(seed, 2)[..n]);
    let mut out = vec![0u16; n];
    for i in 0..n {
        // Triangular noise of about ±2.5 levels.
        let noise = (n1[i] + n2[i] - 1.0) * 5.0;
        // Non-negative after the clamp, so +½ and truncation rounds.
        // `max` then `min` is `clamp` but for NaN, which `as` made 0 and
        // these make 0.5: the same pixel, and always in [0.5, 255.5].
        #[allow(clippy::manual_clamp)]
        let v = (gain * al[i] * sh[i] + noise).max(0.0).min(255.0) + 0.5;
        // SAFETY: finite and within i32 (above).
        out[i] = unsafe { v.to_int_unchecked::<i32>() } as u16;
    }
    out
}

#[inline(always)]
fn depth_sensor(b: &Buffers, seed: u32) -> Vec<u16> {
    let n = b.z.len();
    let (zb, lb) = (&b.z[..n], &b.loss[..n]);
    let (n1, n2, n3) = (
        &noise(seed, 3)[..n],
        &noise(seed, 4)[..n],
        &noise(seed, 5)[..n],
    );
    let mut mm = vec![0u16; n];
    for i in 0..n {
        let z = zb[i];
        // Quantisation growing with the square of the distance, noise of
        // half a step, lost readings on dark or shiny surfaces; rounding by
        // +½ and truncation (the values are positive).
        let step = 0.00285 * z * z;
        let ok = (0.5..=4.0).contains(&z) & (n1[i] >= lb[i]);
        // Where `ok`, both values are finite and small (z in [0.5, 4], the
        // noise in [0, 1)), so truncating them is what `as i32` does; the
        // others are replaced by 0 first. Saturating `as i32` on all pixels
        // had been converted one lane at a time.
        let q = (z + 0.5 * step * (n2[i] + n3[i] - 1.0) * 2.0) / step + 0.5;
        let q = if ok { q } else { 0.0 };
        // SAFETY: `q` is finite and within i32 (above).
        let zq = unsafe { q.to_int_unchecked::<i32>() } as f32 * step;
        let mm_value = if ok { zq * 1000.0 + 0.5 } else { 0.0 };
        // SAFETY: as `q`: at most about 4100.5, or 0.
        mm[i] = unsafe { mm_value.to_int_unchecked::<i32>() } as u16;
    }
    // Edge dropout: where depth jumps, the projected pattern is lost. Each
    // row's pixels from the second on, beside their left and upper
    // neighbours: slices of one length, so that the loop vectorises.
    let drop = &noise(seed, 6)[..n];
    for v in 1..HEIGHT {
        let row = v * WIDTH + 1..(v + 1) * WIDTH;
        let k = row.len();
        let (z, left, up) = (
            &zb[row.clone()][..k],
            &zb[row.start - 1..row.end - 1][..k],
            &zb[row.start - WIDTH..row.end - WIDTH][..k],
        );
        let (dr, out) = (&drop[row.clone()][..k], &mut mm[row][..k]);
        for i in 0..k {
            let jump = ((z[i] - left[i]).abs() > 0.12) | ((z[i] - up[i]).abs() > 0.12);
            // A mask, not `if … { 0 } else { out[i] }`: that one became a
            // branch and a store of the old value, which AVX2 (no 16-bit
            // masked stores) did not vectorise.
            out[i] &= (!(jump & (dr[i] < 0.6)) as u16).wrapping_neg();
        }
    }
    mm
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Behaviour;
    use crate::place::PlaceKind;
    use crate::world::World;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// The vector builds' promise: no operation reordered or fused, so the
    /// same pixels and the same counts as the portable code, in every build
    /// this CPU runs; and coverage's depth-only room is the room's depth.
    #[test]
    fn the_vector_builds_draw_and_count_what_the_portable_code_does() {
        let b = Behaviour::default();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let fresh = || SCRATCH.with(|s| *s.borrow_mut() = None);
        let builds = VectorBuild::available();
        let mut seen = 0;
        for kind in PlaceKind::ALL {
            let mut w = World::new(Place::new(kind), 12.0);
            for _ in 0..4 {
                w.spawn(&mut rng, &b);
            }
            for step in 0..6 {
                for _ in 0..20 {
                    w.tick(&mut rng, &b);
                }
                let head = [-0.8 + 0.3 * step as f32, 0.1];
                let scene = Scene {
                    place: &w.place,
                    people: &w.people,
                    head,
                    light: w.light(),
                };
                let counts = coverage_in(VectorBuild::Portable, &scene, Camera::GRAY);
                for &build in &builds {
                    assert_eq!(
                        counts,
                        coverage_in(build, &scene, Camera::GRAY),
                        "{build:?}"
                    );
                }
                seen += counts.iter().filter(|c| c.total() > 0).count();
                for (cam, depth) in [(Camera::GRAY, false), (Camera::DEPTH, true)] {
                    fresh();
                    let portable = render_camera_in(VectorBuild::Portable, &scene, cam, 7, depth);
                    for &build in &builds {
                        fresh();
                        let frame = render_camera_in(build, &scene, cam, 7, depth);
                        assert!(
                            frame.pixels == portable.pixels,
                            "{build:?}, {kind:?} {step}"
                        );
                    }
                }
                let mut s = Scratch::new();
                let o = [0.0, Camera::GRAY.height, 0.0];
                fill_rays(
                    &head_axes(head),
                    Camera::GRAY.focal(),
                    &mut s.dx,
                    &mut s.dy,
                    &mut s.dz,
                );
                room(&w.place, w.light(), o, &s.dx, &s.dy, &s.dz, &mut s.buf);
                let mut z = vec![0.0; s.dx.len()];
                room_depth(&w.place, o, &s.dx, &s.dy, &s.dz, &mut z);
                assert!(z
                    .iter()
                    .zip(&s.buf.z)
                    .all(|(a, b)| a.to_bits() == b.to_bits()));
            }
        }
        assert!(
            seen > 10,
            "only {seen} people in view: the test shows little"
        );
    }
}
