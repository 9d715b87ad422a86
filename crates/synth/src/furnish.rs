//! Styles and furniture: turns a bare [`Layout`](super::plan::Layout) into a furnished
//! building. Each room gets a wall colour and pattern, a floor, and the objects its type
//! calls for (a bathroom a toilet, a sink with a mirror above it, maybe a bathtub; a bedroom
//! a bed with nightstands; a kitchen a counter, stove and fridge; ...), placed against walls
//! or in the middle of the room without blocking doorways or (for `--graph-from`) the fixed
//! camera positions. Objects are built by [`shapes`](super::shapes) from boxes, cylinders and
//! spheres in a local frame (a = along the wall, b = out from it, z = up); here a [`Frame`]
//! turns them into world primitives where they fit. Flat things (pictures, mirrors,
//! windows, clocks, whiteboards) become wall decals.

use rand::Rng;
use rand::seq::IndexedRandom;
use rand_chacha::ChaCha8Rng;

use super::catalog::{
    Colour, FABRIC_COLOURS, FloorKind, ObjectKind, PATTERN_COLOURS, RoomType, WALL_COLOURS,
    WALL_PATTERNS, WallPattern,
};
use super::geom::{Rect, V3, v3};
use super::scene::{Decal, DecalLook, Door, FloorStyle, Mat, Object, Prim, Room, Wall, WallStyle};
use super::shapes::{FRONT, Part, Shape, counter_shape, r32, rgb, shape};

/// How close furniture may come to a fixed (real) camera position, in plan (m). Tripods
/// stand close to things in small rooms; less than this and the camera would be inside.
const FIXED_VIEW_CLEARANCE: f64 = 0.35;

/// A placement frame: local (a, b) maps to world (o + a*along + b*out); z is added to `z0`.
#[derive(Clone, Copy, Debug)]
struct Frame {
    ox: f32,
    oy: f32,
    along: (f32, f32),
    out: (f32, f32),
    z0: f32,
}

impl Frame {
    /// Frame on wall `w` of `room`, at position `s` along it (world coordinate).
    fn on_wall(room: &Room, w: Wall, s: f64) -> Frame {
        let r = room.rect;
        let (ox, oy, out) = match w {
            0 => (r.x0, s, (1.0, 0.0)),
            1 => (r.x1, s, (-1.0, 0.0)),
            2 => (s, r.y0, (0.0, 1.0)),
            _ => (s, r.y1, (0.0, -1.0)),
        };
        Frame::centred(ox, oy, out, room.z0)
    }
    /// Frame at a point, facing `out` (a unit axis vector).
    fn centred(x: f64, y: f64, out: (f32, f32), z0: f64) -> Frame {
        Frame {
            ox: x as f32,
            oy: y as f32,
            along: (-out.1, out.0),
            out,
            z0: z0 as f32,
        }
    }
    fn world(&self, a: f32, b: f32) -> (f32, f32) {
        (
            self.ox + a * self.along.0 + b * self.out.0,
            self.oy + a * self.along.1 + b * self.out.1,
        )
    }
    /// World face index whose outward normal is the local +b direction.
    fn front_face(&self) -> u8 {
        match self.out {
            (x, _) if x > 0.5 => 1,
            (x, _) if x < -0.5 => 0,
            (_, y) if y > 0.5 => 3,
            _ => 2,
        }
    }
    fn mat(&self, m: Mat) -> Mat {
        let f = self.front_face();
        let fix = |front: u8| if front == FRONT { f } else { front };
        match m {
            Mat::Books { front } => Mat::Books { front: fix(front) },
            Mat::Screen { front } => Mat::Screen { front: fix(front) },
            Mat::Drawers { c, front } => Mat::Drawers {
                c,
                front: fix(front),
            },
            Mat::Stove { c, front } => Mat::Stove {
                c,
                front: fix(front),
            },
            Mat::Fridge { c, front } => Mat::Fridge {
                c,
                front: fix(front),
            },
            Mat::Washer { c, front } => Mat::Washer {
                c,
                front: fix(front),
            },
            Mat::Fire { c, front } => Mat::Fire {
                c,
                front: fix(front),
            },
            Mat::Clothes { front } => Mat::Clothes { front: fix(front) },
            Mat::Shelves { front } => Mat::Shelves { front: fix(front) },
            other => other,
        }
    }
    fn prim(&self, p: &Part) -> Prim {
        match *p {
            Part::Box {
                a0,
                a1,
                b0,
                b1,
                z0,
                z1,
                mat,
            } => {
                let (xa, ya) = self.world(a0, b0);
                let (xb, yb) = self.world(a1, b1);
                Prim::Box {
                    lo: v3(xa.min(xb), ya.min(yb), self.z0 + z0),
                    hi: v3(xa.max(xb), ya.max(yb), self.z0 + z1),
                    mat: self.mat(mat),
                }
            }
            Part::Cyl {
                a,
                b,
                r,
                z0,
                z1,
                mat,
            } => {
                let (cx, cy) = self.world(a, b);
                Prim::Cyl {
                    cx,
                    cy,
                    r,
                    z0: self.z0 + z0,
                    z1: self.z0 + z1,
                    mat: self.mat(mat),
                }
            }
            Part::Sph { a, b, z, r, mat } => {
                let (cx, cy) = self.world(a, b);
                Prim::Sphere {
                    c: v3(cx, cy, self.z0 + z),
                    r,
                    mat: self.mat(mat),
                }
            }
        }
    }
}

/// Uniform in `lo..hi`, or the midpoint when rounding made the interval empty.
fn span(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    if hi > lo {
        rng.random_range(lo..hi)
    } else {
        0.5 * (lo + hi)
    }
}

