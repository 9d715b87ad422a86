//! Synthetic rooms around a real building's views (`vlloc synth --graph-from`).
//!
//! The real views keep their positions, flags and graph; this module only invents the
//! architecture around them. Views are grouped into levels by floor height, and each level's
//! plan is cut recursively (a k-d split at the widest gaps between views, seeded) until every
//! cell holds a few nearby views: the cells are the rooms, so rooms tile the level without
//! overlapping and every view sits well inside its room. A doorway is opened wherever a real
//! navigable edge crosses the wall between two neighbouring rooms, so the rendered building
//! agrees with the walkable graph.

use rand::Rng;
use rand::seq::IndexedRandom;
use rand_chacha::ChaCha8Rng;

use super::catalog::RoomType;
use super::geom::{Rect, clampf, shared_wall};
use super::plan::{DOOR_HEIGHT, Layout, bare_room, mark_exterior};
use super::scene::{Door, Level};

/// What the planner needs of a real view.
#[derive(Clone, Copy, Debug)]
pub struct RealView {
    pub pos: [f64; 3],
    pub included: bool,
    pub height: Option<f64>,
}

/// Floor height under a view: camera z minus its height when that is plausible.
fn floor_z(v: &RealView) -> f64 {
    let h = v.height.filter(|h| (0.8..=2.2).contains(h)).unwrap_or(1.5);
    v.pos[2] - h
}

/// Build rooms and doors around `views`; returns the layout and each view's room.
pub fn graph_layout(
    rng: &mut ChaCha8Rng,
    views: &[RealView],
    unobstructed: &[Vec<bool>],
    ceiling: f64,
) -> (Layout, Vec<Option<usize>>) {
    let mut layout = Layout {
        levels: Vec::new(),
        rooms: Vec::new(),
        doors: Vec::new(),
    };
    let mut room_of: Vec<Option<usize>> = vec![None; views.len()];
    if views.is_empty() {
        return (layout, room_of);
    }
    // Levels: sort by floor height, split where it jumps by more than a metre.
    let mut order: Vec<usize> = (0..views.len()).collect();
    order.sort_by(|&a, &b| {
        floor_z(&views[a])
            .total_cmp(&floor_z(&views[b]))
            .then(a.cmp(&b))
    });
    let mut groups: Vec<Vec<usize>> = vec![vec![order[0]]];
    for w in order.windows(2) {
        if floor_z(&views[w[1]]) - floor_z(&views[w[0]]) > 1.0 {
            groups.push(Vec::new());
        }
        if let Some(g) = groups.last_mut() {
            g.push(w[1]);
        }
    }
    for (li, group) in groups.iter().enumerate() {
        let mut fz: Vec<f64> = group.iter().map(|&i| floor_z(&views[i])).collect();
        fz.sort_by(f64::total_cmp);
        let z = fz[fz.len() / 2];
        let (mut x0, mut y0, mut x1, mut y1) = (
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        );
        for &i in group {
            x0 = x0.min(views[i].pos[0]);
            y0 = y0.min(views[i].pos[1]);
            x1 = x1.max(views[i].pos[0]);
            y1 = y1.max(views[i].pos[1]);
        }
        let margin = 1.1;
        let outline = Rect::new(
            x0 - margin,
            y0 - margin,
            x1.max(x0 + 0.6) + margin,
            y1.max(y0 + 0.6) + margin,
        );
        layout.levels.push(Level { z, rect: outline });
        // Cut on included views; excluded ones just land in whichever cell holds them.
        let mut pts: Vec<usize> = group
            .iter()
            .copied()
            .filter(|&i| views[i].included)
            .collect();
        if pts.is_empty() {
            pts = group.clone();
        }
        let mut cells = Vec::new();
        split(rng, views, &pts, outline, &mut cells);
        let first = layout.rooms.len();
        for (rect, members) in &cells {
            let cam_lo = members
                .iter()
                .map(|&i| views[i].pos[2])
                .fold(f64::INFINITY, f64::min);
            let cam_hi = members
                .iter()
                .map(|&i| views[i].pos[2])
                .fold(f64::NEG_INFINITY, f64::max);
            let z0 = if cam_lo.is_finite() {
                z.min(cam_lo - 0.5)
            } else {
                z
            };
            let z1 = (z0 + ceiling).max(if cam_hi.is_finite() { cam_hi + 0.6 } else { z0 });
            let mut room = bare_room(*rect, z0, z1, li, RoomType::Bedroom);
            mark_exterior(&mut room, &outline);
            layout.rooms.push(room);
        }
        for &i in group {
            let (x, y) = (views[i].pos[0], views[i].pos[1]);
            room_of[i] =
                (first..layout.rooms.len()).find(|&r| layout.rooms[r].rect.contains(x, y, -1e-9));
        }
        let members: Vec<Vec<usize>> = cells.iter().map(|c| c.1.clone()).collect();
        assign_types(rng, &mut layout, first, &members, li == 0, views);
    }
    // Doorways where real edges cross between neighbouring rooms.
    for i in 0..views.len() {
        for j in i + 1..views.len() {
            if !(views[i].included && views[j].included && unobstructed[i][j]) {
                continue;
            }
            let (Some(a), Some(b)) = (room_of[i], room_of[j]) else {
                continue;
            };
            if a != b {
                open_between(&mut layout, a, b, views[i].pos, views[j].pos);
            }
        }
    }
    (layout, room_of)
}

