//! Small geometry kit for the synthetic world: a 3-vector, floor-plan rectangles and the
//! ray/primitive intersections the renderer needs (axis-aligned boxes, vertical cylinders,
//! spheres). `f32` throughout: rendering speed matters, centimetre precision is plenty.

use std::ops::{Add, Mul, Neg, Sub};

/// A 3-vector in world coordinates (metres, z up), or a direction.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct V3 {
    pub x: f32,
    pub y: f32,
    pub z: f32,
}

/// Shorthand constructor.
pub const fn v3(x: f32, y: f32, z: f32) -> V3 {
    V3 { x, y, z }
}

impl V3 {
    pub fn dot(self, o: V3) -> f32 {
        self.x * o.x + self.y * o.y + self.z * o.z
    }
    pub fn len(self) -> f32 {
        self.dot(self).sqrt()
    }
    pub fn norm(self) -> V3 {
        let l = self.len();
        if l > 0.0 { self * (1.0 / l) } else { self }
    }
    /// Component by axis index (0 = x, 1 = y, 2 = z).
    pub fn get(self, axis: usize) -> f32 {
        match axis {
            0 => self.x,
            1 => self.y,
            _ => self.z,
        }
    }
}

impl Add for V3 {
    type Output = V3;
    fn add(self, o: V3) -> V3 {
        v3(self.x + o.x, self.y + o.y, self.z + o.z)
    }
}
impl Sub for V3 {
    type Output = V3;
    fn sub(self, o: V3) -> V3 {
        v3(self.x - o.x, self.y - o.y, self.z - o.z)
    }
}
impl Mul<f32> for V3 {
    type Output = V3;
    fn mul(self, s: f32) -> V3 {
        v3(self.x * s, self.y * s, self.z * s)
    }
}
impl Neg for V3 {
    type Output = V3;
    fn neg(self) -> V3 {
        v3(-self.x, -self.y, -self.z)
    }
}

/// An axis-aligned rectangle of the floor plan (metres).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rect {
    pub x0: f64,
    pub y0: f64,
    pub x1: f64,
    pub y1: f64,
}

impl Rect {
    pub fn new(x0: f64, y0: f64, x1: f64, y1: f64) -> Rect {
        Rect {
            x0: x0.min(x1),
            y0: y0.min(y1),
            x1: x0.max(x1),
            y1: y0.max(y1),
        }
    }
    pub fn w(&self) -> f64 {
        self.x1 - self.x0
    }
    pub fn d(&self) -> f64 {
        self.y1 - self.y0
    }
    pub fn area(&self) -> f64 {
        self.w() * self.d()
    }
    pub fn cx(&self) -> f64 {
        0.5 * (self.x0 + self.x1)
    }
    pub fn cy(&self) -> f64 {
        0.5 * (self.y0 + self.y1)
    }
    pub fn contains(&self, x: f64, y: f64, margin: f64) -> bool {
        x >= self.x0 + margin
            && x <= self.x1 - margin
            && y >= self.y0 + margin
            && y <= self.y1 - margin
    }
    /// Open-interior overlap test (touching edges do not overlap).
    pub fn overlaps(&self, o: &Rect) -> bool {
        self.x0 < o.x1 && o.x0 < self.x1 && self.y0 < o.y1 && o.y0 < self.y1
    }
    pub fn grow(&self, m: f64) -> Rect {
        Rect::new(self.x0 - m, self.y0 - m, self.x1 + m, self.y1 + m)
    }
    /// Distance from a point to the rectangle (0 inside).
    pub fn dist(&self, x: f64, y: f64) -> f64 {
        let dx = (self.x0 - x).max(0.0).max(x - self.x1);
        let dy = (self.y0 - y).max(0.0).max(y - self.y1);
        (dx * dx + dy * dy).sqrt()
    }
}