/// Pick the room's wall, floor, ceiling and trim styles.
pub fn style_room(
    rng: &mut ChaCha8Rng,
    room: &mut Room,
    used: &mut Vec<(Colour, WallPattern, Colour)>,
) {
    use RoomType::*;
    let wet = matches!(room.kind, Bathroom | Toilet | Laundry);
    for attempt in 0..12 {
        let colour = *WALL_COLOURS.choose(rng).unwrap_or(&Colour::White);
        let mut pattern = *WALL_PATTERNS.choose(rng).unwrap_or(&WallPattern::Plain);
        if pattern == WallPattern::Brick && wet {
            pattern = WallPattern::Checks;
        }
        let c2s: Vec<Colour> = PATTERN_COLOURS
            .iter()
            .copied()
            .filter(|c| c.distance(colour) > 0.35)
            .collect();
        let colour2 = if pattern == WallPattern::Plain {
            colour
        } else {
            *c2s.choose(rng).unwrap_or(&Colour::White)
        };
        let key = (colour, pattern, colour2);
        if !used.contains(&key) || attempt == 11 {
            used.push(key);
            let scale = match pattern {
                WallPattern::Checks if wet => r32(rng, 0.14, 0.22),
                WallPattern::Checks => r32(rng, 0.25, 0.45),
                WallPattern::Stripes => r32(rng, 0.22, 0.45),
                WallPattern::Dots => r32(rng, 0.2, 0.32),
                WallPattern::Diamonds => r32(rng, 0.3, 0.5),
                WallPattern::Wainscot => r32(rng, 0.9, 1.2),
                _ => 0.3,
            };
            room.wall = WallStyle {
                colour,
                pattern,
                colour2,
                scale,
            };
            break;
        }
    }
    let kinds: &[FloorKind] = match room.kind {
        Bathroom | Toilet | Laundry => &[FloorKind::Tiles, FloorKind::Tiles, FloorKind::Checker],
        Kitchen => &[FloorKind::Tiles, FloorKind::Checker, FloorKind::Wood],
        Bedroom | Closet | Tv | Library | Lounge => {
            &[FloorKind::Carpet, FloorKind::Wood, FloorKind::Carpet]
        }
        Gym | Rec => &[FloorKind::Carpet, FloorKind::Wood, FloorKind::Tiles],
        Hallway | Entryway | Stairs => &[
            FloorKind::Wood,
            FloorKind::Tiles,
            FloorKind::Checker,
            FloorKind::Carpet,
        ],
        _ => &[
            FloorKind::Wood,
            FloorKind::Carpet,
            FloorKind::Wood,
            FloorKind::Tiles,
        ],
    };
    let kind = *kinds.choose(rng).unwrap_or(&FloorKind::Wood);
    let colours: &[Colour] = match kind {
        FloorKind::Wood => &[Colour::Tan, Colour::Brown, Colour::DarkBrown],
        FloorKind::Tiles => &[
            Colour::White,
            Colour::LightGrey,
            Colour::Grey,
            Colour::Beige,
            Colour::LightBlue,
            Colour::Terracotta,
            Colour::Black,
        ],
        FloorKind::Carpet => &[
            Colour::Grey,
            Colour::Beige,
            Colour::Blue,
            Colour::Red,
            Colour::Green,
            Colour::Brown,
            Colour::Navy,
            Colour::Cream,
        ],
        FloorKind::Checker => &[Colour::Black, Colour::Red, Colour::Navy],
    };
    let colour = *colours.choose(rng).unwrap_or(&Colour::Brown);
    room.floor = FloorStyle {
        kind,
        colour,
        colour2: if kind == FloorKind::Checker {
            Colour::White
        } else {
            colour
        },
    };
    room.ceiling = if rng.random_bool(0.8) {
        Colour::White
    } else {
        Colour::Cream
    };
    room.trim = *[
        Colour::White,
        Colour::White,
        Colour::Brown,
        Colour::DarkBrown,
    ]
    .choose(rng)
    .unwrap_or(&Colour::White);
}

