//! The 3-D model of one synthetic building: levels, rooms (boxes with wall/floor styles),
//! doorways (openings in shared walls), objects (built from boxes, cylinders and spheres, or
//! painted on a wall as decals) and views (camera positions with their Matterport pose).
//!
//! The planner (`plan.rs`, `graph_from.rs`) fills the layout, `furnish.rs` the styles and
//! objects, `links.rs` the navigation graph; the renderer and the describer only read it,
//! and `write.rs` turns it into Matterport files.

use super::catalog::{Colour, FloorKind, ObjectKind, Rgb, RoomType, WallPattern};
use super::geom::{Rect, V3};

/// One synthetic building.
#[derive(Clone, Debug)]
pub struct World {
    /// 11-character scan id.
    pub scan_id: String,
    pub levels: Vec<Level>,
    pub rooms: Vec<Room>,
    pub doors: Vec<Door>,
    pub objects: Vec<Object>,
    pub prims: Vec<Prim>,
    pub views: Vec<View>,
    /// Navigable pairs (symmetric, diagonal false), as in the connectivity file.
    pub unobstructed: Vec<Vec<bool>>,
    /// Line-of-sight pairs (a superset of navigable ones).
    pub visible: Vec<Vec<bool>>,
}

/// A storey: its floor height and plan extent.
#[derive(Clone, Debug)]
pub struct Level {
    pub z: f64,
    pub rect: Rect,
}

/// Wall index of a room: 0 = the x0 wall (west), 1 = x1 (east), 2 = y0 (south), 3 = y1 (north).
pub type Wall = u8;

/// Style of a room's walls.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WallStyle {
    pub colour: Colour,
    pub pattern: WallPattern,
    /// Second colour of the pattern (unused for plain walls).
    pub colour2: Colour,
    /// Pattern scale in metres (stripe period, check size, ...).
    pub scale: f32,
}

/// Style of a room's floor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FloorStyle {
    pub kind: FloorKind,
    pub colour: Colour,
    /// Second colour (checker floors).
    pub colour2: Colour,
}

/// A straight flight of stairs filling a stairs room: it rises by `rise` from `run0` to `run1`
/// along `axis` (0 = x, 1 = y), in direction `dir` (+1 or -1).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StairSpec {
    pub axis: usize,
    pub dir: f64,
    pub run0: f64,
    pub run1: f64,
    pub rise: f64,
    pub steps: usize,
}

impl StairSpec {
    /// Height of the stair surface above the room floor at plan coordinate `c` (along `axis`).
    pub fn height_at(&self, c: f64) -> f64 {
        let (lo, hi) = (self.run0.min(self.run1), self.run0.max(self.run1));
        let frac = if self.dir > 0.0 {
            (c - lo) / (hi - lo)
        } else {
            (hi - c) / (hi - lo)
        };
        if frac <= 0.0 {
            0.0
        } else if frac >= 1.0 {
            self.rise
        } else {
            // Step function: the tread under c.
            let k = (frac * self.steps as f64).floor() + 1.0;
            self.rise * k / self.steps as f64
        }
    }
}

/// A room: an axis-aligned box on one level.
#[derive(Clone, Debug)]
pub struct Room {
    pub rect: Rect,
    /// Floor and ceiling heights.
    pub z0: f64,
    pub z1: f64,
    pub level: usize,
    pub kind: RoomType,
    pub wall: WallStyle,
    pub floor: FloorStyle,
    pub ceiling: Colour,
    /// Skirting boards and door frames.
    pub trim: Colour,
    /// Walls on the outside of the building (they may get windows).
    pub exterior: [bool; 4],
    pub stairs: Option<StairSpec>,
    /// Indices into `World::objects`.
    pub objects: Vec<usize>,
}

impl Room {
    /// Wall index of the wall on line `axis == coord`, if it is one of this room's walls.
    pub fn wall_on(&self, axis: usize, coord: f64) -> Option<Wall> {
        const EPS: f64 = 1e-6;
        match axis {
            0 if (coord - self.rect.x0).abs() < EPS => Some(0),
            0 if (coord - self.rect.x1).abs() < EPS => Some(1),
            1 if (coord - self.rect.y0).abs() < EPS => Some(2),
            1 if (coord - self.rect.y1).abs() < EPS => Some(3),
            _ => None,
        }
    }

    /// The wall's extent along its own direction: (start, end) in world coordinates
    /// (y for walls 0/1, x for walls 2/3).
    pub fn wall_span(&self, w: Wall) -> (f64, f64) {
        if w < 2 {
            (self.rect.y0, self.rect.y1)
        } else {
            (self.rect.x0, self.rect.x1)
        }
    }
}

/// A doorway: an opening in the wall two rooms share. The wall is the line
/// `axis-coordinate == coord`; the opening spans `s0..s1` along the wall and `z0..z1`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Door {
    pub rooms: [usize; 2],
    pub axis: usize,
    pub coord: f64,
    pub s0: f64,
    pub s1: f64,
    pub z0: f64,
    pub z1: f64,
}

impl Door {
    /// Plan coordinates of the opening's centre.
    pub fn centre(&self) -> (f64, f64) {
        let s = 0.5 * (self.s0 + self.s1);
        if self.axis == 0 {
            (self.coord, s)
        } else {
            (s, self.coord)
        }
    }
    #[cfg(test)]
    pub fn other(&self, r: usize) -> usize {
        if self.rooms[0] == r {
            self.rooms[1]
        } else {
            self.rooms[0]
        }
    }
}

