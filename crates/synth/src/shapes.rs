//! Object shapes: the boxes, cylinders and spheres each kind of furniture is built from,
//! before it is placed. A shape lives in its own local frame: `a` runs along the wall it
//! stands against (centred on 0), `b` points out from that wall into the room, `z` is up
//! from the floor. Metres throughout. [`shape`] picks the builder for a kind; each builder
//! draws its own sizes and colours from the RNG, and `furnish` places the result.
//!
//! The order of the `rng` draws in each builder is part of the output: a seed's buildings
//! and pixels depend on it, so a builder may be rewritten only with the same draws in the
//! same order (and the same float arithmetic).

use rand::Rng;
use rand::seq::IndexedRandom;
use rand_chacha::ChaCha8Rng;

use super::catalog::{Colour, FABRIC_COLOURS, ObjectKind, Rgb};
use super::scene::Mat;

/// The object's front face, resolved to a world face when the object is placed.
pub const FRONT: u8 = 255;

/// A primitive in an object's local frame.
#[derive(Clone, Copy, Debug)]
pub enum Part {
    Box {
        a0: f32,
        a1: f32,
        b0: f32,
        b1: f32,
        z0: f32,
        z1: f32,
        mat: Mat,
    },
    Cyl {
        a: f32,
        b: f32,
        r: f32,
        z0: f32,
        z1: f32,
        mat: Mat,
    },
    Sph {
        a: f32,
        b: f32,
        z: f32,
        r: f32,
        mat: Mat,
    },
}

/// An object shape before placement.
pub struct Shape {
    pub kind: ObjectKind,
    /// The colour a description may mention ("a blue sofa"), where the kind has one.
    pub colour: Option<Colour>,
    pub parts: Vec<Part>,
}

impl Shape {
    fn plain(kind: ObjectKind, parts: Vec<Part>) -> Shape {
        Shape {
            kind,
            colour: None,
            parts,
        }
    }
    fn coloured(kind: ObjectKind, colour: Colour, parts: Vec<Part>) -> Shape {
        Shape {
            kind,
            colour: Some(colour),
            parts,
        }
    }
}

/// A box spanning `a0..a1` along the wall, `b0..b1` out from it, `z0..z1` up.
fn bx(a0: f32, a1: f32, b0: f32, b1: f32, z0: f32, z1: f32, mat: Mat) -> Part {
    Part::Box {
        a0,
        a1,
        b0,
        b1,
        z0,
        z1,
        mat,
    }
}

/// An upright cylinder of radius `r` centred at (`a`, `b`), from `z0` up to `z1`.
fn cyl(a: f32, b: f32, r: f32, z0: f32, z1: f32, mat: Mat) -> Part {
    Part::Cyl {
        a,
        b,
        r,
        z0,
        z1,
        mat,
    }
}

/// A sphere of radius `r` centred at (`a`, `b`, `z`).
fn sph(a: f32, b: f32, z: f32, r: f32, mat: Mat) -> Part {
    Part::Sph { a, b, z, r, mat }
}

/// A box `w` wide centred on the frame, from 2 cm off the wall out to `depth`, floor to
/// `h`: the body of cabinets, shelves, fridges and TV stands.
fn upright(w: f32, depth: f32, h: f32, mat: Mat) -> Part {
    bx(-w / 2.0, w / 2.0, 0.02, depth, 0.0, h, mat)
}

/// Four 4 cm square posts from the floor up to `top`, each with its low-`a`, low-`b`
/// corner at one of `corners` (sofa feet, chair legs).
fn posts(corners: [(f32, f32); 4], top: f32, mat: Mat) -> impl Iterator<Item = Part> {
    corners
        .into_iter()
        .map(move |(a, b)| bx(a, a + 0.04, b, b + 0.04, 0.0, top, mat))
}

/// Four table legs at (±a, ±b), 6 cm square, up to `top`.
fn legs(parts: &mut Vec<Part>, a: f32, b: f32, top: f32, m: Mat) {
    for (x, y) in [(-a, -b), (a, -b), (-a, b), (a, b)] {
        parts.push(bx(x - 0.03, x + 0.03, y - 0.03, y + 0.03, 0.0, top, m));
    }
}