/// Recursive k-d cut of `rect` holding views `pts`; pushes the leaf cells with their views.
fn split(
    rng: &mut ChaCha8Rng,
    views: &[RealView],
    pts: &[usize],
    rect: Rect,
    out: &mut Vec<(Rect, Vec<usize>)>,
) {
    let spread = |axis: usize| {
        let lo = pts
            .iter()
            .map(|&i| views[i].pos[axis])
            .fold(f64::INFINITY, f64::min);
        let hi = pts
            .iter()
            .map(|&i| views[i].pos[axis])
            .fold(f64::NEG_INFINITY, f64::max);
        hi - lo
    };
    let cap = rng.random_range(2..=5);
    if pts.len() <= 1 || (pts.len() <= cap && spread(0) <= 5.0 && spread(1) <= 5.0) {
        out.push((rect, pts.to_vec()));
        return;
    }
    let mut best: Option<(f64, usize, f64)> = None;
    for min_gap in [0.9, 0.5] {
        for axis in 0..2 {
            let mut cs: Vec<f64> = pts.iter().map(|&i| views[i].pos[axis]).collect();
            cs.sort_by(f64::total_cmp);
            let (rlo, rhi) = if axis == 0 {
                (rect.x0, rect.x1)
            } else {
                (rect.y0, rect.y1)
            };
            for k in 1..cs.len() {
                let gap = cs[k] - cs[k - 1];
                let m = 0.5 * (cs[k] + cs[k - 1]);
                if gap < min_gap || m - rlo < 1.4 || rhi - m < 1.4 {
                    continue;
                }
                let (nl, nr) = (k as f64, (cs.len() - k) as f64);
                let score =
                    gap.min(3.0) * (1.0 + nl.min(nr) / nl.max(nr)) + rng.random_range(0.0..0.3);
                if best.is_none_or(|b| score > b.0) {
                    best = Some((score, axis, m));
                }
            }
        }
        if best.is_some() {
            break;
        }
    }
    let Some((_, axis, m)) = best else {
        out.push((rect, pts.to_vec()));
        return;
    };
    let (left, right): (Vec<usize>, Vec<usize>) =
        pts.iter().partition(|&&i| views[i].pos[axis] < m);
    let (ra, rb) = if axis == 0 {
        (
            Rect::new(rect.x0, rect.y0, m, rect.y1),
            Rect::new(m, rect.y0, rect.x1, rect.y1),
        )
    } else {
        (
            Rect::new(rect.x0, rect.y0, rect.x1, m),
            Rect::new(rect.x0, m, rect.x1, rect.y1),
        )
    };
    split(rng, views, &left, ra, out);
    split(rng, views, &right, rb, out);
}

/// Open (or widen) a doorway between rooms `a` and `b` where the segment p→q crosses their
/// shared wall.
fn open_between(layout: &mut Layout, a: usize, b: usize, p: [f64; 3], q: [f64; 3]) {
    let Some((axis, coord, lo, hi)) = shared_wall(&layout.rooms[a].rect, &layout.rooms[b].rect)
    else {
        return;
    };
    if hi - lo < 0.8 {
        return;
    }
    let o = 1 - axis;
    let den = q[axis] - p[axis];
    let t = if den.abs() > 1e-9 {
        ((coord - p[axis]) / den).clamp(0.0, 1.0)
    } else {
        0.5
    };
    let s = p[o] + t * (q[o] - p[o]);
    let half = 0.5f64.min(0.5 * (hi - lo) - 0.1);
    let s = clampf(s, lo + 0.1 + half, hi - 0.1 - half);
    let (s0, s1) = (s - half, s + half);
    let (ra, rb) = (&layout.rooms[a], &layout.rooms[b]);
    let z0 = ra.z0.max(rb.z0);
    let z1 = (z0 + DOOR_HEIGHT).min(ra.z1).min(rb.z1);
    if z1 - z0 < 1.5 {
        return;
    }
    for d in layout.doors.iter_mut() {
        let same_pair = (d.rooms == [a, b] || d.rooms == [b, a])
            && d.axis == axis
            && (d.coord - coord).abs() < 1e-9;
        if same_pair && s0 < d.s1 + 0.3 && d.s0 < s1 + 0.3 {
            // Widen an existing doorway, up to an open-plan width.
            let (n0, n1) = (d.s0.min(s0), d.s1.max(s1));
            if n1 - n0 <= 2.6 {
                d.s0 = n0;
                d.s1 = n1;
            }
            return;
        }
    }
    layout.doors.push(Door {
        rooms: [a, b],
        axis,
        coord,
        s0,
        s1,
        z0,
        z1,
    });
}

