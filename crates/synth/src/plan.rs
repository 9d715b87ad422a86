//! Native floor plans: where the rooms and doorways of a synthetic building are.
//!
//! A building with five or more rooms per level is laid out like a house: a hallway
//! (corridor) runs along the long axis, a band of rooms on each side of it, and one or two
//! big rooms at its ends (living room, kitchen). Every band room has a door to the hallway
//! (except an en-suite bathroom, reached through its bedroom), and neighbouring rooms that
//! belong together (kitchen and dining room, ...) get a door or a wide opening between them.
//! In bigger houses each end room is split in two: a main room on the hallway and a room
//! behind it (a dining room behind the living room, a laundry behind the kitchen).
//! A second level stacks on the same footprint and hallway, reached by a stairs room that
//! spans both levels. Smaller buildings are two-by-two subdivisions of a small flat.
//!
//! Output: a [`Layout`] (levels, bare rooms, doors) that `furnish.rs` styles and fills.

use rand::Rng;
use rand::seq::IndexedRandom;
use rand_chacha::ChaCha8Rng;

use super::catalog::{Colour, FloorKind, RoomType, WallPattern};
use super::geom::{Rect, shared_wall};
use super::scene::{Door, FloorStyle, Level, Room, StairSpec, WallStyle};

/// Floor-to-floor height of a level (m).
pub const LEVEL_HEIGHT: f64 = 2.9;
/// Standard door height (m).
pub const DOOR_HEIGHT: f64 = 2.1;

/// Rooms and doors of a building, before furnishing.
#[derive(Clone, Debug)]
pub struct Layout {
    pub levels: Vec<Level>,
    pub rooms: Vec<Room>,
    pub doors: Vec<Door>,
}

/// A room with neutral styles, to be styled by `furnish.rs`.
pub fn bare_room(rect: Rect, z0: f64, z1: f64, level: usize, kind: RoomType) -> Room {
    Room {
        rect,
        z0,
        z1,
        level,
        kind,
        wall: WallStyle {
            colour: Colour::White,
            pattern: WallPattern::Plain,
            colour2: Colour::White,
            scale: 0.3,
        },
        floor: FloorStyle {
            kind: FloorKind::Wood,
            colour: Colour::Brown,
            colour2: Colour::Brown,
        },
        ceiling: Colour::White,
        trim: Colour::White,
        exterior: [false; 4],
        stairs: None,
        objects: Vec::new(),
    }
}

/// Mark walls lying on the outline of `outline` as exterior.
pub fn mark_exterior(room: &mut Room, outline: &Rect) {
    const EPS: f64 = 1e-6;
    let r = room.rect;
    room.exterior = [
        (r.x0 - outline.x0).abs() < EPS,
        (r.x1 - outline.x1).abs() < EPS,
        (r.y0 - outline.y0).abs() < EPS,
        (r.y1 - outline.y1).abs() < EPS,
    ];
}

/// Add a door of width `width` on the wall shared by rooms `a` and `b`, if they share one
/// long enough; the position along the wall is random. `z0` is the sill height.
pub fn add_door(
    rng: &mut ChaCha8Rng,
    layout: &mut Layout,
    a: usize,
    b: usize,
    width: f64,
    z0: f64,
) -> bool {
    let Some((axis, coord, lo, hi)) = shared_wall(&layout.rooms[a].rect, &layout.rooms[b].rect)
    else {
        return false;
    };
    add_door_on(rng, layout, a, b, axis, coord, lo, hi, width, z0)
}