/// How a wall-mounted object is painted.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum DecalLook {
    /// `style` picks the motif (landscape, abstract blocks, portrait); colours feed it.
    Picture {
        frame: Colour,
        style: u8,
        colours: [Colour; 3],
    },
    /// Reflects the room (the renderer bounces the ray).
    Mirror {
        frame: Colour,
    },
    /// Shows the outdoors.
    Window,
    Clock,
    Whiteboard,
}

/// A flat object on a wall: a rectangle `s0..s1` (along the wall, world coordinates) by
/// `z0..z1` on wall `wall` of its room.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Decal {
    pub wall: Wall,
    pub s0: f32,
    pub s1: f32,
    pub z0: f32,
    pub z1: f32,
    pub look: DecalLook,
}

/// Surface materials of primitives. `front` is the box face (see `geom::ray_box`) that
/// carries the detail (book spines, oven door, ...).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Mat {
    Solid(Rgb),
    /// Wood grain.
    Wood(Rgb),
    /// Slight weave noise.
    Fabric(Rgb),
    /// Noisy foliage green.
    Leaf(Rgb),
    /// Emissive (lamp shades).
    Glow(Rgb),
    Books {
        front: u8,
    },
    Screen {
        front: u8,
    },
    Drawers {
        c: Rgb,
        front: u8,
    },
    Stove {
        c: Rgb,
        front: u8,
    },
    Fridge {
        c: Rgb,
        front: u8,
    },
    Washer {
        c: Rgb,
        front: u8,
    },
    Fire {
        c: Rgb,
        front: u8,
    },
    Rug {
        c1: Rgb,
        c2: Rgb,
    },
    Keys,
    Water,
    Clothes {
        front: u8,
    },
    Shelves {
        front: u8,
    },
}

/// A solid primitive.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Prim {
    Box {
        lo: V3,
        hi: V3,
        mat: Mat,
    },
    /// Vertical cylinder with caps.
    Cyl {
        cx: f32,
        cy: f32,
        r: f32,
        z0: f32,
        z1: f32,
        mat: Mat,
    },
    Sphere {
        c: V3,
        r: f32,
        mat: Mat,
    },
}

impl Prim {
    /// Bounding box.
    pub fn bounds(&self) -> (V3, V3) {
        match *self {
            Prim::Box { lo, hi, .. } => (lo, hi),
            Prim::Cyl {
                cx, cy, r, z0, z1, ..
            } => (
                V3 {
                    x: cx - r,
                    y: cy - r,
                    z: z0,
                },
                V3 {
                    x: cx + r,
                    y: cy + r,
                    z: z1,
                },
            ),
            Prim::Sphere { c, r, .. } => (c - V3 { x: r, y: r, z: r }, c + V3 { x: r, y: r, z: r }),
        }
    }
}

/// A piece of furniture, an appliance or a wall decoration.
#[derive(Clone, Debug)]
pub struct Object {
    pub kind: ObjectKind,
    pub room: usize,
    /// Main colour, when a description may name it.
    pub colour: Option<Colour>,
    /// Bounding box (for a decal: the decal rectangle, a few mm thick).
    pub lo: V3,
    pub hi: V3,
    /// Range into `World::prims` (empty for decals).
    pub prims: std::ops::Range<usize>,
    pub decal: Option<Decal>,
}

impl Object {
    /// Horizontal distance from a plan point to the object's footprint.
    pub fn plan_dist(&self, x: f64, y: f64) -> f64 {
        Rect::new(
            self.lo.x as f64,
            self.lo.y as f64,
            self.hi.x as f64,
            self.hi.y as f64,
        )
        .dist(x, y)
    }
}

/// A panorama position.
#[derive(Clone, Debug)]
pub struct View {
    /// 32 lowercase hex characters.
    pub id: String,
    /// Camera-to-world pose, row-major, translation at 3, 7, 11.
    pub pose: [f64; 16],
    /// Camera height above the floor, as written in the connectivity file.
    pub height: Option<f64>,
    /// Region (room) index, None when the view is in no room.
    pub room: Option<usize>,
    pub included: bool,
}

impl View {
    /// Camera centre.
    pub fn pos(&self) -> [f64; 3] {
        [self.pose[3], self.pose[7], self.pose[11]]
    }
}

/// The pose this generator uses: camera x = world x, camera y (down) = world -z, camera z
/// (look, skybox face 3) = world +y, i.e. heading 0.
pub fn standard_pose(x: f64, y: f64, z: f64) -> [f64; 16] {
    [
        1.0, 0.0, 0.0, x, 0.0, 0.0, 1.0, y, 0.0, -1.0, 0.0, z, 0.0, 0.0, 0.0, 1.0,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stairs_rise_stepwise() {
        let s = StairSpec {
            axis: 0,
            dir: 1.0,
            run0: 1.0,
            run1: 4.0,
            rise: 3.0,
            steps: 10,
        };
        assert_eq!(s.height_at(0.5), 0.0);
        assert_eq!(s.height_at(4.5), 3.0);
        assert!((s.height_at(1.05) - 0.3).abs() < 1e-9);
        let d = StairSpec { dir: -1.0, ..s };
        assert_eq!(d.height_at(0.5), 3.0);
        assert_eq!(d.height_at(4.5), 0.0);
    }
}