/// The shared wall segment of two touching rectangles, if they share one of positive length:
/// `(axis, coord, lo, hi)` where the wall is the line `axis-coordinate == coord` (axis 0: a
/// wall of constant x) spanning `lo..hi` along the other axis.
pub fn shared_wall(a: &Rect, b: &Rect) -> Option<(usize, f64, f64, f64)> {
    const EPS: f64 = 1e-6;
    let ylo = a.y0.max(b.y0);
    let yhi = a.y1.min(b.y1);
    if yhi - ylo > EPS {
        if (a.x1 - b.x0).abs() < EPS {
            return Some((0, a.x1, ylo, yhi));
        }
        if (b.x1 - a.x0).abs() < EPS {
            return Some((0, a.x0, ylo, yhi));
        }
    }
    let xlo = a.x0.max(b.x0);
    let xhi = a.x1.min(b.x1);
    if xhi - xlo > EPS {
        if (a.y1 - b.y0).abs() < EPS {
            return Some((1, a.y1, xlo, xhi));
        }
        if (b.y1 - a.y0).abs() < EPS {
            return Some((1, a.y0, xlo, xhi));
        }
    }
    None
}

/// A ray with its precomputed reciprocal direction (for slab tests).
#[derive(Clone, Copy, Debug)]
pub struct Ray {
    pub o: V3,
    pub d: V3,
    pub inv: V3,
}

impl Ray {
    pub fn new(o: V3, d: V3) -> Ray {
        let inv = |c: f32| if c == 0.0 { f32::INFINITY } else { 1.0 / c };
        Ray {
            o,
            d,
            inv: v3(inv(d.x), inv(d.y), inv(d.z)),
        }
    }
    pub fn at(&self, t: f32) -> V3 {
        self.o + self.d * t
    }
}

/// Entry distance of a ray into an axis-aligned box, if it enters within `(tmin, tmax)`,
/// with the entry face: 0/1 = -x/+x, 2/3 = -y/+y, 4/5 = -z/+z. A ray starting inside the box
/// reports no hit (objects are never entered from inside).
pub fn ray_box(r: &Ray, lo: V3, hi: V3, tmin: f32, tmax: f32) -> Option<(f32, u8)> {
    let mut t0 = tmin;
    let mut t1 = tmax;
    let mut face = 255u8;
    for axis in 0..3 {
        let inv = r.inv.get(axis);
        let o = r.o.get(axis);
        let (mut a, mut b) = ((lo.get(axis) - o) * inv, (hi.get(axis) - o) * inv);
        // Entering through the low face when moving +, the high face when moving -.
        let mut f = (axis * 2) as u8;
        if a > b {
            std::mem::swap(&mut a, &mut b);
            f += 1;
        }
        if a.is_nan() || b.is_nan() {
            // Ray parallel to the slab and on its boundary plane: treat as outside.
            return None;
        }
        if a > t0 {
            t0 = a;
            face = f;
        }
        if b < t1 {
            t1 = b;
        }
        if t0 > t1 {
            return None;
        }
    }
    if face == 255 { None } else { Some((t0, face)) }
}

/// Outward unit normal of a box face index (see [`ray_box`]).
pub fn face_normal(face: u8) -> V3 {
    match face {
        0 => v3(-1.0, 0.0, 0.0),
        1 => v3(1.0, 0.0, 0.0),
        2 => v3(0.0, -1.0, 0.0),
        3 => v3(0.0, 1.0, 0.0),
        4 => v3(0.0, 0.0, -1.0),
        _ => v3(0.0, 0.0, 1.0),
    }
}

/// First hit of a ray on a vertical (z-axis) cylinder with caps, within `(tmin, tmax)`:
/// distance and outward normal.
#[allow(clippy::too_many_arguments)]
pub fn ray_cylinder(
    r: &Ray,
    cx: f32,
    cy: f32,
    rad: f32,
    z0: f32,
    z1: f32,
    tmin: f32,
    tmax: f32,
) -> Option<(f32, V3)> {
    let mut best: Option<(f32, V3)> = None;
    let ox = r.o.x - cx;
    let oy = r.o.y - cy;
    let a = r.d.x * r.d.x + r.d.y * r.d.y;
    if a > 1e-12 {
        let b = ox * r.d.x + oy * r.d.y;
        let c = ox * ox + oy * oy - rad * rad;
        let disc = b * b - a * c;
        if disc >= 0.0 {
            let t = (-b - disc.sqrt()) / a;
            if t > tmin && t < tmax {
                let z = r.o.z + t * r.d.z;
                if z >= z0 && z <= z1 {
                    let n = v3(ox + t * r.d.x, oy + t * r.d.y, 0.0) * (1.0 / rad);
                    best = Some((t, n));
                }
            }
        }
    }
    // Caps: the top one seen from above, the bottom one from below.
    if r.d.z != 0.0 {
        for (zc, nz) in [(z1, 1.0f32), (z0, -1.0f32)] {
            if (r.o.z - zc) * nz <= 0.0 {
                continue;
            }
            let t = (zc - r.o.z) / r.d.z;
            let lim = best.map_or(tmax, |b| b.0);
            if t > tmin && t < lim {
                let px = ox + t * r.d.x;
                let py = oy + t * r.d.y;
                if px * px + py * py <= rad * rad {
                    best = Some((t, v3(0.0, 0.0, nz)));
                }
            }
        }
    }
    best
}