/// Add a door on a known wall segment `lo..hi` of line `axis == coord`.
#[allow(clippy::too_many_arguments)]
pub fn add_door_on(
    rng: &mut ChaCha8Rng,
    layout: &mut Layout,
    a: usize,
    b: usize,
    axis: usize,
    coord: f64,
    lo: f64,
    hi: f64,
    width: f64,
    z0: f64,
) -> bool {
    const MARGIN: f64 = 0.15;
    let room_len = hi - lo - 2.0 * MARGIN;
    if room_len < 0.75 {
        return false;
    }
    let w = width.min(room_len);
    let s0 = if room_len - w > 1e-9 {
        lo + MARGIN + rng.random_range(0.0..room_len - w)
    } else {
        lo + MARGIN
    };
    let height = if w > 1.4 {
        DOOR_HEIGHT + 0.2
    } else {
        DOOR_HEIGHT
    };
    layout.doors.push(Door {
        rooms: [a, b],
        axis,
        coord,
        s0,
        s1: s0 + w,
        z0,
        z1: z0 + height,
    });
    true
}

/// Types that look right with a wide opening between them rather than a door.
fn open_plan(a: RoomType, b: RoomType) -> bool {
    use RoomType::*;
    let pair = |x, y| (a == x && b == y) || (a == y && b == x);
    pair(Kitchen, Dining)
        || pair(Living, Dining)
        || pair(Living, Kitchen)
        || pair(Family, Kitchen)
        || pair(Living, Entryway)
        || pair(Family, Dining)
}

/// Types that plausibly have a door between them (besides the hallway).
fn connects(a: RoomType, b: RoomType) -> bool {
    use RoomType::*;
    let pair = |x, y| (a == x && b == y) || (a == y && b == x);
    open_plan(a, b)
        || pair(Kitchen, Laundry)
        || pair(Bedroom, Closet)
        || pair(Living, Library)
        || pair(Office, Library)
        || pair(Living, Tv)
}

/// Generate the layout of a building with about `rooms` rooms on `levels` levels.
pub fn native_layout(rng: &mut ChaCha8Rng, rooms: usize, levels: usize, ceiling: f64) -> Layout {
    let levels = levels.clamp(1, 2);
    if rooms < 5 {
        return small_layout(rng, rooms.max(1), ceiling);
    }
    house_layout(rng, rooms, levels, ceiling)
}

/// One band room before typing: x-extent, which band (false = south, true = north).
#[derive(Clone, Copy, Debug)]
struct Slot {
    x0: f64,
    x1: f64,
    north: bool,
    /// Wide enough to become a bedroom with an en-suite bathroom.
    suite: bool,
    stairs: bool,
}

/// Random widths filling exactly `total` metres, each roughly in `lo..hi`.
fn fill_widths(rng: &mut ChaCha8Rng, total: f64, lo: f64, hi: f64) -> Vec<f64> {
    if total < lo * 1.5 {
        return vec![total];
    }
    let mut ws = Vec::new();
    let mut left = total;
    while left > hi {
        let w = rng.random_range(lo..hi);
        if left - w < lo {
            break;
        }
        ws.push(w);
        left -= w;
    }
    ws.push(left);
    ws
}

