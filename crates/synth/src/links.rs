//! Views and the navigation graph of native synthetic buildings.
//!
//! Cameras go on a ~2.4 m grid inside each furnished room, each snapped to the nearest
//! spot with room to stand (0.45 m from walls and furniture); hallways get a line of views
//! down the middle and stairs rooms one at the bottom, one half-way up and one on the top
//! landing. Edges join views of one room closer than 3.2 m (plus whatever keeps the room
//! connected) and, for every doorway, the nearest view on each side. One view per building
//! is an excluded near-duplicate, as Matterport has them. `visible` is line of sight through
//! walls and doorways, computed by the renderer.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::catalog::{ObjectKind, RoomType};
use super::render::Tracer;
use super::scene::{Object, Room, View, World, standard_pose};

/// Camera height above the floor, before jitter.
const EYE: f64 = 1.5;
/// Longest same-room edge (m).
const ROOM_EDGE: f64 = 3.2;

/// 32 lowercase hex characters.
pub fn view_id(rng: &mut ChaCha8Rng) -> String {
    format!("{:032x}", rng.random::<u128>())
}

fn round4(x: f64) -> f64 {
    (x * 1e4).round() / 1e4
}

/// Is (x, y) a place to stand in room `r`: away from walls and solid furniture.
fn standable(room: &Room, r: usize, objects: &[Object], x: f64, y: f64, clear: f64) -> bool {
    if !room.rect.contains(x, y, clear) {
        return false;
    }
    !objects.iter().any(|o| {
        o.room == r && o.decal.is_none() && o.kind != ObjectKind::Rug && o.plan_dist(x, y) < clear
    })
}

/// Nearest standable point to (x, y) within 1.2 m.
fn snap(room: &Room, r: usize, objects: &[Object], x: f64, y: f64) -> Option<(f64, f64)> {
    if standable(room, r, objects, x, y, 0.45) {
        return Some((x, y));
    }
    for ring in 1..=12 {
        let rad = ring as f64 * 0.1;
        for k in 0..16 {
            let a = k as f64 * std::f64::consts::PI / 8.0;
            let (px, py) = (x + rad * a.cos(), y + rad * a.sin());
            if standable(room, r, objects, px, py, 0.45) {
                return Some((px, py));
            }
        }
    }
    None
}

/// Camera positions (x, y, floor-relative height of the floor under it) for one room.
fn room_spots(
    rng: &mut ChaCha8Rng,
    room: &Room,
    r: usize,
    objects: &[Object],
) -> Vec<(f64, f64, f64)> {
    let rc = room.rect;
    if let Some(st) = room.stairs {
        let (lo, hi) = (st.run0.min(st.run1), st.run0.max(st.run1));
        let (bottom, top) = if st.dir > 0.0 {
            (0.5 * (rc.x0 + lo), 0.5 * (hi + rc.x1))
        } else {
            (0.5 * (hi + rc.x1), 0.5 * (rc.x0 + lo))
        };
        let mid = 0.5 * (lo + hi);
        return [bottom, mid, top]
            .iter()
            .map(|&x| (x, rc.cy(), st.height_at(x)))
            .collect();
    }
    let mut spots: Vec<(f64, f64)> = Vec::new();
    let narrow = rc.w().min(rc.d()) < 2.3;
    let cells: Vec<(f64, f64)> = if narrow {
        let long_x = rc.w() >= rc.d();
        let len = rc.w().max(rc.d());
        let n = (((len - 1.4) / 2.2).floor() as usize + 1).max(1);
        (0..n)
            .map(|k| {
                let t = if n == 1 {
                    0.5 * len
                } else {
                    0.7 + (len - 1.4) * k as f64 / (n - 1) as f64
                };
                if long_x {
                    (rc.x0 + t, rc.cy())
                } else {
                    (rc.cx(), rc.y0 + t)
                }
            })
            .collect()
    } else {
        let nx = (rc.w() / 2.4).round().max(1.0) as usize;
        let ny = (rc.d() / 2.4).round().max(1.0) as usize;
        let mut c = Vec::new();
        for j in 0..ny {
            for i in 0..nx {
                let jx = rng.random_range(-0.2..0.2);
                let jy = rng.random_range(-0.2..0.2);
                c.push((
                    rc.x0 + rc.w() * (i as f64 + 0.5) / nx as f64 + jx,
                    rc.y0 + rc.d() * (j as f64 + 0.5) / ny as f64 + jy,
                ));
            }
        }
        c
    };
    for (x, y) in cells {
        if let Some((px, py)) = snap(room, r, objects, x, y)
            && spots.iter().all(|&(qx, qy)| (qx - px).hypot(qy - py) > 1.4)
        {
            spots.push((px, py));
        }
    }
    if spots.is_empty() {
        // Crowded room: the most open point on a fine grid.
        let mut best = (f64::NEG_INFINITY, rc.cx(), rc.cy());
        for j in 0..=20 {
            for i in 0..=20 {
                let x = rc.x0 + rc.w() * i as f64 / 20.0;
                let y = rc.y0 + rc.d() * j as f64 / 20.0;
                let wall = (x - rc.x0).min(rc.x1 - x).min(y - rc.y0).min(rc.y1 - y);
                let furn = objects
                    .iter()
                    .filter(|o| o.room == r && o.decal.is_none() && o.kind != ObjectKind::Rug)
                    .map(|o| o.plan_dist(x, y))
                    .fold(f64::INFINITY, f64::min);
                let c = wall.min(furn);
                if c > best.0 {
                    best = (c, x, y);
                }
            }
        }
        spots.push((best.1, best.2));
    }
    spots.into_iter().map(|(x, y)| (x, y, 0.0)).collect()
}