/// First hit of a ray on a sphere from outside, within `(tmin, tmax)`.
pub fn ray_sphere(r: &Ray, c: V3, rad: f32, tmin: f32, tmax: f32) -> Option<(f32, V3)> {
    let oc = r.o - c;
    let b = oc.dot(r.d);
    let cc = oc.dot(oc) - rad * rad;
    let disc = b * b - cc;
    if disc < 0.0 {
        return None;
    }
    let t = -b - disc.sqrt();
    if t > tmin && t < tmax {
        let n = (r.at(t) - c) * (1.0 / rad);
        Some((t, n))
    } else {
        None
    }
}

/// `x` limited to `lo..=hi`; the midpoint when the interval is empty (never panics, unlike
/// `f64::clamp`).
pub fn clampf(x: f64, lo: f64, hi: f64) -> f64 {
    if lo > hi {
        0.5 * (lo + hi)
    } else {
        x.max(lo).min(hi)
    }
}

/// Cheap deterministic integer hash to [0, 1), for procedural texture variation.
pub fn hash01(a: i32, b: i32, c: i32) -> f32 {
    let mut h = (a as u32).wrapping_mul(0x8da6_b343)
        ^ (b as u32).wrapping_mul(0xd816_3841)
        ^ (c as u32).wrapping_mul(0xcb1a_b31f);
    h ^= h >> 13;
    h = h.wrapping_mul(0x5bd1_e995);
    h ^= h >> 15;
    (h & 0x00ff_ffff) as f32 / 16_777_216.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_hit_from_outside() {
        let r = Ray::new(v3(0.0, -5.0, 0.5), v3(0.0, 1.0, 0.0));
        let (t, f) = ray_box(&r, v3(-1.0, -1.0, 0.0), v3(1.0, 1.0, 1.0), 0.0, 100.0).unwrap();
        assert!((t - 4.0).abs() < 1e-5);
        assert_eq!(f, 2);
        assert_eq!(face_normal(f), v3(0.0, -1.0, 0.0));
        // Starting inside: no hit.
        let r = Ray::new(v3(0.0, 0.0, 0.5), v3(0.0, 1.0, 0.0));
        assert!(ray_box(&r, v3(-1.0, -1.0, 0.0), v3(1.0, 1.0, 1.0), 0.0, 100.0).is_none());
    }

    #[test]
    fn cylinder_side_and_cap() {
        let r = Ray::new(v3(0.0, -3.0, 0.5), v3(0.0, 1.0, 0.0));
        let (t, n) = ray_cylinder(&r, 0.0, 0.0, 0.5, 0.0, 1.0, 0.0, 100.0).unwrap();
        assert!((t - 2.5).abs() < 1e-5);
        assert!((n.y + 1.0).abs() < 1e-5);
        let r = Ray::new(v3(0.1, 0.0, 3.0), v3(0.0, 0.0, -1.0));
        let (t, n) = ray_cylinder(&r, 0.0, 0.0, 0.5, 0.0, 1.0, 0.0, 100.0).unwrap();
        assert!((t - 2.0).abs() < 1e-5);
        assert_eq!(n, v3(0.0, 0.0, 1.0));
    }

    #[test]
    fn shared_walls() {
        let a = Rect::new(0.0, 0.0, 3.0, 4.0);
        let b = Rect::new(3.0, 1.0, 6.0, 6.0);
        assert_eq!(shared_wall(&a, &b), Some((0, 3.0, 1.0, 4.0)));
        let c = Rect::new(0.0, 4.0, 2.0, 5.0);
        assert_eq!(shared_wall(&a, &c), Some((1, 4.0, 0.0, 2.0)));
        assert_eq!(shared_wall(&b, &c), None);
    }
}