fn house_layout(rng: &mut ChaCha8Rng, rooms: usize, levels: usize, ceiling: f64) -> Layout {
    let stairs = levels == 2;
    // Rooms on the ground floor: the rest go upstairs.
    let r0 = if stairs { rooms - rooms / 2 + 1 } else { rooms };
    let wc = rng.random_range(1.3..1.8);
    let ds = rng.random_range(2.9..4.4);
    let dn = rng.random_range(3.0..4.6);
    let right_end = r0 >= 9 || rng.random_bool(0.5);
    let ends = 1 + right_end as usize;
    // Bigger houses split each end room: a main room on the hallway and one behind it.
    let split0 = r0 >= 8;
    let k = r0.saturating_sub(1 + ends * (1 + split0 as usize)).max(2);
    let kn = k.div_ceil(2);
    let ks = k - kn;
    // Widths of band rooms; one of them is the stairs room, another may be a bedroom suite.
    let mut slots_n: Vec<(f64, bool, bool)> = (0..kn)
        .map(|_| (rng.random_range(2.5..4.6), false, false))
        .collect();
    let mut slots_s: Vec<(f64, bool, bool)> = (0..ks.max(1))
        .map(|_| (rng.random_range(2.4..4.4), false, false))
        .collect();
    if stairs {
        let band = if rng.random_bool(0.5) {
            &mut slots_n
        } else {
            &mut slots_s
        };
        let i = rng.random_range(0..band.len());
        band[i] = (rng.random_range(5.6..6.4), false, true);
    }
    if kn >= 2 && rng.random_bool(0.6) {
        let i = rng.random_range(0..slots_n.len());
        if !slots_n[i].2 {
            slots_n[i] = (rng.random_range(5.0..6.0), true, false);
        }
    }
    let sum = |v: &[(f64, bool, bool)]| v.iter().map(|s| s.0).sum::<f64>();
    let lc = sum(&slots_n).max(sum(&slots_s));
    let we0 = rng.random_range(3.8..5.6);
    let we1 = if right_end {
        rng.random_range(3.2..5.0)
    } else {
        0.0
    };
    let width = we0 + lc + we1;
    let depth = ds + wc + dn;
    let outline = Rect::new(0.0, 0.0, width, depth);
    let corridor = Rect::new(we0, ds, we0 + lc, ds + wc);

    // Lay out band slots left to right, stretching the shorter band to the corridor length.
    let place = |v: &[(f64, bool, bool)], north: bool| -> Vec<Slot> {
        let scale = lc / sum(v);
        let mut x = we0;
        let last = v.len().saturating_sub(1);
        v.iter()
            .enumerate()
            .map(|(k, &(w, suite, st))| {
                let w = w * scale;
                // The last slot ends exactly at the corridor's end (no rounding overlap).
                let s = Slot {
                    x0: x,
                    x1: if k == last { we0 + lc } else { x + w },
                    north,
                    suite,
                    stairs: st,
                };
                x += w;
                s
            })
            .collect()
    };
    let mut slots = place(&slots_s, false);
    slots.extend(place(&slots_n, true));

    let mut layout = Layout {
        levels: (0..levels)
            .map(|l| Level {
                z: l as f64 * LEVEL_HEIGHT,
                rect: outline,
            })
            .collect(),
        rooms: Vec::new(),
        doors: Vec::new(),
    };
    let band_rect = |s: &Slot| {
        if s.north {
            Rect::new(s.x0, ds + wc, s.x1, depth)
        } else {
            Rect::new(s.x0, 0.0, s.x1, ds)
        }
    };

    // ---- Level 0.
    let z1 = ceiling;
    let hall0 = push(
        &mut layout,
        bare_room(corridor, 0.0, z1, 0, RoomType::Hallway),
        &outline,
    );
    let ends_geom = EndGeom {
        ds,
        wc,
        depth,
        outline,
    };
    let (left0, left0_aux) = end_rooms(
        rng,
        &mut layout,
        &ends_geom,
        (0.0, we0),
        (0.0, z1, 0),
        RoomType::Living,
        split0,
    );
    let (right0, right0_aux) = match right_end {
        true => {
            let (m, a) = end_rooms(
                rng,
                &mut layout,
                &ends_geom,
                (we0 + lc, width),
                (0.0, z1, 0),
                RoomType::Kitchen,
                split0,
            );
            (Some(m), a)
        }
        false => (None, None),
    };
    let mut band0: Vec<usize> = Vec::new();
    let mut stairs_room = None;
    let mut suites: Vec<(usize, usize)> = Vec::new();
    for s in &slots {
        let r = band_rect(s);
        if s.stairs {
            let mut room = bare_room(r, 0.0, LEVEL_HEIGHT + ceiling, 0, RoomType::Stairs);
            let up = rng.random_bool(0.5);
            let (run0, run1) = if up {
                (r.x0 + 1.25, r.x1 - 1.3)
            } else {
                (r.x1 - 1.25, r.x0 + 1.3)
            };
            room.stairs = Some(StairSpec {
                axis: 0,
                dir: if up { 1.0 } else { -1.0 },
                run0,
                run1,
                rise: LEVEL_HEIGHT,
                steps: 16,
            });
            let i = push(&mut layout, room, &outline);
            stairs_room = Some(i);
        } else if s.suite {
            // Bedroom plus en-suite bathroom at one end of the slot.
            let wb = rng.random_range(1.9..2.4);
            let bath_left = rng.random_bool(0.5);
            let (bed_r, bath_r) = if bath_left {
                (
                    Rect::new(r.x0 + wb, r.y0, r.x1, r.y1),
                    Rect::new(r.x0, r.y0, r.x0 + wb, r.y1),
                )
            } else {
                (
                    Rect::new(r.x0, r.y0, r.x1 - wb, r.y1),
                    Rect::new(r.x1 - wb, r.y0, r.x1, r.y1),
                )
            };
            let bed = push(
                &mut layout,
                bare_room(bed_r, 0.0, z1, 0, RoomType::Bedroom),
                &outline,
            );
            let bath = push(
                &mut layout,
                bare_room(bath_r, 0.0, z1, 0, RoomType::Bathroom),
                &outline,
            );
            suites.push((bed, bath));
            band0.push(bed);
        } else {
            band0.push(push(
                &mut layout,
                bare_room(r, 0.0, z1, 0, RoomType::Bedroom),
                &outline,
            ));
        }
    }
    let have_kitchen = right0.is_some();
    assign_ground_types(rng, &mut layout, &band0, have_kitchen);
    let taken: Vec<RoomType> = band0.iter().map(|&b| layout.rooms[b].kind).collect();
    let pick_aux = |rng: &mut ChaCha8Rng, pool: &[RoomType]| {
        let free: Vec<RoomType> = pool
            .iter()
            .copied()
            .filter(|k| !taken.contains(k) || *k == RoomType::Bedroom)
            .collect();
        *free.choose(rng).unwrap_or(&RoomType::Bedroom)
    };
    use RoomType as T;
    let mut auxes = Vec::new();
    if let Some(a) = left0_aux {
        layout.rooms[a].kind = pick_aux(
            rng,
            &[T::Dining, T::Office, T::Library, T::Family, T::Bedroom],
        );
        auxes.push((a, left0));
    }
    if let (Some(a), Some(m)) = (right0_aux, right0) {
        layout.rooms[a].kind = pick_aux(rng, &[T::Laundry, T::Dining, T::Office, T::Bathroom]);
        auxes.push((a, m));
    }
    for &(a, m) in &auxes {
        let w = if open_plan(layout.rooms[a].kind, layout.rooms[m].kind) {
            rng.random_range(1.4..2.2)
        } else {
            rng.random_range(0.85..1.0)
        };
        add_door(rng, &mut layout, a, m, w, 0.0);
    }
    // Doors: band rooms to the hallway, ends to the hallway, then extra connections.
    for &b in &band0 {
        let wide = open_plan(layout.rooms[b].kind, RoomType::Living) && rng.random_bool(0.5);
        let w = if wide {
            rng.random_range(1.5..2.2)
        } else {
            rng.random_range(0.85..1.05)
        };
        add_door(rng, &mut layout, b, hall0, w, 0.0);
    }
    for end in std::iter::once(left0).chain(right0) {
        let w = if rng.random_bool(0.6) {
            wc - 0.3
        } else {
            rng.random_range(0.9..1.1)
        };
        add_door(rng, &mut layout, end, hall0, w, 0.0);
    }
    for &(bed, bath) in &suites {
        let w = rng.random_range(0.8..0.95);
        add_door(rng, &mut layout, bed, bath, w, 0.0);
    }
    extra_doors(
        rng,
        &mut layout,
        &band0
            .iter()
            .copied()
            .chain(std::iter::once(left0))
            .chain(right0)
            .chain(auxes.iter().map(|a| a.0))
            .collect::<Vec<_>>(),
    );
    if let Some(st) = stairs_room {
        stairs_doors(rng, &mut layout, st, hall0, 0.0);
    }

    // ---- Level 1: same footprint and hallway; the stairwell is kept free.
    if stairs {
        let z = LEVEL_HEIGHT;
        let hall1 = push(
            &mut layout,
            bare_room(corridor, z, z + ceiling, 1, RoomType::Hallway),
            &outline,
        );
        let mut band1 = Vec::new();
        let st_rect = stairs_room.map(|i| layout.rooms[i].rect);
        for north in [false, true] {
            let (y0, y1) = if north { (ds + wc, depth) } else { (0.0, ds) };
            // Free x-intervals of this band.
            let mut spans = vec![(we0, we0 + lc)];
            if let Some(sr) = st_rect
                && (sr.y0 - y0).abs() < 1e-9
            {
                spans = vec![(we0, sr.x0), (sr.x1, we0 + lc)];
            }
            for (a, b) in spans {
                if b - a < 1.5 {
                    continue;
                }
                let mut x = a;
                let widths = fill_widths(rng, b - a, 2.5, 4.6);
                for (k, &w) in widths.iter().enumerate() {
                    let x1 = if k + 1 == widths.len() { b } else { x + w };
                    band1.push(push(
                        &mut layout,
                        bare_room(
                            Rect::new(x, y0, x1, y1),
                            z,
                            z + ceiling,
                            1,
                            RoomType::Bedroom,
                        ),
                        &outline,
                    ));
                    x += w;
                }
            }
        }
        let split1 = rng.random_bool(0.7);
        let (left1, left1_aux) = end_rooms(
            rng,
            &mut layout,
            &ends_geom,
            (0.0, we0),
            (z, z + ceiling, 1),
            RoomType::Bedroom,
            split1,
        );
        let (right1, right1_aux) = match right_end {
            true => {
                let (m, a) = end_rooms(
                    rng,
                    &mut layout,
                    &ends_geom,
                    (we0 + lc, width),
                    (z, z + ceiling, 1),
                    RoomType::Family,
                    split1,
                );
                (Some(m), a)
            }
            false => (None, None),
        };
        assign_upper_types(rng, &mut layout, &band1, left1, right1);
        for (aux, main) in [(left1_aux, Some(left1)), (right1_aux, right1)] {
            if let (Some(a), Some(m)) = (aux, main) {
                layout.rooms[a].kind = *[
                    RoomType::Bathroom,
                    RoomType::Closet,
                    RoomType::Bedroom,
                    RoomType::Office,
                ]
                .choose(rng)
                .unwrap_or(&RoomType::Bedroom);
                let w = rng.random_range(0.85..1.0);
                add_door(rng, &mut layout, a, m, w, z);
            }
        }
        for &b in &band1 {
            let w = rng.random_range(0.85..1.0);
            add_door(rng, &mut layout, b, hall1, w, z);
        }
        for end in std::iter::once(left1).chain(right1) {
            let w = rng.random_range(0.9..1.1);
            add_door(rng, &mut layout, end, hall1, w, z);
        }
        let mut upper: Vec<usize> = band1.clone();
        upper.extend([left1_aux, right1_aux].into_iter().flatten());
        extra_doors(rng, &mut layout, &upper);
        if let Some(st) = stairs_room {
            stairs_doors(rng, &mut layout, st, hall1, z);
        }
    }
    layout
}

