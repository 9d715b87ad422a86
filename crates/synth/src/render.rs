//! Ray-cast renderer for synthetic buildings: equirectangular panoramas, skybox faces, the
//! visibility statistics the describer uses, and line-of-sight tests for the `visible`
//! matrix. All four go through the same [`Tracer::trace`], so a description only names what
//! a panorama shows and the two image formats agree pixel for pixel in direction.
//!
//! A ray starts in the camera's room box. It hits the nearest of the room's objects (boxes,
//! cylinders, spheres) or the box itself (wall, floor, ceiling). A wall hit inside a doorway
//! continues into the neighbouring room, one inside a mirror bounces back, and one inside a
//! window shows a procedural outdoors. Surfaces are textured in their own coordinates (wall
//! patterns, floor planks/tiles, book spines, oven doors...) and lit by one ceiling lamp per
//! room plus ambient light, with soft darkening in corners and a faint distance fog.
//!
//! Conventions (formats.md §4 and §2): equirect column u looks at heading
//! (u/W − 0.5)·2π, heading h being the direction (sin h, cos h, 0), top row straight up.
//! Skybox face k ∈ 1..4 looks at heading (k − 3)·90° (face 3 = heading 0 = world +y, the
//! pose's column 2), with image x = right and image y = down; face 0 looks up with its
//! bottom edge against face 3's top edge, face 5 looks down with its top edge against face
//! 3's bottom edge.

use std::f32::consts::PI;

use rayon::prelude::*;

use super::catalog::{FloorKind, Rgb, WallPattern};
use super::geom::{Ray, V3, face_normal, hash01, ray_box, ray_cylinder, ray_sphere, v3};
use super::scene::{Decal, DecalLook, Mat, Prim, Room, WallStyle, World};

/// Most room-to-room hops (doorways, mirror bounces) a ray may take.
const MAX_HOPS: usize = 6;

/// What a ray saw.
#[derive(Clone, Copy, Debug)]
pub struct Sample {
    pub rgb: Rgb,
    /// First object hit before any mirror bounce (mirrors count as the mirror object).
    pub object: Option<u32>,
    /// Room of the surface that ended the ray (the camera's room unless it went through a
    /// doorway); `None` when it bounced off a mirror.
    pub room: Option<u32>,
}

#[derive(Clone, Debug)]
struct Opening {
    s0: f32,
    s1: f32,
    z0: f32,
    z1: f32,
    to: u32,
}

#[derive(Clone, Debug)]
struct RRoom {
    lo: V3,
    hi: V3,
    openings: [Vec<Opening>; 4],
    /// Decal object ids per wall.
    decals: [Vec<u32>; 4],
    /// Solid object ids.
    objects: Vec<u32>,
    light: V3,
}

/// Precomputed render view of a [`World`].
pub struct Tracer<'w> {
    world: &'w World,
    rooms: Vec<RRoom>,
}