/// Place the views of a native building (room by room), with one excluded duplicate.
pub fn place_views(rng: &mut ChaCha8Rng, world: &mut World) {
    let mut views = Vec::new();
    for (r, room) in world.rooms.iter().enumerate() {
        for (x, y, rise) in room_spots(rng, room, r, &world.objects) {
            let h = round4(EYE + rng.random_range(-0.04..0.08));
            let (x, y) = (round4(x), round4(y));
            let z = round4(room.z0 + rise + h);
            views.push(View {
                id: view_id(rng),
                pose: standard_pose(x, y, z),
                height: Some(h),
                room: Some(r),
                included: true,
            });
        }
    }
    if views.len() >= 12 {
        // A near-duplicate capture, excluded from the graph like Matterport's.
        for _ in 0..10 {
            let k = rng.random_range(0..views.len());
            let Some(r) = views[k].room else { continue };
            if world.rooms[r].stairs.is_some() {
                continue;
            }
            let [x, y, z] = views[k].pos();
            let a = rng.random_range(0.0..std::f64::consts::TAU);
            let (nx, ny) = (round4(x + 0.3 * a.cos()), round4(y + 0.3 * a.sin()));
            if !standable(&world.rooms[r], r, &world.objects, nx, ny, 0.3) {
                continue;
            }
            let at = rng.random_range(0..=views.len());
            views.insert(
                at,
                View {
                    id: view_id(rng),
                    pose: standard_pose(nx, ny, z),
                    height: views[k].height,
                    room: Some(r),
                    included: false,
                },
            );
            break;
        }
    }
    world.views = views;
}

fn dist3(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Build `unobstructed` for a native building.
pub fn link_views(world: &mut World) {
    let n = world.views.len();
    let mut un = vec![vec![false; n]; n];
    let link = |un: &mut Vec<Vec<bool>>, i: usize, j: usize| {
        if i != j {
            un[i][j] = true;
            un[j][i] = true;
        }
    };
    for r in 0..world.rooms.len() {
        let ids: Vec<usize> = (0..n)
            .filter(|&i| world.views[i].room == Some(r) && world.views[i].included)
            .collect();
        if world.rooms[r].kind == RoomType::Stairs {
            for w in ids.windows(2) {
                link(&mut un, w[0], w[1]);
            }
            continue;
        }
        for (a, &i) in ids.iter().enumerate() {
            for &j in &ids[a + 1..] {
                if dist3(world.views[i].pos(), world.views[j].pos()) <= ROOM_EDGE {
                    link(&mut un, i, j);
                }
            }
        }
        // Join leftover components of the room through their closest pair.
        loop {
            let comp = components(&un, &ids);
            if comp.iter().all(|&c| c == comp[0]) {
                break;
            }
            let mut best = (f64::INFINITY, 0, 0);
            for (a, &i) in ids.iter().enumerate() {
                for (b, &j) in ids.iter().enumerate() {
                    if comp[a] == comp[0] && comp[b] != comp[0] {
                        let d = dist3(world.views[i].pos(), world.views[j].pos());
                        if d < best.0 {
                            best = (d, i, j);
                        }
                    }
                }
            }
            link(&mut un, best.1, best.2);
        }
    }
    for d in &world.doors {
        let (cx, cy) = d.centre();
        let target = [cx, cy, d.z0 + EYE];
        let nearest = |r: usize| {
            (0..n)
                .filter(|&i| world.views[i].room == Some(r) && world.views[i].included)
                .min_by(|&a, &b| {
                    dist3(world.views[a].pos(), target)
                        .total_cmp(&dist3(world.views[b].pos(), target))
                })
        };
        if let (Some(a), Some(b)) = (nearest(d.rooms[0]), nearest(d.rooms[1])) {
            link(&mut un, a, b);
        }
    }
    // Excluded duplicates are "unobstructed" to their twin, as in the real files.
    for i in 0..n {
        if world.views[i].included {
            continue;
        }
        if let Some(j) = (0..n)
            .filter(|&j| {
                j != i && world.views[j].included && world.views[j].room == world.views[i].room
            })
            .min_by(|&a, &b| {
                dist3(world.views[a].pos(), world.views[i].pos())
                    .total_cmp(&dist3(world.views[b].pos(), world.views[i].pos()))
            })
        {
            link(&mut un, i, j);
        }
    }
    world.unobstructed = un;
}

/// Component label of each of `ids` in the graph `un` restricted to them.
fn components(un: &[Vec<bool>], ids: &[usize]) -> Vec<usize> {
    let mut comp = vec![usize::MAX; ids.len()];
    for s in 0..ids.len() {
        if comp[s] != usize::MAX {
            continue;
        }
        comp[s] = s;
        let mut stack = vec![s];
        while let Some(a) = stack.pop() {
            for b in 0..ids.len() {
                if comp[b] == usize::MAX && un[ids[a]][ids[b]] {
                    comp[b] = s;
                    stack.push(b);
                }
            }
        }
    }
    comp
}

/// `visible[i][j]`: navigable, or j's camera in line of sight from i's.
pub fn visible_matrix(world: &World, tracer: &Tracer) -> Vec<Vec<bool>> {
    let n = world.views.len();
    let mut vis = vec![vec![false; n]; n];
    for (i, row) in vis.iter_mut().enumerate() {
        let Some(ri) = world.views[i].room else {
            continue;
        };
        let [x, y, z] = world.views[i].pos();
        let a = super::geom::v3(x as f32, y as f32, z as f32);
        for (j, cell) in row.iter_mut().enumerate() {
            if i == j {
                continue;
            }
            let [bx, by, bz] = world.views[j].pos();
            *cell = world.unobstructed[i][j]
                || tracer.line_of_sight(a, ri, super::geom::v3(bx as f32, by as f32, bz as f32));
        }
    }
    vis
}