/// Cross-section of the house, for laying out end rooms.
struct EndGeom {
    ds: f64,
    wc: f64,
    depth: f64,
    outline: Rect,
}

/// The end room spanning `xs` (full depth), or, when `split`, a main room on the hallway
/// plus the rest of the depth beyond one band (north or south) as a room behind it.
/// `zs` = (floor, ceiling, level). Returns (main, behind).
fn end_rooms(
    rng: &mut ChaCha8Rng,
    layout: &mut Layout,
    g: &EndGeom,
    xs: (f64, f64),
    zs: (f64, f64, usize),
    kind: RoomType,
    split: bool,
) -> (usize, Option<usize>) {
    let (x0, x1) = xs;
    let (z0, z1, level) = zs;
    let room = |r: Rect, k| bare_room(r, z0, z1, level, k);
    if !split {
        return (
            push(
                layout,
                room(Rect::new(x0, 0.0, x1, g.depth), kind),
                &g.outline,
            ),
            None,
        );
    }
    let north = rng.random_bool(0.5);
    let (main, aux) = if north {
        (
            Rect::new(x0, 0.0, x1, g.ds + g.wc),
            Rect::new(x0, g.ds + g.wc, x1, g.depth),
        )
    } else {
        (
            Rect::new(x0, g.ds, x1, g.depth),
            Rect::new(x0, 0.0, x1, g.ds),
        )
    };
    let m = push(layout, room(main, kind), &g.outline);
    let a = push(layout, room(aux, RoomType::Bedroom), &g.outline);
    (m, Some(a))
}