/// A table: a `w` x `d` top centred on the frame from `z0` to `z1`, on legs set `inset`
/// in from its corners.
fn table_on_legs(w: f32, d: f32, z0: f32, z1: f32, inset: f32, top: Mat, leg: Mat) -> Vec<Part> {
    let mut parts = vec![bx(-w / 2.0, w / 2.0, -d / 2.0, d / 2.0, z0, z1, top)];
    legs(&mut parts, w / 2.0 - inset, d / 2.0 - inset, z0, leg);
    parts
}

pub fn rgb(c: Colour) -> Rgb {
    c.rgb()
}

fn solid(c: Colour) -> Mat {
    Mat::Solid(rgb(c))
}

fn drawers(c: Rgb) -> Mat {
    Mat::Drawers { c, front: FRONT }
}

const SCREEN: Mat = Mat::Screen { front: FRONT };

/// One of `options`, uniformly (one draw). Every list passed here is a non-empty constant;
/// the fallback only satisfies the type.
fn pick(rng: &mut ChaCha8Rng, options: &[Colour]) -> Colour {
    *options.choose(rng).unwrap_or(&Colour::Grey)
}

fn wood(rng: &mut ChaCha8Rng) -> Rgb {
    use Colour::*;
    rgb(pick(rng, &[Tan, Brown, DarkBrown, Brown]))
}

/// Uniform in `lo..hi`, or `lo` when the interval is empty.
pub fn r32(rng: &mut ChaCha8Rng, lo: f32, hi: f32) -> f32 {
    if hi > lo {
        rng.random_range(lo..hi)
    } else {
        lo
    }
}

/// Width and then height of a tall piece, the height kept 10 cm under the ceiling.
fn tall_size(rng: &mut ChaCha8Rng, w: (f32, f32), h: (f32, f32), room_h: f32) -> (f32, f32) {
    let w = r32(rng, w.0, w.1);
    let h = r32(rng, h.0, h.1).min(room_h - 0.1);
    (w, h)
}

/// Build the local shape of an object (not decals, not stairs; counters are
/// [`counter_shape`], which needs the length of its wall).
pub fn shape(rng: &mut ChaCha8Rng, kind: ObjectKind, room_h: f32) -> Shape {
    use ObjectKind::*;
    match kind {
        Bed => bed(rng),
        Nightstand => nightstand(rng),
        Wardrobe => wardrobe(rng, room_h),
        Dresser => dresser(rng),
        Toilet => toilet(rng),
        Sink => sink(rng),
        Bathtub => bathtub(rng),
        Sofa => sofa(rng),
        Armchair => armchair(rng),
        Chair => chair(rng),
        Bench => bench(rng),
        CoffeeTable => coffee_table(rng),
        Table => dining_table(rng),
        Desk => desk(rng),
        PoolTable => pool_table(),
        Computer => computer(),
        Tv => tv(rng),
        Fireplace => fireplace(rng),
        Piano => piano(),
        FloorLamp => floor_lamp(),
        Rug => rug(rng),
        Plant => plant(rng),
        Stove => stove(rng, room_h),
        Fridge => fridge(rng, room_h),
        WashingMachine => washing_machine(rng),
        Bookshelf => bookshelf(rng, room_h),
        Shelves => shelves(rng, room_h),
        ClothesRail => clothes_rail(rng),
        CoatRack => coat_rack(rng),
        Treadmill => treadmill(),
        ExerciseBall => exercise_ball(rng),
        Counter | Stairs | Mirror | Picture | Window | Clock | Whiteboard => {
            Shape::plain(kind, Vec::new())
        }
    }
}

// Bedroom.

/// Single (30%) or double, a wooden or upholstered headboard, pillows and a blanket.
fn bed(rng: &mut ChaCha8Rng) -> Shape {
    use Colour::*;
    let w = if rng.random_bool(0.3) {
        r32(rng, 0.95, 1.1)
    } else {
        r32(rng, 1.5, 1.8)
    };
    let d = 2.05;
    let c = pick(rng, FABRIC_COLOURS);
    let wd = wood(rng);
    let head = if rng.random_bool(0.5) {
        Mat::Wood(wd)
    } else {
        Mat::Fabric(rgb(pick(rng, &[Grey, Beige, Navy, Cream])))
    };
    let hw = w / 2.0;
    let (sheet, blanket, pillow) = (solid(White), Mat::Fabric(rgb(c)), solid(Cream));
    let mut parts = vec![
        bx(-hw, hw, 0.06, d, 0.0, 0.32, Mat::Wood(wd)),
        bx(-hw - 0.04, hw + 0.04, 0.0, 0.07, 0.0, 1.1, head),
        bx(-hw + 0.02, hw - 0.02, 0.08, d - 0.02, 0.32, 0.54, sheet),
        bx(-hw - 0.01, hw + 0.01, 0.7, d + 0.01, 0.3, 0.57, blanket),
    ];
    if w > 1.3 {
        parts.push(bx(-hw + 0.08, -0.04, 0.12, 0.5, 0.54, 0.67, pillow));
        parts.push(bx(0.04, hw - 0.08, 0.12, 0.5, 0.54, 0.67, pillow));
    } else {
        parts.push(bx(-hw + 0.1, hw - 0.1, 0.12, 0.5, 0.54, 0.67, pillow));
    }
    Shape::coloured(ObjectKind::Bed, c, parts)
}