/// Give the cells of one level plausible types: narrow cells are hallways, small ones
/// bathrooms and closets, the ground floor gets a kitchen and a living room.
fn assign_types(
    rng: &mut ChaCha8Rng,
    layout: &mut Layout,
    first: usize,
    members: &[Vec<usize>],
    ground: bool,
    views: &[RealView],
) {
    use RoomType::*;
    let n = members.len();
    let idx: Vec<usize> = (first..first + n).collect();
    let mut big: Vec<usize> = Vec::new();
    for (k, &r) in idx.iter().enumerate() {
        let rect = layout.rooms[r].rect;
        let (short, long) = (rect.w().min(rect.d()), rect.w().max(rect.d()));
        // Views lined up along a narrow cell read as a corridor.
        let lined = members[k].len() >= 3 && {
            let xs = members[k].iter().map(|&i| views[i].pos[0]);
            let ys = members[k].iter().map(|&i| views[i].pos[1]);
            let sx =
                xs.clone().fold(f64::NEG_INFINITY, f64::max) - xs.fold(f64::INFINITY, f64::min);
            let sy =
                ys.clone().fold(f64::NEG_INFINITY, f64::max) - ys.fold(f64::INFINITY, f64::min);
            sx.min(sy) < 0.6 && sx.max(sy) > 3.0
        };
        layout.rooms[r].kind = if (short < 2.3 && long / short > 2.2) || (lined && short < 3.2) {
            Hallway
        } else if rect.area() < 7.0 {
            *[Bathroom, Toilet, Closet, Laundry, Bathroom]
                .choose(rng)
                .unwrap_or(&Bathroom)
        } else {
            big.push(r);
            Bedroom
        };
    }
    big.sort_by(|&a, &b| {
        layout.rooms[b]
            .rect
            .area()
            .total_cmp(&layout.rooms[a].rect.area())
            .then(a.cmp(&b))
    });
    let mut pool: Vec<RoomType> = if ground {
        vec![
            Living, Kitchen, Dining, Family, Office, Entryway, Library, Lounge, Rec, Tv,
        ]
    } else {
        vec![Bedroom, Bathroom, Office, Tv, Gym, Library, Closet]
    };
    for (k, &r) in big.iter().enumerate() {
        let kind = if ground && k < 2 {
            pool.remove(0)
        } else if rng.random_bool(0.45) || pool.is_empty() {
            Bedroom
        } else {
            pool.remove(rng.random_range(0..pool.len()))
        };
        layout.rooms[r].kind = kind;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn rooms_tile_and_hold_their_views() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        // Two rows of views, 2 m apart, plus an upstairs pair.
        let mut views = Vec::new();
        for i in 0..6 {
            views.push(RealView {
                pos: [i as f64 * 2.0, 0.0, 1.5],
                included: true,
                height: Some(1.5),
            });
            views.push(RealView {
                pos: [i as f64 * 2.0, 3.0, 1.5],
                included: i != 2,
                height: Some(1.5),
            });
        }
        views.push(RealView {
            pos: [0.0, 0.0, 4.5],
            included: true,
            height: Some(1.5),
        });
        views.push(RealView {
            pos: [2.0, 0.0, 4.5],
            included: true,
            height: None,
        });
        let n = views.len();
        let mut un = vec![vec![false; n]; n];
        for i in 0..n {
            for j in 0..n {
                let d = ((views[i].pos[0] - views[j].pos[0]).powi(2)
                    + (views[i].pos[1] - views[j].pos[1]).powi(2))
                .sqrt();
                un[i][j] = i != j && d < 3.1 && (views[i].pos[2] - views[j].pos[2]).abs() < 0.1;
            }
        }
        let (layout, room_of) = graph_layout(&mut rng, &views, &un, 2.6);
        assert_eq!(layout.levels.len(), 2);
        for (i, r) in room_of.iter().enumerate() {
            let r = r.expect("every view has a room");
            let room = &layout.rooms[r];
            // Cuts run between included views; excluded ones only need to be inside.
            let margin = if views[i].included { 0.2 } else { 0.0 };
            assert!(
                room.rect.contains(views[i].pos[0], views[i].pos[1], margin),
                "view {i} too close to a wall"
            );
            assert!(views[i].pos[2] > room.z0 && views[i].pos[2] < room.z1);
        }
        for (i, a) in layout.rooms.iter().enumerate() {
            for b in &layout.rooms[i + 1..] {
                assert!(a.level != b.level || !a.rect.overlaps(&b.rect));
            }
        }
        assert!(!layout.doors.is_empty());
    }
}