/// What a room of this type gets, in placement order: (kind, probability).
fn wishlist(kind: RoomType, area: f64) -> Vec<(ObjectKind, f64)> {
    use ObjectKind::*;
    use RoomType as R;
    let mut w: Vec<(ObjectKind, f64)> = match kind {
        R::Bathroom => vec![
            (Toilet, 1.0),
            (Sink, 1.0),
            (Bathtub, if area > 4.5 { 0.85 } else { 0.0 }),
            (Window, 0.6),
            (Plant, 0.3),
            (Picture, 0.35),
        ],
        R::Toilet => vec![
            (Toilet, 1.0),
            (Sink, 0.75),
            (Picture, 0.5),
            (Window, 0.4),
            (Plant, 0.2),
        ],
        R::Bedroom => vec![
            (Bed, 1.0),
            (Wardrobe, 0.6),
            (Dresser, 0.5),
            (Window, 0.8),
            (Picture, 0.75),
            (Mirror, 0.3),
            (Rug, 0.4),
            (Plant, 0.3),
            (Armchair, 0.25),
            (Desk, 0.2),
            (Tv, 0.2),
            (FloorLamp, 0.2),
        ],
        R::Kitchen => vec![
            (Counter, 1.0),
            (Stove, 1.0),
            (Fridge, 1.0),
            (Table, if area > 11.0 { 0.6 } else { 0.0 }),
            (Window, 0.8),
            (Clock, 0.4),
            (Plant, 0.3),
            (Picture, 0.3),
        ],
        R::Living => vec![
            (Sofa, 1.0),
            (Tv, 0.8),
            (Fireplace, 0.35),
            (Armchair, 0.6),
            (Window, 0.9),
            (Picture, 0.8),
            (Picture, 0.4),
            (Rug, 0.6),
            (Plant, 0.6),
            (Bookshelf, 0.4),
            (FloorLamp, 0.4),
            (Piano, 0.15),
        ],
        R::Family => vec![
            (Sofa, 1.0),
            (Tv, 1.0),
            (Armchair, 0.5),
            (Window, 0.8),
            (Rug, 0.5),
            (Plant, 0.4),
            (Bookshelf, 0.3),
            (Picture, 0.6),
        ],
        R::Lounge => vec![
            (Sofa, 1.0),
            (Armchair, 0.9),
            (Armchair, 0.6),
            (Piano, 0.4),
            (Window, 0.8),
            (Plant, 0.6),
            (Picture, 0.7),
            (Rug, 0.4),
        ],
        R::Tv => vec![
            (Tv, 1.0),
            (Sofa, 1.0),
            (Armchair, 0.5),
            (Rug, 0.4),
            (Picture, 0.3),
            (Window, 0.5),
        ],
        R::Dining => vec![
            (Table, 1.0),
            (Dresser, 0.4),
            (Window, 0.8),
            (Picture, 0.8),
            (Plant, 0.4),
            (Clock, 0.3),
        ],
        R::Office => vec![
            (Desk, 1.0),
            (Bookshelf, 0.7),
            (Window, 0.8),
            (Plant, 0.4),
            (Armchair, 0.3),
            (Picture, 0.5),
            (Whiteboard, 0.3),
        ],
        R::Library => vec![
            (Bookshelf, 1.0),
            (Bookshelf, 1.0),
            (Bookshelf, 0.8),
            (Armchair, 1.0),
            (FloorLamp, 0.6),
            (Rug, 0.5),
            (Window, 0.6),
            (Desk, 0.3),
        ],
        R::Hallway => vec![
            (Picture, 0.6),
            (Picture, 0.3),
            (Plant, 0.3),
            (Bench, 0.2),
            (Mirror, 0.2),
            (Clock, 0.2),
            (Window, 0.3),
        ],
        R::Entryway => vec![
            (CoatRack, 0.7),
            (Bench, 0.6),
            (Mirror, 0.6),
            (Plant, 0.5),
            (Rug, 0.6),
            (Picture, 0.4),
            (Window, 0.4),
        ],
        R::Laundry => vec![
            (WashingMachine, 1.0),
            (WashingMachine, 0.5),
            (Sink, 0.5),
            (Shelves, 0.7),
            (Window, 0.5),
        ],
        R::Closet => vec![(ClothesRail, 1.0), (Shelves, 0.6), (Mirror, 0.5)],
        R::Gym => vec![
            (Treadmill, 1.0),
            (ExerciseBall, 0.8),
            (Mirror, 0.8),
            (Bench, 0.5),
            (Tv, 0.3),
            (Window, 0.6),
        ],
        R::Rec => vec![
            (PoolTable, 1.0),
            (Sofa, 0.5),
            (Tv, 0.4),
            (Picture, 0.6),
            (Window, 0.6),
            (Clock, 0.3),
        ],
        R::Stairs => vec![(Picture, 0.5)],
    };
    // Small rooms: no second helpings.
    if area < 6.0 {
        w.retain(|&(k, _)| {
            !matches!(k, Armchair | Rug | FloorLamp | Piano | Desk | Tv) || kind == R::Tv
        });
    }
    w
}

/// Keep-out areas of a room for furniture: doorway approaches, fixed cameras, a reserved
/// spot for a camera.
struct Keepout {
    rects: Vec<Rect>,
    points: Vec<(f64, f64)>,
}

/// Furnish every room. `fixed_views[r]` are plan positions of cameras already placed in
/// room `r` (graph-from); in native mode it is empty and a camera spot is kept free in small
/// rooms instead.
pub fn furnish(
    rng: &mut ChaCha8Rng,
    rooms: &mut [Room],
    doors: &[Door],
    objects: &mut Vec<Object>,
    prims: &mut Vec<Prim>,
    fixed_views: &[Vec<(f64, f64)>],
) {
    let mut used = Vec::new();
    for room in rooms.iter_mut() {
        style_room(rng, room, &mut used);
    }
    for r in 0..rooms.len() {
        let mut keep = Keepout {
            rects: Vec::new(),
            points: fixed_views.get(r).cloned().unwrap_or_default(),
        };
        for d in doors.iter().filter(|d| d.rooms.contains(&r)) {
            // 0.9 m in front of the opening and 0.15 m to each side stay free.
            let (s0, s1) = (d.s0 - 0.15, d.s1 + 0.15);
            keep.rects.push(if d.axis == 0 {
                Rect::new(d.coord - 0.9, s0, d.coord + 0.9, s1)
            } else {
                Rect::new(s0, d.coord - 0.9, s1, d.coord + 0.9)
            });
        }
        // The room's type, or a fallback whose defining object fits (a tiny "bedroom" with
        // cameras everywhere becomes a landing rather than a bedroom without a bed).
        let (first_obj, first_prim) = (objects.len(), prims.len());
        let original = rooms[r].kind;
        let mut placed = Vec::new();
        for kind in std::iter::once(original).chain(fallbacks(&rooms[r])) {
            objects.truncate(first_obj);
            prims.truncate(first_prim);
            if kind != rooms[r].kind {
                rooms[r].kind = kind;
                style_room(rng, &mut rooms[r], &mut used);
            }
            placed = furnish_room(rng, rooms, r, doors, &keep, objects, prims);
            let key = key_objects(kind);
            if key.is_empty() || placed.iter().any(|&o| key.contains(&objects[o].kind)) {
                break;
            }
        }
        rooms[r].objects = placed;
    }
}