/// A chest of drawers with a lamp on it.
fn nightstand(rng: &mut ChaCha8Rng) -> Shape {
    let wd = wood(rng);
    let parts = vec![
        bx(-0.23, 0.23, 0.02, 0.42, 0.0, 0.56, drawers(wd)),
        cyl(0.0, 0.2, 0.05, 0.56, 0.78, solid(Colour::Gold)),
        cyl(0.0, 0.2, 0.15, 0.76, 0.98, Mat::Glow(rgb(Colour::Cream))),
    ];
    Shape::plain(ObjectKind::Nightstand, parts)
}

/// Two doors under a cornice, with a gap between them and two handles.
fn wardrobe(rng: &mut ChaCha8Rng, room_h: f32) -> Shape {
    let (w, h) = tall_size(rng, (1.0, 1.6), (1.95, 2.2), room_h);
    let wd = Mat::Wood(wood(rng));
    let (gap, gold) = (solid(Colour::DarkBrown), solid(Colour::Gold));
    let parts = vec![
        upright(w, 0.62, h, wd),
        bx(-w / 2.0 - 0.02, w / 2.0 + 0.02, 0.0, 0.65, h - 0.06, h, wd),
        bx(-0.008, 0.008, 0.62, 0.63, 0.04, h - 0.08, gap),
        bx(-0.07, -0.03, 0.62, 0.65, 0.95, 1.15, gold),
        bx(0.03, 0.07, 0.62, 0.65, 0.95, 1.15, gold),
    ];
    Shape::plain(ObjectKind::Wardrobe, parts)
}

/// Drawers on two feet, with a vase on top.
fn dresser(rng: &mut ChaCha8Rng) -> Shape {
    use Colour::*;
    let w = r32(rng, 0.9, 1.3);
    let h = r32(rng, 0.8, 1.0);
    let body = drawers(wood(rng));
    let mut parts = vec![bx(-w / 2.0, w / 2.0, 0.02, 0.5, 0.06, h, body)];
    for a in [-w / 2.0 + 0.03, w / 2.0 - 0.07] {
        parts.push(bx(a, a + 0.04, 0.04, 0.48, 0.0, 0.06, solid(DarkBrown)));
    }
    let vase = pick(rng, &[Blue, Red, White, Teal]);
    parts.push(cyl(w / 4.0, 0.25, 0.07, h, h + 0.28, solid(vase)));
    Shape::plain(ObjectKind::Dresser, parts)
}

// Bathroom.

/// Cistern and lid against the wall, pedestal, bowl and seat in front.
fn toilet(rng: &mut ChaCha8Rng) -> Shape {
    let seat = if rng.random_bool(0.5) {
        Colour::White
    } else {
        Colour::LightGrey
    };
    let white = solid(Colour::White);
    let parts = vec![
        bx(-0.2, 0.2, 0.02, 0.22, 0.38, 0.8, white),
        bx(-0.21, 0.21, 0.01, 0.23, 0.8, 0.83, white),
        cyl(0.0, 0.43, 0.13, 0.0, 0.3, white),
        cyl(0.0, 0.46, 0.21, 0.3, 0.42, white),
        cyl(0.0, 0.46, 0.22, 0.42, 0.45, solid(seat)),
    ];
    Shape::plain(ObjectKind::Toilet, parts)
}