impl<'w> Tracer<'w> {
    pub fn new(world: &'w World) -> Tracer<'w> {
        let mut rooms: Vec<RRoom> = world
            .rooms
            .iter()
            .map(|r| {
                let lo = v3(r.rect.x0 as f32, r.rect.y0 as f32, r.z0 as f32);
                let hi = v3(r.rect.x1 as f32, r.rect.y1 as f32, r.z1 as f32);
                let light = v3(0.5 * (lo.x + hi.x), 0.5 * (lo.y + hi.y), hi.z - 0.3);
                RRoom {
                    lo,
                    hi,
                    openings: Default::default(),
                    decals: Default::default(),
                    objects: Vec::new(),
                    light,
                }
            })
            .collect();
        for d in &world.doors {
            for (k, &r) in d.rooms.iter().enumerate() {
                if let Some(w) = world.rooms[r].wall_on(d.axis, d.coord) {
                    rooms[r].openings[w as usize].push(Opening {
                        s0: d.s0 as f32,
                        s1: d.s1 as f32,
                        z0: d.z0 as f32,
                        z1: d.z1 as f32,
                        to: d.rooms[1 - k] as u32,
                    });
                }
            }
        }
        for (i, o) in world.objects.iter().enumerate() {
            match o.decal {
                Some(dc) => rooms[o.room].decals[dc.wall as usize].push(i as u32),
                None => rooms[o.room].objects.push(i as u32),
            }
        }
        Tracer { world, rooms }
    }

    /// Trace one ray from `o` (inside room `room`) in unit direction `d`; `pix` is the
    /// angular size of a pixel (radians), used to blur patterns too fine to show.
    pub fn trace(&self, mut o: V3, mut d: V3, mut room: usize, pix: f32) -> Sample {
        let mut tint = [1.0f32; 3];
        let mut travelled = 0.0f32;
        let mut first_object: Option<u32> = None;
        let mut bounced = false;
        for _ in 0..MAX_HOPS {
            let rr = &self.rooms[room];
            let ray = Ray::new(o, d);
            let (t_exit, axis, high) = exit_box(&ray, rr.lo, rr.hi);
            // Nearest solid object.
            let mut best = t_exit;
            let mut hit: Option<(u32, usize, V3, u8)> = None;
            for &oid in &rr.objects {
                let ob = &self.world.objects[oid as usize];
                if !box_reachable(&ray, ob.lo, ob.hi, best) {
                    continue;
                }
                for pi in ob.prims.clone() {
                    if let Some((t, n, face)) = hit_prim(&ray, &self.world.prims[pi], best) {
                        best = t;
                        hit = Some((oid, pi, n, face));
                    }
                }
            }
            if let Some((oid, pi, n, face)) = hit {
                let p = ray.at(best);
                travelled += best;
                if first_object.is_none() && !bounced {
                    first_object = Some(oid);
                }
                let (base, emissive) = prim_colour(&self.world.prims[pi], p, n, face);
                let c = if emissive {
                    base
                } else {
                    lit(base, p, n, rr.light, 0.0)
                };
                return Sample {
                    rgb: finish(c, tint, travelled),
                    object: first_object,
                    room: (!bounced).then_some(room as u32),
                };
            }
            let t = t_exit.max(0.0);
            let p = ray.at(t);
            travelled += t;
            let world_room = &self.world.rooms[room];
            if axis == 2 {
                // Floor or ceiling.
                let c = if high {
                    ceiling_colour(world_room, rr, p)
                } else {
                    let fp = travelled * pix / d.z.abs().max(0.2);
                    let base = floor_colour(world_room, p, fp);
                    let ao = corner_ao_floor(rr, p);
                    mul(lit(base, p, v3(0.0, 0.0, 1.0), rr.light, 0.0), ao)
                };
                return Sample {
                    rgb: finish(c, tint, travelled),
                    object: first_object,
                    room: (!bounced).then_some(room as u32),
                };
            }
            let wall = axis * 2 + high as usize;
            let s = if axis == 0 { p.y } else { p.x };
            // Through a doorway?
            if let Some(op) = rr.openings[wall]
                .iter()
                .find(|op| s >= op.s0 && s <= op.s1 && p.z >= op.z0 && p.z <= op.z1)
            {
                room = op.to as usize;
                o = p + d * 1e-4;
                continue;
            }
            let n = inward_normal(wall);
            // A decal?
            let mut decal_hit = None;
            for &oid in &rr.decals[wall] {
                let dc = self.world.objects[oid as usize]
                    .decal
                    .as_ref()
                    .expect("decal object");
                if s >= dc.s0 && s <= dc.s1 && p.z >= dc.z0 && p.z <= dc.z1 {
                    decal_hit = Some((oid, dc));
                    break;
                }
            }
            if let Some((oid, dc)) = decal_hit {
                if first_object.is_none() && !bounced {
                    first_object = Some(oid);
                }
                match decal_colour(dc, s, p.z, d, wall) {
                    DecalPaint::Reflect => {
                        d = reflect(d, n);
                        o = p + d * 1e-4;
                        tint = [tint[0] * 0.78, tint[1] * 0.82, tint[2] * 0.86];
                        bounced = true;
                        continue;
                    }
                    DecalPaint::Emit(c) => {
                        return Sample {
                            rgb: finish(c, tint, travelled),
                            object: first_object,
                            room: (!bounced).then_some(room as u32),
                        };
                    }
                    DecalPaint::Paint(c) => {
                        let c = lit(c, p, n, rr.light, wall_tone(wall));
                        return Sample {
                            rgb: finish(c, tint, travelled),
                            object: first_object,
                            room: (!bounced).then_some(room as u32),
                        };
                    }
                    DecalPaint::Wall => {}
                }
            }
            let fp = travelled * pix / d.dot(n).abs().max(0.2);
            let base = wall_colour(world_room, rr, wall, s, p.z, fp);
            let ao = corner_ao_wall(rr, wall, s, p.z);
            let c = mul(lit(base, p, n, rr.light, wall_tone(wall)), ao);
            return Sample {
                rgb: finish(c, tint, travelled),
                object: first_object,
                room: (!bounced).then_some(room as u32),
            };
        }
        Sample {
            rgb: [0.05, 0.05, 0.05],
            object: first_object,
            room: None,
        }
    }

    /// Can a person standing at `a` (in room `room`) see the point `b`? Walls block, doorways
    /// do not; furniture is ignored.
    pub fn line_of_sight(&self, a: V3, room: usize, b: V3) -> bool {
        let delta = b - a;
        let dist = delta.len();
        if dist < 1e-6 {
            return true;
        }
        let d = delta * (1.0 / dist);
        let mut o = a;
        let mut room = room;
        let mut left = dist;
        for _ in 0..MAX_HOPS * 2 {
            let rr = &self.rooms[room];
            let ray = Ray::new(o, d);
            let (t, axis, high) = exit_box(&ray, rr.lo, rr.hi);
            if t >= left {
                return true;
            }
            if axis == 2 {
                return false;
            }
            let p = ray.at(t);
            let wall = axis * 2 + high as usize;
            let s = if axis == 0 { p.y } else { p.x };
            match rr.openings[wall]
                .iter()
                .find(|op| s >= op.s0 && s <= op.s1 && p.z >= op.z0 && p.z <= op.z1)
            {
                Some(op) => {
                    room = op.to as usize;
                    o = p + d * 1e-4;
                    left -= t + 1e-4;
                }
                None => return false,
            }
        }
        false
    }
}

/// Exit distance from inside a box and the exit plane: (t, axis, high side?).
fn exit_box(r: &Ray, lo: V3, hi: V3) -> (f32, usize, bool) {
    let mut best = (f32::INFINITY, 2, true);
    for axis in 0..3 {
        let dd = r.d.get(axis);
        if dd == 0.0 {
            continue;
        }
        let (plane, high) = if dd > 0.0 {
            (hi.get(axis), true)
        } else {
            (lo.get(axis), false)
        };
        let t = (plane - r.o.get(axis)) * r.inv.get(axis);
        if t < best.0 {
            best = (t, axis, high);
        }
    }
    best
}

/// Does the ray touch the box before `tmax` (starting inside counts)?
fn box_reachable(r: &Ray, lo: V3, hi: V3, tmax: f32) -> bool {
    let mut t0 = 0.0f32;
    let mut t1 = tmax;
    for axis in 0..3 {
        let inv = r.inv.get(axis);
        let o = r.o.get(axis);
        let mut a = (lo.get(axis) - o) * inv;
        let mut b = (hi.get(axis) - o) * inv;
        if a > b {
            std::mem::swap(&mut a, &mut b);
        }
        if a.is_nan() || b.is_nan() {
            continue;
        }
        t0 = t0.max(a);
        t1 = t1.min(b);
        if t0 > t1 {
            return false;
        }
    }
    true
}

fn hit_prim(r: &Ray, p: &Prim, tmax: f32) -> Option<(f32, V3, u8)> {
    match *p {
        Prim::Box { lo, hi, .. } => {
            ray_box(r, lo, hi, 1e-4, tmax).map(|(t, f)| (t, face_normal(f), f))
        }
        Prim::Cyl {
            cx,
            cy,
            r: rad,
            z0,
            z1,
            ..
        } => ray_cylinder(r, cx, cy, rad, z0, z1, 1e-4, tmax).map(|(t, n)| (t, n, 255)),
        Prim::Sphere { c, r: rad, .. } => {
            ray_sphere(r, c, rad, 1e-4, tmax).map(|(t, n)| (t, n, 255))
        }
    }
}

fn inward_normal(wall: usize) -> V3 {
    match wall {
        0 => v3(1.0, 0.0, 0.0),
        1 => v3(-1.0, 0.0, 0.0),
        2 => v3(0.0, 1.0, 0.0),
        _ => v3(0.0, -1.0, 0.0),
    }
}

/// Walls facing east/west are a touch darker, so corners read.
fn wall_tone(wall: usize) -> f32 {
    if wall < 2 { -0.06 } else { 0.0 }
}

fn reflect(d: V3, n: V3) -> V3 {
    d - n * (2.0 * d.dot(n))
}

fn mul(c: Rgb, k: f32) -> Rgb {
    [c[0] * k, c[1] * k, c[2] * k]
}

fn mix(a: Rgb, b: Rgb, t: f32) -> Rgb {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

/// Ambient plus the room lamp, falling off with distance.
fn lit(c: Rgb, p: V3, n: V3, light: V3, tone: f32) -> Rgb {
    let l = light - p;
    let dist2 = l.dot(l);
    let diffuse = (n.dot(l) / dist2.sqrt().max(1e-4)).max(0.0);
    let k = 0.5 + tone + 0.62 * diffuse / (1.0 + 0.05 * dist2);
    mul(c, k)
}

/// Fog with distance, mirror tint, clamp.
fn finish(c: Rgb, tint: [f32; 3], travelled: f32) -> Rgb {
    let f = 1.0 - (-travelled / 45.0).exp();
    let fogged = mix(c, [0.55, 0.55, 0.58], f);
    [
        (fogged[0] * tint[0]).clamp(0.0, 1.0),
        (fogged[1] * tint[1]).clamp(0.0, 1.0),
        (fogged[2] * tint[2]).clamp(0.0, 1.0),
    ]
}

fn corner_ao_wall(rr: &RRoom, wall: usize, s: f32, z: f32) -> f32 {
    let (a, b) = if wall < 2 {
        (rr.lo.y, rr.hi.y)
    } else {
        (rr.lo.x, rr.hi.x)
    };
    let e = (s - a)
        .min(b - s)
        .min(z - rr.lo.z)
        .min(rr.hi.z - z)
        .max(0.0);
    1.0 - 0.28 * (-e / 0.14).exp()
}

fn corner_ao_floor(rr: &RRoom, p: V3) -> f32 {
    let e = (p.x - rr.lo.x)
        .min(rr.hi.x - p.x)
        .min(p.y - rr.lo.y)
        .min(rr.hi.y - p.y)
        .max(0.0);
    1.0 - 0.3 * (-e / 0.14).exp()
}

fn frac(x: f32) -> f32 {
    x - x.floor()
}

/// The wall pattern at wall coordinate `s` (world, along the wall) and height `z`, with
/// skirting boards and door frames in the trim colour.
fn wall_colour(room: &Room, rr: &RRoom, wall: usize, s: f32, z: f32, fp: f32) -> Rgb {
    let trim = room.trim.rgb();
    let h = z - rr.lo.z;
    if h < 0.09 {
        return trim;
    }
    for op in &rr.openings[wall] {
        let fw = 0.07;
        if s > op.s0 - fw && s < op.s1 + fw && z < op.z1 + fw && z > op.z0 - 0.01 {
            return trim;
        }
    }
    let start = if wall < 2 { rr.lo.y } else { rr.lo.x };
    pattern(&room.wall, s - start, h, trim, fp)
}

/// Blend a detailed colour towards the area average once the pixel footprint `fp` (m)
/// nears the size of the detail, so distant stripes and bricks do not alias into moiré.
fn aa(detail: Rgb, avg: Rgb, fp: f32, feature: f32) -> Rgb {
    let k = ((fp / feature - 0.3) / 0.6).clamp(0.0, 1.0);
    if k == 0.0 {
        detail
    } else {
        mix(detail, avg, k)
    }
}

/// Wall pattern colour in wall coordinates (u along the wall from its start, v up), for a
/// pixel footprint of `fp` metres.
pub fn pattern(style: &WallStyle, u: f32, v: f32, trim: Rgb, fp: f32) -> Rgb {
    let c1 = style.colour.rgb();
    let c2 = style.colour2.rgb();
    let sc = style.scale;
    match style.pattern {
        WallPattern::Plain => c1,
        WallPattern::Stripes => aa(
            if frac(u / sc) < 0.4 { c2 } else { c1 },
            mix(c1, c2, 0.4),
            fp,
            sc * 0.4,
        ),
        WallPattern::Checks => {
            let c = if ((u / sc).floor() as i32 + (v / sc).floor() as i32).rem_euclid(2) == 0 {
                c2
            } else {
                c1
            };
            aa(c, mix(c1, c2, 0.5), fp, sc)
        }
        WallPattern::Dots => {
            let row = (v / sc).floor();
            let shift = if (row as i32).rem_euclid(2) == 0 {
                0.0
            } else {
                0.5
            };
            let du = frac(u / sc + shift) - 0.5;
            let dv = frac(v / sc) - 0.5;
            let c = if du * du + dv * dv < 0.2 * 0.2 {
                c2
            } else {
                c1
            };
            aa(c, mix(c1, c2, 0.126), fp, sc * 0.4)
        }
        WallPattern::Diamonds => {
            let du = (frac(u / sc) - 0.5).abs();
            let dv = (frac(v / (sc * 1.4)) - 0.5).abs();
            let m = du + dv;
            let c = if m < 0.3 {
                c2
            } else if (m - 0.5).abs() < 0.03 {
                mix(c1, c2, 0.5)
            } else {
                c1
            };
            aa(c, mix(c1, c2, 0.22), fp, sc * 0.3)
        }
        WallPattern::Wainscot => {
            if v < sc {
                // Panelled lower part with vertical panel grooves.
                if frac(u / 0.55) < 0.04 || (v > sc - 0.08) {
                    mul(c2, 0.85)
                } else {
                    c2
                }
            } else if v < sc + 0.05 {
                trim
            } else {
                c1
            }
        }
        WallPattern::Brick => {
            let bh = 0.075;
            let bw = 0.24;
            let row = (v / bh).floor();
            let off = if (row as i32).rem_euclid(2) == 0 {
                0.0
            } else {
                0.5
            };
            let col = (u / bw + off).floor();
            let mu = frac(u / bw + off) * bw;
            let mv = frac(v / bh) * bh;
            let c = if mu < 0.012 || mv < 0.012 {
                c2
            } else {
                mul(c1, 0.88 + 0.2 * hash01(col as i32, row as i32, 7))
            };
            aa(c, mix(c1, c2, 0.2), fp, 0.03)
        }
    }
}

fn floor_colour(room: &Room, p: V3, fp: f32) -> Rgb {
    let c1 = room.floor.colour.rgb();
    let c2 = room.floor.colour2.rgb();
    // Planks run along the room's long side.
    let long_x = room.rect.w() >= room.rect.d();
    let (u, v) = if long_x { (p.x, p.y) } else { (p.y, p.x) };
    match room.floor.kind {
        FloorKind::Wood => {
            let pw = 0.19;
            let row = (v / pw).floor();
            let plank_len = 1.3;
            let off = hash01(row as i32, 3, 1) * plank_len;
            let col = ((u + off) / plank_len).floor();
            let seam = frac(v / pw) < 0.04 || frac((u + off) / plank_len) < 0.006;
            let k = 0.86 + 0.22 * hash01(row as i32, col as i32, 2);
            let grain =
                0.04 * ((u * 9.0 + v * 40.0 + 3.0 * hash01(row as i32, col as i32, 5)).sin());
            let c = if seam {
                mul(c1, 0.6)
            } else {
                mul(c1, k + grain)
            };
            aa(c, mul(c1, 0.95), fp, 0.06)
        }
        FloorKind::Tiles => {
            let ts = if room.rect.area() < 8.0 { 0.3 } else { 0.5 };
            let (fu, fv) = (frac(p.x / ts), frac(p.y / ts));
            let grout = mix(c1, [0.45, 0.45, 0.45], 0.6);
            let k = 0.95 + 0.08 * hash01((p.x / ts).floor() as i32, (p.y / ts).floor() as i32, 4);
            let c = if fu < 0.03 || fv < 0.03 {
                grout
            } else {
                mul(c1, k)
            };
            aa(c, mix(c1, grout, 0.06), fp, ts * 0.12)
        }
        FloorKind::Carpet => {
            let k = 0.94 + 0.08 * hash01((p.x * 50.0) as i32, (p.y * 50.0) as i32, 6);
            mul(c1, k)
        }
        FloorKind::Checker => {
            let ts = 0.4;
            let even = ((p.x / ts).floor() as i32 + (p.y / ts).floor() as i32).rem_euclid(2) == 0;
            aa(if even { c1 } else { c2 }, mix(c1, c2, 0.5), fp, ts)
        }
    }
}

fn ceiling_colour(room: &Room, rr: &RRoom, p: V3) -> Rgb {
    let dx = p.x - rr.light.x;
    let dy = p.y - rr.light.y;
    let r2 = dx * dx + dy * dy;
    if r2 < 0.18 * 0.18 {
        return [1.0, 0.97, 0.86];
    }
    if r2 < 0.21 * 0.21 {
        return [0.75, 0.72, 0.65];
    }
    let c = room.ceiling.rgb();
    let k = 0.7 + 0.22 / (1.0 + 0.4 * r2);
    mul(c, k * corner_ao_floor(rr, p).sqrt())
}

/// How a decal point is drawn.
enum DecalPaint {
    /// Lit paint (pictures, frames, clock faces, whiteboards).
    Paint(Rgb),
    /// Self-lit (the outdoors through a window).
    Emit(Rgb),
    /// Mirror glass: bounce.
    Reflect,
    /// Not part of the decal after all (the corners around a round clock).
    Wall,
}

fn decal_colour(dc: &Decal, s: f32, z: f32, d: V3, wall: usize) -> DecalPaint {
    let w = dc.s1 - dc.s0;
    let h = dc.z1 - dc.z0;
    // Local coordinates in metres, u running left to right as seen from inside the room.
    let mut u = s - dc.s0;
    if wall == 0 || wall == 3 {
        u = w - u;
    }
    let v = z - dc.z0;
    let edge = u.min(w - u).min(v).min(h - v);
    match dc.look {
        DecalLook::Mirror { frame } => {
            if edge < 0.045 {
                DecalPaint::Paint(frame.rgb())
            } else {
                DecalPaint::Reflect
            }
        }
        DecalLook::Window => {
            let mid_u = (u - w / 2.0).abs();
            let mid_v = (v - h * 0.55).abs();
            if edge < 0.06 || mid_u < 0.025 || mid_v < 0.02 {
                DecalPaint::Paint([0.95, 0.95, 0.94])
            } else {
                DecalPaint::Emit(outdoors(d))
            }
        }
        DecalLook::Picture {
            frame,
            style,
            colours,
        } => {
            if edge < 0.04 {
                return DecalPaint::Paint(frame.rgb());
            }
            if edge < 0.07 {
                return DecalPaint::Paint([0.95, 0.94, 0.9]);
            }
            let (x, y) = ((u - 0.07) / (w - 0.14), (v - 0.07) / (h - 0.14));
            DecalPaint::Paint(picture(style, &colours.map(|c| c.rgb()), x, y))
        }
        DecalLook::Clock => {
            let (cx, cy) = (u - w / 2.0, v - h / 2.0);
            let r = (cx * cx + cy * cy).sqrt();
            let rad = w / 2.0;
            if r > rad {
                return DecalPaint::Wall;
            }
            if r > rad - 0.025 {
                return DecalPaint::Paint([0.08, 0.08, 0.08]);
            }
            // Hands at ten past ten, tick marks every hour.
            let ang = cx.atan2(cy);
            let on_hand = |a: f32, len: f32, width: f32| {
                let (sa, ca) = a.sin_cos();
                let along = cx * sa + cy * ca;
                let across = (cx * ca - cy * sa).abs();
                along > -0.01 && along < len && across < width
            };
            if on_hand(-1.05, rad * 0.55, 0.008) || on_hand(0.35, rad * 0.8, 0.005) {
                return DecalPaint::Paint([0.05, 0.05, 0.05]);
            }
            let tick = frac(ang / (2.0 * PI) * 12.0 + 0.5);
            if r > rad * 0.78 && (tick - 0.5).abs() < 0.05 {
                return DecalPaint::Paint([0.15, 0.15, 0.15]);
            }
            DecalPaint::Paint([0.97, 0.97, 0.95])
        }
        DecalLook::Whiteboard => {
            if edge < 0.03 {
                return DecalPaint::Paint([0.7, 0.72, 0.75]);
            }
            // A few marker lines.
            for (k, c) in [
                (0, [0.1, 0.2, 0.8]),
                (1, [0.8, 0.1, 0.1]),
                (2, [0.1, 0.5, 0.15]),
            ] {
                let base = h * (0.72 - 0.2 * k as f32);
                let y = base + 0.04 * (u * (7.0 + 3.0 * k as f32)).sin();
                if (v - y).abs() < 0.008 && u > 0.15 && u < w * (0.75 - 0.1 * k as f32) {
                    return DecalPaint::Paint(c);
                }
            }
            DecalPaint::Paint([0.98, 0.98, 0.98])
        }
    }
}

/// Picture motifs in [0,1]² (y up).
fn picture(style: u8, c: &[Rgb; 3], x: f32, y: f32) -> Rgb {
    match style {
        0 => {
            // Landscape: sky, sun, hills, water.
            let hill = 0.38 + 0.1 * (x * 6.0 + 1.0).sin();
            let (sx, sy) = (x - 0.75, y - 0.76);
            if sx * sx + sy * sy < 0.012 {
                [0.98, 0.85, 0.2]
            } else if y > hill {
                mix(
                    [0.55, 0.75, 0.95],
                    [0.85, 0.9, 0.98],
                    (y - hill) / (1.0 - hill + 1e-3),
                )
            } else if y > 0.18 {
                mul(c[0], 0.7)
            } else {
                mix(c[1], [0.2, 0.4, 0.8], 0.5)
            }
        }
        1 => {
            // Abstract blocks with black lines.
            let lines = (x - 0.35).abs() < 0.015
                || (y - 0.6).abs() < 0.015
                || ((x - 0.7).abs() < 0.015 && y < 0.6);
            if lines {
                [0.05, 0.05, 0.05]
            } else if x < 0.35 && y > 0.6 {
                c[0]
            } else if x > 0.7 && y < 0.6 {
                c[1]
            } else if x < 0.35 {
                c[2]
            } else {
                [0.95, 0.95, 0.92]
            }
        }
        _ => {
            // Portrait: dark background, a face and shoulders.
            let (fx, fy) = ((x - 0.5) / 0.16, (y - 0.6) / 0.21);
            if fx * fx + fy * fy < 1.0 {
                [0.9, 0.74, 0.6]
            } else if y < 0.35 && (x - 0.5).abs() < 0.12 + 0.3 * (0.35 - y) {
                c[1]
            } else {
                mul(c[0], 0.45)
            }
        }
    }
}

/// The view out of a window: sky, a tree line, lawn.
fn outdoors(d: V3) -> Rgb {
    let e = d.z;
    let az = d.x.atan2(d.y);
    let trees = 0.07 + 0.05 * (0.5 + 0.5 * (az * 7.0 + 1.3).sin()) + 0.025 * (az * 23.0).sin();
    if e > trees {
        let t = ((e - trees) * 2.5).min(1.0);
        mix([0.78, 0.88, 0.98], [0.38, 0.6, 0.93], t)
    } else if e > 0.0 {
        let k = 0.8 + 0.3 * hash01((az * 60.0) as i32, (e * 60.0) as i32, 9);
        mul([0.13, 0.33, 0.14], k)
    } else {
        mul([0.33, 0.58, 0.22], 0.85 + 0.3 * (-e).min(0.5))
    }
}

/// Local face coordinates on a box: (u along the face's horizontal, v up, width, height).
fn face_uv(face: u8, p: V3, lo: V3, hi: V3) -> (f32, f32, f32, f32) {
    match face {
        0 | 1 => (p.y - lo.y, p.z - lo.z, hi.y - lo.y, hi.z - lo.z),
        2 | 3 => (p.x - lo.x, p.z - lo.z, hi.x - lo.x, hi.z - lo.z),
        _ => (p.x - lo.x, p.y - lo.y, hi.x - lo.x, hi.y - lo.y),
    }
}

const BOOK_COLOURS: [Rgb; 8] = [
    [0.7, 0.12, 0.1],
    [0.12, 0.25, 0.6],
    [0.15, 0.45, 0.2],
    [0.85, 0.7, 0.2],
    [0.5, 0.2, 0.5],
    [0.9, 0.88, 0.8],
    [0.2, 0.2, 0.22],
    [0.8, 0.4, 0.15],
];

/// Colour of a primitive at a hit point; `true` when it glows (no lighting).
fn prim_colour(prim: &Prim, p: V3, n: V3, face: u8) -> (Rgb, bool) {
    let (mat, lo, hi) = match *prim {
        Prim::Box { lo, hi, mat } => (mat, lo, hi),
        Prim::Cyl { mat, .. } | Prim::Sphere { mat, .. } => (mat, p, p),
    };
    let (u, v, w, h) = face_uv(face, p, lo, hi);
    let shade = |c: Rgb| (c, false);
    match mat {
        Mat::Solid(c) => shade(c),
        Mat::Glow(c) => (mul(c, if n.z.abs() > 0.5 { 0.9 } else { 1.05 }), true),
        Mat::Wood(c) => {
            let g = 0.94 + 0.06 * ((p.x + p.y) * 31.0 + (p.z * 3.0).sin() * 2.0).sin();
            shade(mul(c, g))
        }
        Mat::Fabric(c) => shade(mul(
            c,
            0.95 + 0.07
                * hash01(
                    (p.x * 60.0) as i32,
                    (p.y * 60.0) as i32,
                    (p.z * 60.0) as i32,
                ),
        )),
        Mat::Leaf(c) => shade(mul(
            c,
            0.7 + 0.55
                * hash01(
                    (p.x * 18.0) as i32,
                    (p.y * 18.0) as i32,
                    (p.z * 18.0) as i32,
                ),
        )),
        Mat::Water => shade(mix(
            [0.55, 0.75, 0.9],
            [0.8, 0.9, 0.97],
            0.5 + 0.5 * ((p.x + p.y) * 25.0).sin(),
        )),
        Mat::Books { front } => {
            let frame = [0.42, 0.27, 0.14];
            if face != front {
                return shade(frame);
            }
            let sh = 0.37;
            let shelf = (v / sh).floor();
            let in_shelf = v - shelf * sh;
            if u < 0.03 || u > w - 0.03 || in_shelf < 0.03 || v > h - 0.04 {
                return shade(frame);
            }
            let book = (u / 0.045).floor() as i32;
            let bh = 0.2 + 0.12 * hash01(book, shelf as i32, 1);
            if in_shelf - 0.03 > bh || hash01(book, shelf as i32, 3) < 0.08 {
                shade([0.12, 0.09, 0.07])
            } else {
                let k = (hash01(book, shelf as i32, 2) * 8.0) as usize % 8;
                shade(BOOK_COLOURS[k])
            }
        }
        Mat::Screen { front } => {
            if face != front {
                return shade([0.06, 0.06, 0.07]);
            }
            let edge = u.min(w - u).min(v).min(h - v);
            if edge < 0.025 {
                shade([0.03, 0.03, 0.03])
            } else {
                let band = (u / w - v / h * 0.6 - 0.2).abs() < 0.08;
                (
                    if band {
                        [0.22, 0.26, 0.32]
                    } else {
                        [0.08, 0.1, 0.14]
                    },
                    true,
                )
            }
        }
        Mat::Drawers { c, front } => {
            if face != front {
                return shade(c);
            }
            let rows = (h / 0.24).round().max(1.0);
            let rh = h / rows;
            let in_row = v - (v / rh).floor() * rh;
            let split = w > 0.75;
            if in_row < 0.012 || (split && (u - w / 2.0).abs() < 0.006) {
                return shade(mul(c, 0.45));
            }
            let centre_u = if split {
                if u < w / 2.0 { w / 4.0 } else { 3.0 * w / 4.0 }
            } else {
                w / 2.0
            };
            if (u - centre_u).abs() < 0.05 && (in_row - rh * 0.72).abs() < 0.012 {
                return shade([0.75, 0.7, 0.55]);
            }
            shade(c)
        }
        Mat::Stove { c, front } => {
            if face == 5 {
                // Black hob with four burner rings.
                for (bu, bv) in [(0.25, 0.3), (0.75, 0.3), (0.25, 0.72), (0.75, 0.72)] {
                    let du = u - w * bu;
                    let dv = v - h * bv;
                    let r = (du * du + dv * dv).sqrt();
                    if r < 0.09 {
                        return shade(if !(0.02..=0.06).contains(&r) {
                            [0.45, 0.1, 0.05]
                        } else {
                            [0.18, 0.18, 0.18]
                        });
                    }
                }
                return shade([0.05, 0.05, 0.05]);
            }
            if face != front {
                return shade(c);
            }
            if v > h - 0.12 {
                let k = ((u / w) * 5.0).fract();
                return shade(
                    if (k - 0.5).abs() < 0.12 && (v - (h - 0.06)).abs() < 0.025 {
                        [0.1, 0.1, 0.1]
                    } else {
                        mul(c, 0.85)
                    },
                );
            }
            if (v - (h - 0.2)).abs() < 0.015 && u > 0.08 && u < w - 0.08 {
                return shade([0.2, 0.2, 0.2]);
            }
            if v > 0.15 && v < h - 0.27 && u > 0.07 && u < w - 0.07 {
                return shade([0.1, 0.1, 0.12]);
            }
            shade(c)
        }
        Mat::Fridge { c, front } => {
            if face != front {
                return shade(c);
            }
            let seam = h * 0.64;
            if (v - seam).abs() < 0.008 {
                return shade(mul(c, 0.4));
            }
            if u > w - 0.1
                && u < w - 0.07
                && ((v > seam - 0.7 && v < seam - 0.1) || (v > seam + 0.1 && v < seam + 0.45))
            {
                return shade([0.3, 0.3, 0.32]);
            }
            shade(c)
        }
        Mat::Washer { c, front } => {
            if face != front {
                return shade(c);
            }
            if v > h - 0.13 {
                let k = ((u / w) * 4.0).fract();
                return shade(if (k - 0.5).abs() < 0.1 && (v - (h - 0.065)).abs() < 0.02 {
                    [0.15, 0.15, 0.15]
                } else {
                    [0.82, 0.82, 0.84]
                });
            }
            let (du, dv) = (u - w / 2.0, v - h * 0.42);
            let r = (du * du + dv * dv).sqrt();
            if r < 0.17 {
                return shade([0.25, 0.32, 0.4]);
            }
            if r < 0.21 {
                return shade([0.55, 0.56, 0.58]);
            }
            shade(c)
        }
        Mat::Fire { c, front } => {
            let brick = |u: f32, v: f32| {
                let row = (v / 0.075).floor();
                let off = if (row as i32).rem_euclid(2) == 0 {
                    0.0
                } else {
                    0.5
                };
                let mu = frac(u / 0.22 + off);
                let mv = frac(v / 0.075);
                if mu < 0.05 || mv < 0.15 {
                    [0.8, 0.78, 0.74]
                } else {
                    mul(
                        c,
                        0.85 + 0.2 * hash01((u / 0.22 + off) as i32, row as i32, 8),
                    )
                }
            };
            if face != front {
                return shade(brick(u, v));
            }
            let ow = w * 0.55;
            let oh = h * 0.58;
            if (u - w / 2.0).abs() < ow / 2.0 && v < oh {
                let fu = (u - w / 2.0) / (ow / 2.0);
                let flame = 0.12 + 0.22 * (1.0 - fu.abs()) * (0.6 + 0.4 * (fu * 9.0).sin().abs());
                if v < flame {
                    return (mix([1.0, 0.85, 0.3], [0.95, 0.35, 0.05], v / flame), true);
                }
                return shade([0.06, 0.05, 0.05]);
            }
            shade(brick(u, v))
        }
        Mat::Rug { c1, c2 } => {
            if face != 5 {
                return shade(c1);
            }
            let edge = u.min(w - u).min(v).min(h - v);
            if edge < 0.12 {
                return shade(c2);
            }
            if edge < 0.16 {
                return shade(c1);
            }
            if edge < 0.19 {
                return shade(c2);
            }
            let (du, dv) = (
                (u - w / 2.0).abs() / (w / 2.0),
                (v - h / 2.0).abs() / (h / 2.0),
            );
            if du + dv < 0.4 { shade(c2) } else { shade(c1) }
        }
        Mat::Keys => {
            if face != 5 {
                return shade([0.9, 0.9, 0.88]);
            }
            let (along, across, depth) = if w > h { (u, v, h) } else { (v, u, w) };
            let key = (along / 0.023).floor() as i32;
            let in_key = frac(along / 0.023);
            if across > depth * 0.45 {
                let k = key.rem_euclid(7);
                if matches!(k, 0 | 1 | 3 | 4 | 5) && in_key > 0.65 {
                    return shade([0.05, 0.05, 0.05]);
                }
            }
            if in_key < 0.06 {
                return shade([0.5, 0.5, 0.5]);
            }
            shade([0.95, 0.95, 0.92])
        }
        Mat::Clothes { front } => {
            if face != front && face != 4 {
                return shade([0.3, 0.3, 0.35]);
            }
            let g = (u / 0.07).floor() as i32;
            let hem = 0.05 + 0.35 * hash01(g, 0, 11);
            if v < hem * h {
                return shade([0.2, 0.2, 0.22]);
            }
            let k = (hash01(g, 1, 12) * 8.0) as usize % 8;
            shade(mul(
                BOOK_COLOURS[k],
                if frac(u / 0.07) < 0.08 { 0.6 } else { 1.0 },
            ))
        }
        Mat::Shelves { front } => {
            let metal = [0.6, 0.62, 0.65];
            if face != front {
                return shade(metal);
            }
            let sh = 0.45;
            let in_shelf = v - (v / sh).floor() * sh;
            if u < 0.03 || u > w - 0.03 || in_shelf < 0.03 {
                return shade(metal);
            }
            let slot = (u / 0.3).floor() as i32;
            let row = (v / sh).floor() as i32;
            let r = hash01(slot, row, 13);
            if r < 0.25 || in_shelf > 0.03 + 0.3 * (0.6 + 0.4 * r) {
                shade([0.18, 0.18, 0.2])
            } else if r < 0.7 {
                shade([0.66, 0.5, 0.32])
            } else {
                shade(BOOK_COLOURS[(r * 80.0) as usize % 8])
            }
        }
    }
}

/// Convert to 8-bit sRGB-ish bytes.
fn to_bytes(c: Rgb) -> [u8; 3] {
    c.map(|v| (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8)
}

/// Direction of equirect pixel centre (u, v) in a w×h image.
pub fn equirect_dir(u: usize, v: usize, w: usize, h: usize) -> V3 {
    let heading = ((u as f32 + 0.5) / w as f32 - 0.5) * 2.0 * PI;
    let elev = (0.5 - (v as f32 + 0.5) / h as f32) * PI;
    let (sh, ch) = heading.sin_cos();
    let (se, ce) = elev.sin_cos();
    v3(sh * ce, ch * ce, se)
}

/// Render an equirectangular panorama (RGB bytes, row-major, top row = up).
pub fn render_equirect(tr: &Tracer, cam: V3, room: usize, w: usize, h: usize) -> Vec<u8> {
    let mut buf = vec![0u8; w * h * 3];
    let pix = 2.0 * PI / w as f32;
    let cols: Vec<(f32, f32)> = (0..w)
        .map(|u| (((u as f32 + 0.5) / w as f32 - 0.5) * 2.0 * PI).sin_cos())
        .collect();
    buf.par_chunks_mut(w * 3).enumerate().for_each(|(v, row)| {
        let elev = (0.5 - (v as f32 + 0.5) / h as f32) * PI;
        let (se, ce) = elev.sin_cos();
        for (u, px) in row.chunks_exact_mut(3).enumerate() {
            let (sh, ch) = cols[u];
            let d = v3(sh * ce, ch * ce, se);
            px.copy_from_slice(&to_bytes(tr.trace(cam, d, room, pix).rgb));
        }
    });
    buf
}

/// Direction through pixel (i, j) of skybox face `face` (size `n`).
pub fn skybox_dir(face: usize, i: usize, j: usize, n: usize) -> V3 {
    let a = 2.0 * (i as f32 + 0.5) / n as f32 - 1.0;
    let b = 2.0 * (j as f32 + 0.5) / n as f32 - 1.0;
    let (look, right, down) = skybox_axes(face);
    (look + right * a + down * b).norm()
}

/// (look, image-right, image-down) of a skybox face, in world coordinates.
pub fn skybox_axes(face: usize) -> (V3, V3, V3) {
    match face {
        0 => (v3(0.0, 0.0, 1.0), v3(1.0, 0.0, 0.0), v3(0.0, 1.0, 0.0)),
        5 => (v3(0.0, 0.0, -1.0), v3(1.0, 0.0, 0.0), v3(0.0, -1.0, 0.0)),
        k => {
            let hd = (k as f32 - 3.0) * 0.5 * PI;
            let (s, c) = hd.sin_cos();
            (v3(s, c, 0.0), v3(c, -s, 0.0), v3(0.0, 0.0, -1.0))
        }
    }
}

/// Render one skybox face (RGB bytes, n×n).
pub fn render_face(tr: &Tracer, cam: V3, room: usize, face: usize, n: usize) -> Vec<u8> {
    let mut buf = vec![0u8; n * n * 3];
    let pix = 1.7 / n as f32;
    buf.par_chunks_mut(n * 3).enumerate().for_each(|(j, row)| {
        for (i, px) in row.chunks_exact_mut(3).enumerate() {
            px.copy_from_slice(&to_bytes(
                tr.trace(cam, skybox_dir(face, i, j, n), room, pix).rgb,
            ));
        }
    });
    buf
}

/// What a view sees, as fractions of the full sphere.
#[derive(Clone, Debug, Default)]
pub struct Visibility {
    /// Per object id.
    pub objects: Vec<f32>,
    /// Per room id: surfaces of that room (walls, floor, ceiling, its objects) seen directly
    /// or through doorways.
    pub rooms: Vec<f32>,
}

/// Sample the sphere around a camera on a fixed grid (independent of output resolution) and
/// add up solid angles per object and per room.
pub fn visibility(tr: &Tracer, cam: V3, room: usize) -> Visibility {
    const W: usize = 192;
    const H: usize = 96;
    let mut vis = Visibility {
        objects: vec![0.0; tr.world.objects.len()],
        rooms: vec![0.0; tr.world.rooms.len()],
    };
    let mut total = 0.0f32;
    for v in 0..H {
        let elev = (0.5 - (v as f32 + 0.5) / H as f32) * PI;
        let wgt = elev.cos();
        for u in 0..W {
            let s = tr.trace(cam, equirect_dir(u, v, W, H), room, 0.0);
            total += wgt;
            if let Some(o) = s.object {
                vis.objects[o as usize] += wgt;
            }
            if let Some(r) = s.room {
                vis.rooms[r as usize] += wgt;
            }
        }
    }
    for x in vis.objects.iter_mut().chain(vis.rooms.iter_mut()) {
        *x /= total;
    }
    vis
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn equirect_centre_is_heading_zero_and_right_is_east() {
        let d = equirect_dir(128, 64, 256, 128);
        assert!(d.y > 0.99 && d.x.abs() < 0.02, "{d:?}");
        let d = equirect_dir(192, 64, 256, 128);
        assert!(d.x > 0.99, "{d:?}");
        let d = equirect_dir(10, 0, 256, 128);
        assert!(d.z > 0.99);
    }

    #[test]
    fn skybox_faces_turn_right_and_meet_face_three() {
        let centre = |f| skybox_dir(f, 50, 50, 101);
        assert!(centre(3).y > 0.99);
        assert!(centre(4).x > 0.99, "face 4 looks at heading +90 (east)");
        assert!(centre(2).x < -0.99);
        assert!(centre(1).y < -0.99);
        assert!(centre(0).z > 0.99 && centre(5).z < -0.99);
        // Bottom row of face 0 continues the top row of face 3; top row of face 5 its bottom.
        let a = skybox_dir(0, 30, 100, 101);
        let b = skybox_dir(3, 30, 0, 101);
        assert!((a - b).len() < 0.03, "{a:?} {b:?}");
        let a = skybox_dir(5, 30, 0, 101);
        let b = skybox_dir(3, 30, 100, 101);
        assert!((a - b).len() < 0.03, "{a:?} {b:?}");
    }
}