/// Place the stairs (if any) and the wish list of room `r`; returns the object ids.
fn furnish_room(
    rng: &mut ChaCha8Rng,
    rooms: &[Room],
    r: usize,
    doors: &[Door],
    keep: &Keepout,
    objects: &mut Vec<Object>,
    prims: &mut Vec<Prim>,
) -> Vec<usize> {
    let mut placed = if rooms[r].stairs.is_some() {
        place_stairs(rooms, r, objects, prims)
    } else {
        Vec::new()
    };
    let area = rooms[r].rect.area();
    for (kind, p) in wishlist(rooms[r].kind, area) {
        if p < 1.0 && !rng.random_bool(p) {
            continue;
        }
        // Required things get a few tries; each try must leave a camera somewhere to stand.
        for _ in 0..if p >= 1.0 { 4 } else { 1 } {
            let (n_obj, n_prim) = (objects.len(), prims.len());
            let mut got = place_kind(rng, rooms, r, doors, kind, keep, objects, prims);
            if !got.is_empty()
                && keep.points.is_empty()
                && !has_standing_room(&rooms[r], r, objects)
            {
                objects.truncate(n_obj);
                prims.truncate(n_prim);
                continue;
            }
            placed.append(&mut got);
            break;
        }
    }
    placed
}

/// Objects that make a room what it is: one of them must be there.
fn key_objects(kind: RoomType) -> &'static [ObjectKind] {
    use ObjectKind as O;
    use RoomType::*;
    match kind {
        Bathroom | Toilet => &[O::Toilet],
        Bedroom => &[O::Bed],
        Kitchen => &[O::Stove, O::Counter],
        Living | Family | Lounge => &[O::Sofa],
        Tv => &[O::Tv],
        Dining => &[O::Table],
        Office => &[O::Desk],
        Library => &[O::Bookshelf],
        Laundry => &[O::WashingMachine],
        Closet => &[O::ClothesRail, O::Shelves],
        Gym => &[O::Treadmill, O::ExerciseBall],
        Rec => &[O::PoolTable],
        Hallway | Entryway | Stairs => &[],
    }
}

/// Types to try, in order, when a room's own type does not fit; the last always fits.
fn fallbacks(room: &Room) -> Vec<RoomType> {
    use RoomType::*;
    if room.stairs.is_some() {
        return Vec::new();
    }
    let narrow = room.rect.w().min(room.rect.d()) < 2.3;
    let mut v = if room.rect.area() >= 7.0 && !narrow {
        vec![Lounge, Office, Tv]
    } else {
        vec![Toilet, Closet, Laundry]
    };
    v.retain(|&k| k != room.kind);
    v.push(if room.level == 0 && !narrow {
        Entryway
    } else {
        Hallway
    });
    v
}

/// Is there a spot 0.45 m clear of walls and standing furniture in room `r`?
pub fn has_standing_room(room: &Room, r: usize, objects: &[Object]) -> bool {
    const CLEAR: f64 = 0.45;
    let rc = room.rect;
    let solid: Vec<Rect> = objects
        .iter()
        .filter(|o| o.room == r && o.decal.is_none() && o.kind != ObjectKind::Rug)
        .map(|o| Rect::new(o.lo.x as f64, o.lo.y as f64, o.hi.x as f64, o.hi.y as f64))
        .collect();
    let (nx, ny) = ((rc.w() / 0.1) as usize, (rc.d() / 0.1) as usize);
    (0..=ny).any(|j| {
        (0..=nx).any(|i| {
            let (x, y) = (rc.x0 + i as f64 * 0.1, rc.y0 + j as f64 * 0.1);
            rc.contains(x, y, CLEAR) && solid.iter().all(|s| s.dist(x, y) >= CLEAR)
        })
    })
}

/// Stairs: steps along the run and a top landing, as one object.
fn place_stairs(
    rooms: &[Room],
    r: usize,
    objects: &mut Vec<Object>,
    prims: &mut Vec<Prim>,
) -> Vec<usize> {
    let room = &rooms[r];
    let Some(s) = room.stairs else {
        return Vec::new();
    };
    let rc = room.rect;
    let tread = rgb(if room.floor.kind == FloorKind::Wood {
        room.floor.colour
    } else {
        Colour::Tan
    });
    let start = prims.len();
    let z0 = room.z0 as f32;
    let (lo, hi) = (s.run0.min(s.run1), s.run0.max(s.run1));
    let step = (hi - lo) / s.steps as f64;
    for i in 0..s.steps {
        let h = z0 + (s.rise * (i + 1) as f64 / s.steps as f64) as f32;
        let (c0, c1) = if s.dir > 0.0 {
            (lo + step * i as f64, lo + step * (i + 1) as f64)
        } else {
            (hi - step * (i + 1) as f64, hi - step * i as f64)
        };
        let (c0, c1) = if i + 1 == s.steps {
            if s.dir > 0.0 {
                (c0, rc.x1)
            } else {
                (rc.x0, c1)
            }
        } else {
            (c0, c1)
        };
        prims.push(Prim::Box {
            lo: v3(c0 as f32, rc.y0 as f32, z0),
            hi: v3(c1 as f32, rc.y1 as f32, h),
            mat: Mat::Wood(tread),
        });
    }
    let end = prims.len();
    let (lo3, hi3) = bounds(&prims[start..end]);
    objects.push(Object {
        kind: ObjectKind::Stairs,
        room: r,
        colour: None,
        lo: lo3,
        hi: hi3,
        prims: start..end,
        decal: None,
    });
    vec![objects.len() - 1]
}