/// A vanity cabinet with a top, a basin and a tap.
fn sink(rng: &mut ChaCha8Rng) -> Shape {
    use Colour::*;
    let w = r32(rng, 0.6, 0.9);
    let cab = rgb(pick(rng, &[White, Brown, Navy, Grey, Tan]));
    let (top, silver) = (solid(White), solid(Silver));
    let parts = vec![
        upright(w, 0.5, 0.82, drawers(cab)),
        bx(-w / 2.0 - 0.01, w / 2.0 + 0.01, 0.0, 0.53, 0.82, 0.86, top),
        cyl(0.0, 0.29, 0.19, 0.86, 0.87, solid(Grey)),
        cyl(0.0, 0.08, 0.02, 0.86, 1.03, silver),
        bx(-0.015, 0.015, 0.08, 0.2, 1.0, 1.03, silver),
    ];
    Shape::plain(ObjectKind::Sink, parts)
}

/// A white tub along the wall, filled with water, with a tap.
fn bathtub(rng: &mut ChaCha8Rng) -> Shape {
    let w = r32(rng, 1.5, 1.75);
    let hw = w / 2.0;
    let (white, silver) = (solid(Colour::White), solid(Colour::Silver));
    let parts = vec![
        bx(-hw, hw, 0.0, 0.76, 0.0, 0.56, white),
        bx(-hw + 0.07, hw - 0.07, 0.07, 0.69, 0.56, 0.566, Mat::Water),
        cyl(-hw + 0.2, 0.06, 0.025, 0.56, 0.8, silver),
    ];
    Shape::plain(ObjectKind::Bathtub, parts)
}

// Seating.

/// Two or three seat cushions, and a throw cushion in an accent colour.
fn sofa(rng: &mut ChaCha8Rng) -> Shape {
    use Colour::*;
    let w = r32(rng, 1.8, 2.3);
    let mut shape = upholstered(rng, ObjectKind::Sofa, w, if w > 2.05 { 3 } else { 2 });
    let hw = w / 2.0;
    let accent = Mat::Fabric(rgb(pick(rng, &[Yellow, White, Orange, Teal, Pink])));
    let cushion = bx(-hw + 0.2, -hw + 0.55, 0.27, 0.4, 0.53, 0.85, accent);
    shape.parts.push(cushion);
    shape
}

fn armchair(rng: &mut ChaCha8Rng) -> Shape {
    let w = r32(rng, 0.8, 0.95);
    upholstered(rng, ObjectKind::Armchair, w, 1)
}

/// A fabric seat `w` wide: base, `n` seat cushions, back, two arms, four feet.
fn upholstered(rng: &mut ChaCha8Rng, kind: ObjectKind, w: f32, n: i32) -> Shape {
    let c = pick(rng, FABRIC_COLOURS);
    let f = Mat::Fabric(rgb(c));
    let cushion = Mat::Fabric(rgb(c).map(|v| v * 0.92));
    let hw = w / 2.0;
    let mut parts = vec![bx(-hw, hw, 0.02, 0.9, 0.08, 0.42, f)];
    let inner = w - 0.34;
    for k in 0..n {
        let a0 = -inner / 2.0 + inner * k as f32 / n as f32;
        let a1 = a0 + inner / n as f32 - 0.01;
        parts.push(bx(a0 + 0.01, a1, 0.25, 0.9, 0.42, 0.53, cushion));
    }
    parts.push(bx(-hw + 0.17, hw - 0.17, 0.02, 0.26, 0.42, 0.9, f));
    parts.push(bx(-hw, -hw + 0.17, 0.02, 0.9, 0.08, 0.66, f));
    parts.push(bx(hw - 0.17, hw, 0.02, 0.9, 0.08, 0.66, f));
    let feet = [
        (-hw + 0.03, 0.05),
        (hw - 0.07, 0.05),
        (-hw + 0.03, 0.83),
        (hw - 0.07, 0.83),
    ];
    parts.extend(posts(feet, 0.08, solid(Colour::DarkBrown)));
    Shape::coloured(kind, c, parts)
}

/// Wooden (60%) or painted: seat, back, four legs. Local +b points away from the back.
fn chair(rng: &mut ChaCha8Rng) -> Shape {
    use Colour::*;
    let m = if rng.random_bool(0.6) {
        Mat::Wood(wood(rng))
    } else {
        solid(pick(rng, &[Black, White, Red, Grey]))
    };
    let mut parts = vec![
        bx(-0.22, 0.22, 0.0, 0.44, 0.43, 0.48, m),
        bx(-0.22, 0.22, 0.0, 0.05, 0.48, 0.95, m),
    ];
    let legs = [(-0.21, 0.01), (0.17, 0.01), (-0.21, 0.39), (0.17, 0.39)];
    parts.extend(posts(legs, 0.43, m));
    Shape::plain(ObjectKind::Chair, parts)
}