fn push(layout: &mut Layout, mut room: Room, outline: &Rect) -> usize {
    mark_exterior(&mut room, outline);
    layout.rooms.push(room);
    layout.rooms.len() - 1
}

/// Door between the stairs room and the hallway at level height `z`: at the bottom landing
/// for the ground floor, at the top landing upstairs.
fn stairs_doors(rng: &mut ChaCha8Rng, layout: &mut Layout, st: usize, hall: usize, z: f64) {
    let Some(spec) = layout.rooms[st].stairs else {
        return;
    };
    let Some((axis, coord, lo, hi)) = shared_wall(&layout.rooms[st].rect, &layout.rooms[hall].rect)
    else {
        return;
    };
    let r = layout.rooms[st].rect;
    // Landing interval along x.
    let (a, b) = if z == 0.0 {
        if spec.dir > 0.0 {
            (r.x0, spec.run0)
        } else {
            (spec.run0, r.x1)
        }
    } else if spec.dir > 0.0 {
        (spec.run1, r.x1)
    } else {
        (r.x0, spec.run1)
    };
    let (lo, hi) = (lo.max(a), hi.min(b));
    add_door_on(rng, layout, st, hall, axis, coord, lo, hi, 0.9, z);
}

/// Doors between neighbouring rooms whose types go together.
fn extra_doors(rng: &mut ChaCha8Rng, layout: &mut Layout, rooms: &[usize]) {
    for (i, &a) in rooms.iter().enumerate() {
        for &b in &rooms[i + 1..] {
            let (ka, kb) = (layout.rooms[a].kind, layout.rooms[b].kind);
            if !connects(ka, kb)
                || layout
                    .doors
                    .iter()
                    .any(|d| d.rooms.contains(&a) && d.rooms.contains(&b))
            {
                continue;
            }
            let w = if open_plan(ka, kb) {
                rng.random_range(1.4..2.4)
            } else {
                rng.random_range(0.85..1.0)
            };
            add_door(rng, layout, a, b, w, layout.rooms[a].z0);
        }
    }
}