fn bounds(ps: &[Prim]) -> (V3, V3) {
    let mut lo = v3(f32::INFINITY, f32::INFINITY, f32::INFINITY);
    let mut hi = v3(f32::NEG_INFINITY, f32::NEG_INFINITY, f32::NEG_INFINITY);
    for p in ps {
        let (a, b) = p.bounds();
        lo = v3(lo.x.min(a.x), lo.y.min(a.y), lo.z.min(a.z));
        hi = v3(hi.x.max(b.x), hi.y.max(b.y), hi.z.max(b.z));
    }
    (lo, hi)
}

/// Footprint of placed parts in plan coordinates.
fn footprint(frame: &Frame, parts: &[Part]) -> Rect {
    let prims: Vec<Prim> = parts.iter().map(|p| frame.prim(p)).collect();
    let (lo, hi) = bounds(&prims);
    Rect::new(lo.x as f64, lo.y as f64, hi.x as f64, hi.y as f64)
}

/// Whether a footprint fits in room `r`: inside the room, clear of other standing
/// furniture, doorway approaches and camera spots. Rugs only avoid doorways and other rugs.
fn fits(
    room: &Room,
    r: usize,
    objects: &[Object],
    fp: &Rect,
    keep: &Keepout,
    is_rug: bool,
) -> bool {
    // Flush against a wall is fine; through it is not.
    let inner = room.rect.grow(1e-4);
    if fp.x0 < inner.x0 || fp.y0 < inner.y0 || fp.x1 > inner.x1 || fp.y1 > inner.y1 {
        return false;
    }
    if keep.rects.iter().any(|k| k.overlaps(fp)) {
        return false;
    }
    let plan = |o: &Object| Rect::new(o.lo.x as f64, o.lo.y as f64, o.hi.x as f64, o.hi.y as f64);
    let mine = objects.iter().filter(|o| o.room == r && o.decal.is_none());
    if is_rug {
        return !mine
            .filter(|o| o.kind == ObjectKind::Rug)
            .any(|o| plan(o).overlaps(fp));
    }
    if keep
        .points
        .iter()
        .any(|&(x, y)| fp.dist(x, y) < FIXED_VIEW_CLEARANCE)
    {
        return false;
    }
    !mine
        .filter(|o| o.kind != ObjectKind::Rug)
        .any(|o| plan(o).grow(0.04).overlaps(fp))
}

/// Push a placed shape as an object; returns its index.
fn commit(
    frame: &Frame,
    shape: &Shape,
    r: usize,
    objects: &mut Vec<Object>,
    prims: &mut Vec<Prim>,
) -> usize {
    let start = prims.len();
    prims.extend(shape.parts.iter().map(|p| frame.prim(p)));
    let end = prims.len();
    let (lo, hi) = bounds(&prims[start..end]);
    objects.push(Object {
        kind: shape.kind,
        room: r,
        colour: shape.colour,
        lo,
        hi,
        prims: start..end,
        decal: None,
    });
    objects.len() - 1
}

/// Walls of a room in random order, weighted towards long ones.
fn walls_by_length(rng: &mut ChaCha8Rng, room: &Room) -> Vec<Wall> {
    let mut ws: Vec<(f64, Wall)> = (0..4u8)
        .map(|w| {
            let (a, b) = room.wall_span(w);
            ((b - a) * rng.random_range(0.3..1.0), w)
        })
        .collect();
    ws.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    ws.into_iter().map(|w| w.1).collect()
}