/// A wooden plank on two slab legs.
fn bench(rng: &mut ChaCha8Rng) -> Shape {
    let w = r32(rng, 1.0, 1.4);
    let wd = Mat::Wood(wood(rng));
    let parts = vec![
        bx(-w / 2.0, w / 2.0, 0.02, 0.42, 0.4, 0.46, wd),
        bx(-w / 2.0 + 0.05, -w / 2.0 + 0.1, 0.04, 0.4, 0.0, 0.4, wd),
        bx(w / 2.0 - 0.1, w / 2.0 - 0.05, 0.04, 0.4, 0.0, 0.4, wd),
    ];
    Shape::plain(ObjectKind::Bench, parts)
}

// Tables and desks (free-standing ones are centred on the frame).

/// Low, wooden or black, with books on it.
fn coffee_table(rng: &mut ChaCha8Rng) -> Shape {
    let w = r32(rng, 0.95, 1.25);
    let d = 0.55;
    let top = if rng.random_bool(0.7) {
        Mat::Wood(wood(rng))
    } else {
        solid(Colour::Black)
    };
    let leg = solid(Colour::DarkBrown);
    let mut parts = table_on_legs(w, d, 0.38, 0.43, 0.03, top, leg);
    parts.push(bx(-0.15, 0.1, -0.1, 0.08, 0.43, 0.48, solid(Colour::Red)));
    Shape::plain(ObjectKind::CoffeeTable, parts)
}

/// A wooden dining table with a bowl in the middle.
fn dining_table(rng: &mut ChaCha8Rng) -> Shape {
    use Colour::*;
    let w = r32(rng, 1.4, 1.8);
    let d = r32(rng, 0.85, 1.0);
    let wd = Mat::Wood(wood(rng));
    let mut parts = table_on_legs(w, d, 0.72, 0.76, 0.05, wd, wd);
    let bowl = pick(rng, &[Yellow, Red, Blue, White]);
    parts.push(cyl(0.0, 0.0, 0.09, 0.76, 0.86, solid(bowl)));
    Shape::plain(ObjectKind::Table, parts)
}

/// A top on a drawer pedestal (right) and a side panel (left).
fn desk(rng: &mut ChaCha8Rng) -> Shape {
    let w = r32(rng, 1.2, 1.5);
    let wd = wood(rng);
    let hw = w / 2.0;
    let parts = vec![
        bx(-hw, hw, 0.02, 0.67, 0.72, 0.76, Mat::Wood(wd)),
        bx(hw - 0.42, hw - 0.02, 0.04, 0.64, 0.0, 0.72, drawers(wd)),
        bx(-hw + 0.02, -hw + 0.07, 0.04, 0.64, 0.0, 0.72, Mat::Wood(wd)),
    ];
    Shape::plain(ObjectKind::Desk, parts)
}

/// Dark wood, green cloth, five balls.
fn pool_table() -> Shape {
    use Colour::*;
    let wd = Mat::Wood(rgb(DarkBrown));
    let cloth = Mat::Solid(rgb(DarkGreen).map(|v| v * 1.3));
    let mut parts = vec![
        bx(-1.1, 1.1, -0.6, 0.6, 0.65, 0.82, wd),
        bx(-0.98, 0.98, -0.48, 0.48, 0.82, 0.83, cloth),
    ];
    legs(&mut parts, 0.98, 0.48, 0.65, wd);
    for (k, c) in [White, Red, Yellow, Blue, Black].iter().enumerate() {
        let a = -0.5 + 0.22 * k as f32;
        parts.push(sph(a, 0.1 * ((k % 3) as f32 - 1.0), 0.86, 0.03, solid(*c)));
    }
    Shape::plain(ObjectKind::PoolTable, parts)
}

/// Monitor, stand and keyboard, standing on a desk top (0.76 m) in the desk's frame.
fn computer() -> Shape {
    let (black, keys) = (solid(Colour::Black), solid(Colour::DarkGrey));
    let parts = vec![
        bx(-0.3, 0.3, 0.22, 0.25, 0.9, 1.26, SCREEN),
        bx(-0.03, 0.03, 0.19, 0.22, 0.76, 0.9, black),
        bx(-0.1, 0.1, 0.14, 0.3, 0.76, 0.78, black),
        bx(-0.22, 0.22, 0.38, 0.53, 0.76, 0.785, keys),
    ];
    Shape::plain(ObjectKind::Computer, parts)
}