/// Ground-floor types for band rooms (the ends are living room and maybe kitchen).
fn assign_ground_types(
    rng: &mut ChaCha8Rng,
    layout: &mut Layout,
    band: &[usize],
    have_kitchen: bool,
) {
    use RoomType::*;
    // Smallest first: they get the small-room types.
    let mut order: Vec<usize> = band.to_vec();
    order.sort_by(|&a, &b| {
        layout.rooms[a]
            .rect
            .area()
            .total_cmp(&layout.rooms[b].rect.area())
            .then(a.cmp(&b))
    });
    let mut needs: Vec<RoomType> = Vec::new();
    needs.push(Toilet);
    if !have_kitchen {
        needs.push(Kitchen);
    }
    let mut pool = vec![
        Dining, Office, Laundry, Entryway, Family, Library, Bedroom, Tv, Gym, Rec, Lounge, Bathroom,
    ];
    let mut assigned = Vec::new();
    for (n, &r) in order.iter().enumerate() {
        // Bedrooms with en-suites keep their type.
        if layout.rooms[r].kind == Bedroom && is_suite(layout, r) {
            continue;
        }
        let area = layout.rooms[r].rect.area();
        let kind = if n == 0 {
            needs.remove(0)
        } else if let Some(pos) = needs.iter().position(|_| area > 9.0) {
            needs.remove(pos)
        } else {
            let small = area < 9.0;
            let choices: Vec<RoomType> = pool
                .iter()
                .copied()
                .filter(|k| !small || matches!(k, Laundry | Entryway | Office | Bathroom | Bedroom))
                .filter(|k| !assigned.contains(k) || *k == Bedroom)
                .collect();
            *choices.choose(rng).unwrap_or(&Bedroom)
        };
        pool.retain(|&k| k != kind || k == Bedroom);
        assigned.push(kind);
        layout.rooms[r].kind = kind;
    }
}