/// Try to place one object of `kind` (plus its companions) in room `r`.
#[allow(clippy::too_many_arguments)]
fn place_kind(
    rng: &mut ChaCha8Rng,
    rooms: &[Room],
    r: usize,
    doors: &[Door],
    kind: ObjectKind,
    keep: &Keepout,
    objects: &mut Vec<Object>,
    prims: &mut Vec<Prim>,
) -> Vec<usize> {
    use ObjectKind::*;
    let room = &rooms[r];
    let room_h = (room.z1 - room.z0) as f32;
    if kind.on_wall() {
        return place_decal(rng, room, r, doors, kind, objects)
            .into_iter()
            .collect();
    }
    match kind {
        Table | Rug | PoolTable => {
            // Free-standing, roughly central.
            let shape = shape(rng, kind, room_h);
            let rc = room.rect;
            for _ in 0..40 {
                let long_x = rc.w() >= rc.d();
                let out = if long_x { (0.0, 1.0) } else { (1.0, 0.0) };
                let x = rc.cx() + rng.random_range(-0.3..0.3) * rc.w();
                let y = rc.cy() + rng.random_range(-0.3..0.3) * rc.d();
                let frame = Frame::centred(x, y, out, room.z0);
                let fp = footprint(&frame, &shape.parts);
                if !fits(room, r, objects, &fp, keep, kind == Rug) {
                    continue;
                }
                let mut out_ids = vec![commit(&frame, &shape, r, objects, prims)];
                if kind == Table {
                    out_ids.extend(place_chairs(rng, room, r, &fp, keep, objects, prims));
                }
                return out_ids;
            }
            Vec::new()
        }
        Counter => {
            // Along the longest free stretch of a wall.
            for w in walls_by_length(rng, room) {
                let (a, b) = room.wall_span(w);
                let len = ((b - a) - 0.2).min(3.6);
                if len < 1.2 {
                    continue;
                }
                for frac in [1.0, 0.75, 0.55] {
                    let cw = (len * frac) as f32;
                    let shape = counter_shape(rng, cw, room_h);
                    for _ in 0..6 {
                        let s = span(rng, a + 0.1 + cw as f64 / 2.0, b - 0.1 - cw as f64 / 2.0);
                        let frame = Frame::on_wall(room, w, s);
                        let fp = footprint(&frame, &shape.parts);
                        if fits(room, r, objects, &fp, keep, false) {
                            return vec![commit(&frame, &shape, r, objects, prims)];
                        }
                    }
                }
            }
            Vec::new()
        }
        _ => {
            let shape = shape(rng, kind, room_h);
            let walls = walls_by_length(rng, room);
            // Beds and sofas face into the room from a wall; TVs prefer the wall facing a sofa.
            let preferred = if kind == Tv {
                facing_wall(room, r, objects, Sofa)
            } else {
                None
            };
            for attempt in 0..40 {
                let w = match preferred {
                    Some(w) if attempt < 10 => w,
                    _ => walls[attempt % walls.len()],
                };
                let (a, b) = room.wall_span(w);
                let fp0 = footprint(&Frame::on_wall(room, w, 0.5 * (a + b)), &shape.parts);
                let half = 0.5 * if w < 2 { fp0.d() } else { fp0.w() };
                if b - a < 2.0 * half + 0.04 {
                    continue;
                }
                let s = span(rng, a + half + 0.02, b - half - 0.02);
                let frame = Frame::on_wall(room, w, s);
                let fp = footprint(&frame, &shape.parts);
                if !fits(room, r, objects, &fp, keep, false) {
                    continue;
                }
                let id = commit(&frame, &shape, r, objects, prims);
                let mut ids = vec![id];
                match kind {
                    Bed => ids.extend(place_beside(
                        rng, room, r, &frame, &fp, Nightstand, keep, objects, prims,
                    )),
                    Sofa => ids.extend(place_in_front(
                        rng,
                        room,
                        r,
                        &frame,
                        CoffeeTable,
                        1.4,
                        keep,
                        objects,
                        prims,
                    )),
                    Desk => {
                        let comp = self::shape(rng, Computer, room_h);
                        ids.push(commit(&frame, &comp, r, objects, prims));
                        ids.extend(place_in_front(
                            rng, room, r, &frame, Chair, 0.55, keep, objects, prims,
                        ));
                    }
                    Sink if room.kind != RoomType::Laundry && rng.random_bool(0.9) => {
                        ids.extend(mirror_above(rng, room, r, w, s, doors, objects));
                    }
                    _ => {}
                }
                return ids;
            }
            Vec::new()
        }
    }
}

/// The wall opposite the first object of `kind` already in the room.
fn facing_wall(room: &Room, r: usize, objects: &[Object], kind: ObjectKind) -> Option<Wall> {
    let o = objects.iter().find(|o| o.room == r && o.kind == kind)?;
    let (cx, cy) = (
        0.5 * (o.lo.x + o.hi.x) as f64,
        0.5 * (o.lo.y + o.hi.y) as f64,
    );
    let r = room.rect;
    let d = [cx - r.x0, r.x1 - cx, cy - r.y0, r.y1 - cy];
    let nearest = (0..4).min_by(|&a, &b| d[a].total_cmp(&d[b]))?;
    Some([1, 0, 3, 2][nearest])
}

/// Nightstands on both sides of a bed (each where it fits).
#[allow(clippy::too_many_arguments)]
fn place_beside(
    rng: &mut ChaCha8Rng,
    room: &Room,
    r: usize,
    bed: &Frame,
    bed_fp: &Rect,
    kind: ObjectKind,
    keep: &Keepout,
    objects: &mut Vec<Object>,
    prims: &mut Vec<Prim>,
) -> Vec<usize> {
    let half_bed = if bed.along.0.abs() > 0.5 {
        bed_fp.w()
    } else {
        bed_fp.d()
    } as f32
        / 2.0;
    let mut ids = Vec::new();
    for side in [-1.0f32, 1.0] {
        if !rng.random_bool(0.8) {
            continue;
        }
        let shape = shape(rng, kind, (room.z1 - room.z0) as f32);
        let a = side * (half_bed + 0.3);
        let (x, y) = bed.world(a, 0.0);
        let frame = Frame {
            ox: x,
            oy: y,
            ..*bed
        };
        let fp = footprint(&frame, &shape.parts);
        if fits(room, r, objects, &fp, keep, false) {
            ids.push(commit(&frame, &shape, r, objects, prims));
        }
    }
    ids
}

/// An object standing `dist` metres out from another's wall, facing it (coffee table before
/// a sofa, chair before a desk).
#[allow(clippy::too_many_arguments)]
fn place_in_front(
    rng: &mut ChaCha8Rng,
    room: &Room,
    r: usize,
    base: &Frame,
    kind: ObjectKind,
    dist: f32,
    keep: &Keepout,
    objects: &mut Vec<Object>,
    prims: &mut Vec<Prim>,
) -> Vec<usize> {
    let shape = shape(rng, kind, (room.z1 - room.z0) as f32);
    let (x, y) = base.world(
        0.0,
        dist + if kind == ObjectKind::Chair { 0.5 } else { 0.0 },
    );
    // Chairs face back toward the desk; tables are symmetric.
    let out = if kind == ObjectKind::Chair {
        (-base.out.0, -base.out.1)
    } else {
        base.out
    };
    let frame = Frame::centred(x as f64, y as f64, out, base.z0 as f64);
    let fp = footprint(&frame, &shape.parts);
    if fits(room, r, objects, &fp, keep, false) {
        vec![commit(&frame, &shape, r, objects, prims)]
    } else {
        Vec::new()
    }
}