// Living room.

/// A screen on a stand on a low cabinet.
fn tv(rng: &mut ChaCha8Rng) -> Shape {
    let w = r32(rng, 1.2, 1.6);
    let cabinet = if rng.random_bool(0.5) {
        Mat::Wood(rgb(Colour::DarkBrown))
    } else {
        solid(Colour::DarkGrey)
    };
    let sw = w - 0.12;
    let top = 0.6 + sw * 0.57;
    let parts = vec![
        upright(w, 0.45, 0.5, cabinet),
        bx(-0.06, 0.06, 0.14, 0.24, 0.5, 0.6, solid(Colour::Black)),
        bx(-sw / 2.0, sw / 2.0, 0.16, 0.22, 0.6, top, SCREEN),
    ];
    Shape::plain(ObjectKind::Tv, parts)
}

/// A fire surround with a wooden mantel shelf.
fn fireplace(rng: &mut ChaCha8Rng) -> Shape {
    use Colour::*;
    let w = r32(rng, 1.3, 1.6);
    let h = r32(rng, 1.05, 1.25);
    let c = rgb(pick(rng, &[Terracotta, Grey, White, Red]));
    let (fire, mantel) = (Mat::Fire { c, front: FRONT }, Mat::Wood(rgb(DarkBrown)));
    let hw = w / 2.0;
    let parts = vec![
        bx(-hw, hw, 0.0, 0.42, 0.0, h, fire),
        bx(-hw - 0.08, hw + 0.08, 0.0, 0.5, h, h + 0.07, mantel),
    ];
    Shape::plain(ObjectKind::Fireplace, parts)
}

/// An upright piano: body, keybed and keys, cheeks, legs, music sheet.
fn piano() -> Shape {
    let b = solid(Colour::Black);
    let parts = vec![
        bx(-0.74, 0.74, 0.02, 0.6, 0.0, 1.25, b),
        bx(-0.68, 0.68, 0.6, 0.84, 0.6, 0.7, b),
        bx(-0.66, 0.66, 0.6, 0.83, 0.7, 0.75, Mat::Keys),
        bx(-0.74, -0.68, 0.6, 0.86, 0.6, 0.84, b),
        bx(0.68, 0.74, 0.6, 0.86, 0.6, 0.84, b),
        bx(-0.72, -0.66, 0.78, 0.84, 0.0, 0.6, b),
        bx(0.66, 0.72, 0.78, 0.84, 0.0, 0.6, b),
        bx(-0.3, 0.3, 0.58, 0.6, 0.85, 1.15, solid(Colour::White)),
    ];
    Shape::plain(ObjectKind::Piano, parts)
}

/// Base, pole and a glowing shade.
fn floor_lamp() -> Shape {
    let parts = vec![
        cyl(0.0, 0.25, 0.16, 0.0, 0.03, solid(Colour::Black)),
        cyl(0.0, 0.25, 0.018, 0.03, 1.42, solid(Colour::Gold)),
        cyl(0.0, 0.25, 0.22, 1.4, 1.7, Mat::Glow(rgb(Colour::Cream))),
    ];
    Shape::plain(ObjectKind::FloorLamp, parts)
}

/// A flat rug, centred on the frame, with a border in a contrasting colour.
fn rug(rng: &mut ChaCha8Rng) -> Shape {
    use Colour::*;
    let w = r32(rng, 1.6, 2.6);
    let d = r32(rng, 1.2, 1.8);
    let c = pick(rng, FABRIC_COLOURS);
    let borders: Vec<Colour> = [Cream, Gold, Navy, White, Black]
        .into_iter()
        .filter(|k| k.distance(c) > 0.3)
        .collect();
    let c2 = borders.choose(rng).copied().unwrap_or(Cream);
    let mat = Mat::Rug {
        c1: rgb(c),
        c2: rgb(c2),
    };
    let parts = vec![bx(-w / 2.0, w / 2.0, -d / 2.0, d / 2.0, 0.0, 0.012, mat)];
    Shape::coloured(ObjectKind::Rug, c, parts)
}