fn is_suite(layout: &Layout, r: usize) -> bool {
    layout.rooms.iter().enumerate().any(|(i, o)| {
        i != r
            && o.kind == RoomType::Bathroom
            && o.level == layout.rooms[r].level
            && shared_wall(&o.rect, &layout.rooms[r].rect).is_some()
            && o.rect.w() < 2.5
    })
}

/// Upstairs: bedrooms, bathrooms, a closet, an office or a TV room.
fn assign_upper_types(
    rng: &mut ChaCha8Rng,
    layout: &mut Layout,
    band: &[usize],
    left: usize,
    right: Option<usize>,
) {
    use RoomType::*;
    let mut order: Vec<usize> = band.to_vec();
    order.sort_by(|&a, &b| {
        layout.rooms[a]
            .rect
            .area()
            .total_cmp(&layout.rooms[b].rect.area())
            .then(a.cmp(&b))
    });
    let mut pool = vec![Office, Tv, Gym, Library, Closet, Bathroom];
    for (n, &r) in order.iter().enumerate() {
        let area = layout.rooms[r].rect.area();
        let kind = match n {
            0 => Bathroom,
            _ if area < 7.0 => *[Closet, Bathroom, Toilet, Laundry]
                .choose(rng)
                .unwrap_or(&Closet),
            _ if rng.random_bool(0.55) || pool.is_empty() => Bedroom,
            _ => pool.remove(rng.random_range(0..pool.len())),
        };
        layout.rooms[r].kind = kind;
    }
    layout.rooms[left].kind = Bedroom;
    if let Some(r) = right {
        layout.rooms[r].kind = *[Family, Tv, Bedroom, Lounge].choose(rng).unwrap_or(&Family);
    }
}