/// Chairs around a table footprint: two per long side, one per end when there is room.
#[allow(clippy::too_many_arguments)]
fn place_chairs(
    rng: &mut ChaCha8Rng,
    room: &Room,
    r: usize,
    t: &Rect,
    keep: &Keepout,
    objects: &mut Vec<Object>,
    prims: &mut Vec<Prim>,
) -> Vec<usize> {
    let mut ids = Vec::new();
    let (cx, cy) = (t.cx(), t.cy());
    let mut seats: Vec<(f64, f64, (f32, f32))> = Vec::new();
    let long_x = t.w() >= t.d();
    if long_x {
        for f in [-0.25, 0.25] {
            seats.push((cx + f * t.w(), t.y0 - 0.55, (0.0, 1.0)));
            seats.push((cx + f * t.w(), t.y1 + 0.55, (0.0, -1.0)));
        }
        seats.push((t.x0 - 0.55, cy, (1.0, 0.0)));
        seats.push((t.x1 + 0.55, cy, (-1.0, 0.0)));
    } else {
        for f in [-0.25, 0.25] {
            seats.push((t.x0 - 0.55, cy + f * t.d(), (1.0, 0.0)));
            seats.push((t.x1 + 0.55, cy + f * t.d(), (-1.0, 0.0)));
        }
        seats.push((cx, t.y0 - 0.55, (0.0, 1.0)));
        seats.push((cx, t.y1 + 0.55, (0.0, -1.0)));
    }
    let shape = shape(rng, ObjectKind::Chair, (room.z1 - room.z0) as f32);
    for (x, y, toward) in seats {
        // Chair back away from the table: local +b points to the table.
        let (bx0, by0) = (x - toward.0 as f64 * 0.22, y - toward.1 as f64 * 0.22);
        let frame = Frame::centred(bx0, by0, toward, room.z0);
        let fp = footprint(&frame, &shape.parts);
        if fits(room, r, objects, &fp, keep, false) {
            ids.push(commit(&frame, &shape, r, objects, prims));
        }
    }
    ids
}

/// A mirror centred above a sink at `s` on wall `w`.
fn mirror_above(
    rng: &mut ChaCha8Rng,
    room: &Room,
    r: usize,
    w: Wall,
    s: f64,
    doors: &[Door],
    objects: &mut Vec<Object>,
) -> Option<usize> {
    let width = rng.random_range(0.5..0.75);
    let decal = Decal {
        wall: w,
        s0: (s - width / 2.0) as f32,
        s1: (s + width / 2.0) as f32,
        z0: (room.z0 + 1.15) as f32,
        z1: (room.z0 + rng.random_range(1.8..1.95)) as f32,
        look: DecalLook::Mirror {
            frame: *[Colour::Silver, Colour::Black, Colour::Gold, Colour::White]
                .choose(rng)
                .unwrap_or(&Colour::Silver),
        },
    };
    decal_fits(room, r, doors, objects, &decal, true)
        .then(|| commit_decal(room, r, ObjectKind::Mirror, decal, objects))
}

fn commit_decal(
    room: &Room,
    r: usize,
    kind: ObjectKind,
    d: Decal,
    objects: &mut Vec<Object>,
) -> usize {
    let rc = room.rect;
    let (lo, hi) = match d.wall {
        0 => (
            v3(rc.x0 as f32, d.s0, d.z0),
            v3(rc.x0 as f32 + 0.01, d.s1, d.z1),
        ),
        1 => (
            v3(rc.x1 as f32 - 0.01, d.s0, d.z0),
            v3(rc.x1 as f32, d.s1, d.z1),
        ),
        2 => (
            v3(d.s0, rc.y0 as f32, d.z0),
            v3(d.s1, rc.y0 as f32 + 0.01, d.z1),
        ),
        _ => (
            v3(d.s0, rc.y1 as f32 - 0.01, d.z0),
            v3(d.s1, rc.y1 as f32, d.z1),
        ),
    };
    objects.push(Object {
        kind,
        room: r,
        colour: None,
        lo,
        hi,
        prims: 0..0,
        decal: Some(d),
    });
    objects.len() - 1
}

/// A decal fits when it is on the wall, clear of openings and other decals, and not hidden
/// behind tall furniture (`over_furniture` allows the sink a mirror above it).
fn decal_fits(
    room: &Room,
    r: usize,
    doors: &[Door],
    objects: &[Object],
    d: &Decal,
    over_furniture: bool,
) -> bool {
    let (a, b) = room.wall_span(d.wall);
    if (d.s0 as f64) < a + 0.1 || (d.s1 as f64) > b - 0.1 || (d.z1 as f64) > room.z1 - 0.1 {
        return false;
    }
    let (axis, coord) = match d.wall {
        0 => (0, room.rect.x0),
        1 => (0, room.rect.x1),
        2 => (1, room.rect.y0),
        _ => (1, room.rect.y1),
    };
    for door in doors {
        if door.axis == axis
            && (door.coord - coord).abs() < 1e-6
            && (d.s0 as f64) < door.s1 + 0.2
            && door.s0 - 0.2 < d.s1 as f64
            && (d.z0 as f64) < door.z1 + 0.1
            && door.z0 < d.z1 as f64
        {
            return false;
        }
    }
    for o in objects.iter().filter(|o| o.room == r) {
        let (os0, os1, dist) = match d.wall {
            0 => (o.lo.y, o.hi.y, o.lo.x - room.rect.x0 as f32),
            1 => (o.lo.y, o.hi.y, room.rect.x1 as f32 - o.hi.x),
            2 => (o.lo.x, o.hi.x, o.lo.y - room.rect.y0 as f32),
            _ => (o.lo.x, o.hi.x, room.rect.y1 as f32 - o.hi.y),
        };
        if dist > 0.8 || os1 < d.s0 - 0.08 || os0 > d.s1 + 0.08 {
            continue;
        }
        if let Some(od) = o.decal {
            if od.wall == d.wall && d.z0 < od.z1 + 0.1 && od.z0 < d.z1 + 0.1 {
                return false;
            }
        } else if o.hi.z > d.z0 - 0.05 && !(over_furniture && o.kind == ObjectKind::Sink) {
            return false;
        }
    }
    true
}