/// A bush (three leafy balls on a pot) or a small tree (tall pot, trunk, crown).
fn plant(rng: &mut ChaCha8Rng) -> Shape {
    use Colour::*;
    let pot = solid(pick(rng, &[Terracotta, White, Grey, Blue]));
    let leaf = Mat::Leaf(rgb(if rng.random_bool(0.5) {
        Green
    } else {
        DarkGreen
    }));
    let parts = if rng.random_bool(0.5) {
        vec![
            cyl(0.0, 0.34, 0.17, 0.0, 0.36, pot),
            sph(0.0, 0.34, 0.75, 0.32, leaf),
            sph(0.12, 0.38, 1.0, 0.22, leaf),
            sph(-0.12, 0.3, 0.97, 0.2, leaf),
        ]
    } else {
        vec![
            cyl(0.0, 0.34, 0.2, 0.0, 0.45, pot),
            cyl(0.0, 0.34, 0.03, 0.45, 1.2, Mat::Wood(rgb(Brown))),
            sph(0.0, 0.34, 1.45, 0.33, leaf),
            sph(0.1, 0.36, 1.2, 0.22, leaf),
        ]
    };
    Shape::plain(ObjectKind::Plant, parts)
}

// Kitchen and laundry.

/// A cooker with an extractor hood and its duct up to the ceiling.
fn stove(rng: &mut ChaCha8Rng, room_h: f32) -> Shape {
    use Colour::*;
    let c = rgb(pick(rng, &[Silver, White, Black]));
    let hood = (room_h - 0.55).max(1.6);
    let (cooker, steel) = (Mat::Stove { c, front: FRONT }, solid(Silver));
    let parts = vec![
        bx(-0.3, 0.3, 0.0, 0.62, 0.0, 0.9, cooker),
        bx(-0.35, 0.35, 0.0, 0.5, hood, hood + 0.15, steel),
        bx(-0.12, 0.12, 0.0, 0.25, hood + 0.15, room_h, steel),
    ];
    Shape::plain(ObjectKind::Stove, parts)
}

fn fridge(rng: &mut ChaCha8Rng, room_h: f32) -> Shape {
    use Colour::*;
    let c = pick(rng, &[White, Silver, Black, Silver]);
    let (w, h) = tall_size(rng, (0.72, 0.9), (1.75, 1.95), room_h);
    let mat = Mat::Fridge {
        c: rgb(c),
        front: FRONT,
    };
    Shape::coloured(ObjectKind::Fridge, c, vec![upright(w, 0.72, h, mat)])
}

fn washing_machine(rng: &mut ChaCha8Rng) -> Shape {
    let c = rgb(if rng.random_bool(0.7) {
        Colour::White
    } else {
        Colour::Silver
    });
    let washer = Mat::Washer { c, front: FRONT };
    let parts = vec![bx(-0.3, 0.3, 0.02, 0.62, 0.0, 0.86, washer)];
    Shape::plain(ObjectKind::WashingMachine, parts)
}

/// A kitchen counter of length `w` with base and wall cabinets and a sink.
pub fn counter_shape(rng: &mut ChaCha8Rng, w: f32, room_h: f32) -> Shape {
    use Colour::*;
    let cabinets = [White, Navy, DarkGreen, Tan, Grey, Brown, Cream];
    let cab = rgb(pick(rng, &cabinets));
    let top = solid(pick(rng, &[Black, White, Grey, Beige]));
    let hw = w / 2.0;
    let mut parts = vec![
        bx(-hw, hw, 0.0, 0.6, 0.08, 0.88, drawers(cab)),
        bx(-hw, hw, 0.0, 0.56, 0.0, 0.08, solid(DarkGrey)),
        bx(-hw, hw, 0.0, 0.63, 0.88, 0.92, top),
    ];
    // The sink somewhere along it, with a tap.
    let s = r32(rng, -hw + 0.4, (hw - 0.4).max(-hw + 0.41));
    let steel = solid(Silver);
    parts.push(bx(s - 0.25, s + 0.25, 0.15, 0.5, 0.92, 0.925, solid(Grey)));
    parts.push(cyl(s, 0.08, 0.02, 0.92, 1.2, steel));
    parts.push(bx(s - 0.015, s + 0.015, 0.08, 0.25, 1.17, 1.2, steel));
    // Wall cabinets where the ceiling leaves room.
    let top_cab = (room_h - 0.2).min(2.2);
    if top_cab > 1.9 {
        parts.push(bx(-hw, hw, 0.0, 0.35, 1.5, top_cab, drawers(cab)));
    }
    Shape::plain(ObjectKind::Counter, parts)
}