/// Buildings of one to four rooms: a flat split into a 1x1, 1x2, 1+2 or 2x2 arrangement.
fn small_layout(rng: &mut ChaCha8Rng, rooms: usize, ceiling: f64) -> Layout {
    use RoomType::*;
    let w = rng.random_range(5.0..7.5) + rooms as f64;
    let d = rng.random_range(4.0..6.0);
    let outline = Rect::new(0.0, 0.0, w, d);
    let xs = rng.random_range(0.4..0.6) * w;
    let ys = rng.random_range(0.4..0.6) * d;
    let rects: Vec<Rect> = match rooms {
        1 => vec![outline],
        2 => vec![Rect::new(0.0, 0.0, xs, d), Rect::new(xs, 0.0, w, d)],
        3 => vec![
            Rect::new(0.0, 0.0, xs, d),
            Rect::new(xs, 0.0, w, ys),
            Rect::new(xs, ys, w, d),
        ],
        _ => vec![
            Rect::new(0.0, 0.0, xs, ys),
            Rect::new(xs, 0.0, w, ys),
            Rect::new(0.0, ys, xs, d),
            Rect::new(xs, ys, w, d),
        ],
    };
    let kinds: &[&[RoomType]] = match rooms {
        1 => &[&[Living], &[Bedroom], &[Kitchen], &[Office]],
        2 => &[&[Living, Kitchen], &[Bedroom, Bathroom], &[Office, Toilet]],
        3 => &[
            &[Living, Kitchen, Bathroom],
            &[Bedroom, Bathroom, Closet],
            &[Living, Dining, Kitchen],
        ],
        _ => &[
            &[Living, Kitchen, Bedroom, Bathroom],
            &[Living, Dining, Office, Toilet],
        ],
    };
    let mut kinds: Vec<RoomType> = kinds.choose(rng).map(|k| k.to_vec()).unwrap_or_default();
    // Put the big room first so that small rooms go to the small rects.
    let mut order: Vec<usize> = (0..rects.len()).collect();
    order.sort_by(|&a, &b| rects[b].area().total_cmp(&rects[a].area()).then(a.cmp(&b)));
    kinds.resize(rects.len(), Bedroom);
    let mut layout = Layout {
        levels: vec![Level {
            z: 0.0,
            rect: outline,
        }],
        rooms: Vec::new(),
        doors: Vec::new(),
    };
    let mut typed = vec![Bedroom; rects.len()];
    for (k, &i) in order.iter().enumerate() {
        typed[i] = kinds[k];
    }
    for (i, r) in rects.iter().enumerate() {
        push(
            &mut layout,
            bare_room(*r, 0.0, ceiling, 0, typed[i]),
            &outline,
        );
    }
    // Doors: connect every room to the biggest one directly or through a neighbour.
    let n = layout.rooms.len();
    let mut linked = vec![false; n];
    linked[order[0]] = true;
    for _ in 0..n {
        for a in 0..n {
            for b in 0..n {
                if linked[a]
                    && !linked[b]
                    && shared_wall(&layout.rooms[a].rect, &layout.rooms[b].rect).is_some()
                {
                    let w = if open_plan(layout.rooms[a].kind, layout.rooms[b].kind) {
                        rng.random_range(1.4..2.2)
                    } else {
                        rng.random_range(0.85..1.0)
                    };
                    if add_door(rng, &mut layout, a, b, w, 0.0) {
                        linked[b] = true;
                    }
                }
            }
        }
    }
    layout
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn connected(layout: &Layout) -> bool {
        let n = layout.rooms.len();
        let mut seen = vec![false; n];
        let mut stack = vec![0];
        seen[0] = true;
        while let Some(r) = stack.pop() {
            for d in &layout.doors {
                if d.rooms.contains(&r) {
                    let o = d.other(r);
                    if !seen[o] {
                        seen[o] = true;
                        stack.push(o);
                    }
                }
            }
        }
        seen.iter().all(|&s| s)
    }

    #[test]
    fn layouts_are_connected_and_disjoint() {
        for seed in 0..40u64 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let rooms = 1 + (seed as usize % 16);
            let levels = 1 + (seed as usize % 2);
            let l = native_layout(&mut rng, rooms, levels, 2.6);
            assert!(connected(&l), "seed {seed}: rooms not all reachable");
            for (i, a) in l.rooms.iter().enumerate() {
                assert!(
                    a.rect.w() > 1.2 && a.rect.d() > 1.2,
                    "seed {seed}: room {i} too small {:?}",
                    a.rect
                );
                for b in &l.rooms[i + 1..] {
                    let same_storey = a.z0 < b.z1 - 1e-6 && b.z0 < a.z1 - 1e-6;
                    assert!(
                        !(same_storey && a.rect.overlaps(&b.rect)),
                        "seed {seed}: overlapping rooms"
                    );
                }
            }
            for d in &l.doors {
                assert!(d.s1 - d.s0 >= 0.7, "seed {seed}: narrow door");
                for &r in &d.rooms {
                    let room = &l.rooms[r];
                    assert!(room.wall_on(d.axis, d.coord).is_some());
                    assert!(d.z0 >= room.z0 - 1e-9 && d.z1 <= room.z1 + 1e-9);
                }
            }
        }
    }

    #[test]
    fn two_level_house_has_stairs_reaching_both() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let l = native_layout(&mut rng, 12, 2, 2.6);
        let st = l
            .rooms
            .iter()
            .position(|r| r.kind == RoomType::Stairs)
            .expect("stairs room");
        let levels: Vec<usize> = l
            .doors
            .iter()
            .filter(|d| d.rooms.contains(&st))
            .map(|d| l.rooms[d.other(st)].level)
            .collect();
        assert!(levels.contains(&0) && levels.contains(&1), "{levels:?}");
    }
}