/// Pictures, mirrors, windows, clocks and whiteboards on a free stretch of wall.
fn place_decal(
    rng: &mut ChaCha8Rng,
    room: &Room,
    r: usize,
    doors: &[Door],
    kind: ObjectKind,
    objects: &mut Vec<Object>,
) -> Option<usize> {
    let z0 = room.z0;
    for _ in 0..30 {
        let w: Wall = rng.random_range(0..4);
        if kind == ObjectKind::Window && !room.exterior[w as usize] {
            continue;
        }
        let (width, zlo, zhi, look) = match kind {
            ObjectKind::Picture => {
                let width = rng.random_range(0.5..1.2);
                let h = rng.random_range(0.4..0.9f64).min(width * 1.3);
                let c = rng.random_range(1.45..1.7);
                let pick =
                    |rng: &mut ChaCha8Rng| *FABRIC_COLOURS.choose(rng).unwrap_or(&Colour::Blue);
                let colours = [pick(rng), pick(rng), pick(rng)];
                let frame = *[
                    Colour::Black,
                    Colour::Gold,
                    Colour::Brown,
                    Colour::White,
                    Colour::Silver,
                ]
                .choose(rng)
                .unwrap_or(&Colour::Black);
                (
                    width,
                    c - h / 2.0,
                    c + h / 2.0,
                    DecalLook::Picture {
                        frame,
                        style: rng.random_range(0..3),
                        colours,
                    },
                )
            }
            ObjectKind::Mirror => {
                let width = rng.random_range(0.5..0.9);
                let frame = *[Colour::Silver, Colour::Gold, Colour::Black, Colour::White]
                    .choose(rng)
                    .unwrap_or(&Colour::Silver);
                if room.kind == RoomType::Gym {
                    (
                        rng.random_range(1.4..2.2),
                        0.3,
                        2.0,
                        DecalLook::Mirror { frame },
                    )
                } else {
                    (
                        width,
                        rng.random_range(0.9..1.2),
                        rng.random_range(1.8..1.95),
                        DecalLook::Mirror { frame },
                    )
                }
            }
            ObjectKind::Window => {
                let width = rng.random_range(0.9..1.6);
                let sill = rng.random_range(0.85..1.0);
                (
                    width,
                    sill,
                    sill + rng.random_range(1.0..1.25),
                    DecalLook::Window,
                )
            }
            ObjectKind::Clock => (0.34, 1.75, 2.09, DecalLook::Clock),
            _ => (1.4, 0.95, 1.85, DecalLook::Whiteboard),
        };
        let (a, b) = room.wall_span(w);
        if b - a < width + 0.3 {
            continue;
        }
        let s = span(rng, a + 0.15 + width / 2.0, b - 0.15 - width / 2.0);
        let decal = Decal {
            wall: w,
            s0: (s - width / 2.0) as f32,
            s1: (s + width / 2.0) as f32,
            z0: (z0 + zlo) as f32,
            z1: (z0 + zhi) as f32,
            look,
        };
        if decal_fits(room, r, doors, objects, &decal, false) {
            return Some(commit_decal(room, r, kind, decal, objects));
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::native_layout;
    use rand::SeedableRng;

    #[test]
    fn rooms_get_their_key_objects_inside_them() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut layout = native_layout(&mut rng, 12, 1, 2.6);
        let mut objects = Vec::new();
        let mut prims = Vec::new();
        furnish(
            &mut rng,
            &mut layout.rooms,
            &layout.doors,
            &mut objects,
            &mut prims,
            &[],
        );
        for room in &layout.rooms {
            for &o in &room.objects {
                let ob = &objects[o];
                assert!(
                    room.rect
                        .grow(0.02)
                        .contains(ob.lo.x as f64, ob.lo.y as f64, 0.0),
                    "{:?} outside {:?}",
                    ob.kind,
                    room.kind
                );
                assert!(
                    room.rect
                        .grow(0.02)
                        .contains(ob.hi.x as f64, ob.hi.y as f64, 0.0)
                );
            }
            let kinds: Vec<ObjectKind> = room.objects.iter().map(|&o| objects[o].kind).collect();
            match room.kind {
                RoomType::Bedroom => assert!(
                    kinds.contains(&ObjectKind::Bed),
                    "bedroom without bed: {:?}",
                    room.rect
                ),
                RoomType::Bathroom | RoomType::Toilet => {
                    assert!(kinds.contains(&ObjectKind::Toilet))
                }
                RoomType::Kitchen => assert!(
                    kinds.contains(&ObjectKind::Stove) || kinds.contains(&ObjectKind::Fridge)
                ),
                _ => {}
            }
        }
    }
}