// Storage.

fn bookshelf(rng: &mut ChaCha8Rng, room_h: f32) -> Shape {
    let (w, h) = tall_size(rng, (0.8, 1.2), (1.8, 2.0), room_h);
    let books = Mat::Books { front: FRONT };
    Shape::plain(ObjectKind::Bookshelf, vec![upright(w, 0.37, h, books)])
}

fn shelves(rng: &mut ChaCha8Rng, room_h: f32) -> Shape {
    let (w, h) = tall_size(rng, (0.9, 1.2), (1.7, 1.9), room_h);
    let shelves = Mat::Shelves { front: FRONT };
    Shape::plain(ObjectKind::Shelves, vec![upright(w, 0.42, h, shelves)])
}

/// A rail on two brackets with clothes hanging from it, a shelf above with a box on it.
fn clothes_rail(rng: &mut ChaCha8Rng) -> Shape {
    let w = r32(rng, 1.2, 1.9);
    let hw = w / 2.0;
    let steel = solid(Colour::Silver);
    let clothes = Mat::Clothes { front: FRONT };
    let (shelf, boxed) = (solid(Colour::White), solid(Colour::Tan));
    let parts = vec![
        bx(-hw, hw, 0.28, 0.31, 1.72, 1.75, steel),
        bx(-hw, -hw + 0.03, 0.0, 0.31, 1.72, 1.75, steel),
        bx(hw - 0.03, hw, 0.0, 0.31, 1.72, 1.75, steel),
        bx(-hw + 0.05, hw - 0.05, 0.06, 0.55, 0.95, 1.7, clothes),
        bx(-hw, hw, 0.0, 0.45, 1.9, 1.93, shelf),
        bx(-hw + 0.1, -hw + 0.5, 0.05, 0.4, 1.93, 2.15, boxed),
    ];
    Shape::plain(ObjectKind::ClothesRail, parts)
}

/// A stand with two coats and a hat.
fn coat_rack(rng: &mut ChaCha8Rng) -> Shape {
    use Colour::*;
    let dark = Mat::Wood(rgb(DarkBrown));
    let coat1 = Mat::Fabric(rgb(pick(rng, &[Navy, Red, Tan, Black])));
    let coat2 = Mat::Fabric(rgb(pick(rng, &[Green, Grey, Yellow, Brown])));
    let parts = vec![
        cyl(0.0, 0.3, 0.2, 0.0, 0.03, dark),
        cyl(0.0, 0.3, 0.025, 0.0, 1.8, dark),
        bx(-0.2, 0.0, 0.2, 0.42, 0.85, 1.65, coat1),
        bx(0.0, 0.18, 0.17, 0.4, 1.0, 1.7, coat2),
        sph(0.0, 0.3, 1.82, 0.1, Mat::Fabric(rgb(Black))),
    ];
    Shape::plain(ObjectKind::CoatRack, parts)
}

// Gym.

/// Deck and belt running out from the wall, uprights, console and handrails.
fn treadmill() -> Shape {
    let steel = solid(Colour::Silver);
    let parts = vec![
        bx(-0.4, 0.4, 0.15, 1.85, 0.0, 0.18, solid(Colour::DarkGrey)),
        bx(-0.3, 0.3, 0.25, 1.8, 0.18, 0.19, solid(Colour::Black)),
        cyl(-0.36, 0.3, 0.03, 0.18, 1.25, steel),
        cyl(0.36, 0.3, 0.03, 0.18, 1.25, steel),
        bx(-0.42, 0.42, 0.2, 0.48, 1.15, 1.35, SCREEN),
        bx(-0.42, -0.37, 0.3, 0.85, 1.0, 1.04, steel),
        bx(0.37, 0.42, 0.3, 0.85, 1.0, 1.04, steel),
    ];
    Shape::plain(ObjectKind::Treadmill, parts)
}

fn exercise_ball(rng: &mut ChaCha8Rng) -> Shape {
    use Colour::*;
    let c = pick(rng, &[Blue, Red, Pink, Purple, Green, Orange]);
    let parts = vec![sph(0.0, 0.36, 0.33, 0.33, solid(c))];
    Shape::coloured(ObjectKind::ExerciseBall, c, parts)
}
