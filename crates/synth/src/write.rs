//! Writes a synthetic building in the Matterport3D layout the dataset readers expect
//! (formats.md §1–4): `connectivity/<scan>_connectivity.json` (one JSON line, integral
//! numbers written as integers like the real files), `<scan>/house_segmentations/<scan>.house`
//! (ASCII 1.1 with levels, regions, panoramas, object categories and objects), and the
//! panoramas as JPEG (equirectangular or six skybox faces). Output bytes depend only on the
//! world and the options, never on thread timing.

use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};

use image::ExtendedColorType;
use image::codecs::jpeg::JpegEncoder;
use rayon::prelude::*;
use serde::Serialize;

use super::SynthError;
use super::catalog::ObjectKind;
use super::geom::{clampf, v3};
use super::render::{Tracer, render_equirect, render_face};
use super::scene::World;

/// Image format of the panoramas.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Images {
    /// `matterport_stitched_images/<view>.jpg`, width × width/2.
    Equirect { width: u32 },
    /// `matterport_skybox_images/<view>_skybox<k>_sami.jpg`, face × face.
    Skybox { face: u32 },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SynthError + '_ {
    move |source| SynthError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Create a directory (and parents).
pub fn mkdir(path: &Path) -> Result<(), SynthError> {
    fs::create_dir_all(path).map_err(io_err(path))
}

/// Write a file.
pub fn write_file(path: &Path, bytes: &[u8]) -> Result<(), SynthError> {
    fs::write(path, bytes).map_err(io_err(path))
}

/// A number as JavaScript's `Number.prototype.toString` writes it, which is how the real
/// connectivity files were written: shortest round-trip digits, integers without a point,
/// plain decimals down to 1e-6 (`0.00000479165`), exponents only beyond that.
pub fn js_number(x: f64) -> String {
    if !x.is_finite() {
        return "0".to_string();
    }
    if x == 0.0 {
        return "0".to_string();
    }
    let sci = format!("{:e}", x.abs());
    let (mant, exp) = sci.split_once('e').unwrap_or((&sci, "0"));
    let exp: i32 = exp.parse().unwrap_or(0);
    let digits: String = mant.chars().filter(|c| c.is_ascii_digit()).collect();
    let k = digits.len() as i32;
    // Value = 0.digits * 10^n.
    let n = exp + 1;
    let body = if k <= n && n <= 21 {
        format!("{digits}{}", "0".repeat((n - k) as usize))
    } else if 0 < n && n <= 21 {
        format!("{}.{}", &digits[..n as usize], &digits[n as usize..])
    } else if -6 < n && n <= 0 {
        format!("0.{}{digits}", "0".repeat((-n) as usize))
    } else {
        let e = n - 1;
        let sign = if e < 0 { '-' } else { '+' };
        if k == 1 {
            format!("{digits}e{sign}{}", e.abs())
        } else {
            format!("{}.{}e{sign}{}", &digits[..1], &digits[1..], e.abs())
        }
    };
    if x < 0.0 { format!("-{body}") } else { body }
}

fn bools(out: &mut String, v: &[bool]) {
    out.push('[');
    for (i, b) in v.iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        out.push_str(if *b { "true" } else { "false" });
    }
    out.push(']');
}

/// The connectivity file's bytes: one JSON array on one line, keys in the real order.
pub fn connectivity_json(world: &World) -> Vec<u8> {
    let mut out = String::from("[");
    for (i, v) in world.views.iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        out.push_str("{\"image_id\":");
        out.push_str(&serde_json::to_string(&v.id).unwrap_or_else(|_| "\"\"".into()));
        out.push_str(",\"pose\":[");
        let pose: Vec<String> = v.pose.iter().map(|&x| js_number(x)).collect();
        out.push_str(&pose.join(","));
        out.push_str("],\"included\":");
        out.push_str(if v.included { "true" } else { "false" });
        out.push_str(",\"visible\":");
        bools(&mut out, &world.visible[i]);
        out.push_str(",\"unobstructed\":");
        bools(&mut out, &world.unobstructed[i]);
        if let Some(h) = v.height {
            out.push_str(",\"height\":");
            out.push_str(&js_number(h));
        }
        out.push('}');
    }
    out.push(']');
    out.into_bytes()
}

fn f(x: f64) -> String {
    let s = format!("{x:.6}");
    // Avoid "-0.000000".
    if s.trim_start_matches('-')
        .chars()
        .all(|c| c == '0' || c == '.')
    {
        "0".to_string()
    } else {
        s
    }
}

/// The `.house` file's text.
pub fn house_text(world: &World) -> String {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for r in &world.rooms {
        let (a, b) = ([r.rect.x0, r.rect.y0, r.z0], [r.rect.x1, r.rect.y1, r.z1]);
        for k in 0..3 {
            lo[k] = lo[k].min(a[k]);
            hi[k] = hi[k].max(b[k]);
        }
    }
    if world.rooms.is_empty() {
        lo = [0.0; 3];
        hi = [0.0; 3];
    }
    // Object categories in first-use order.
    let mut cats: Vec<ObjectKind> = Vec::new();
    for o in &world.objects {
        if !cats.contains(&o.kind) {
            cats.push(o.kind);
        }
    }
    let mut s = String::from("ASCII 1.1\n");
    let _ = writeln!(
        s,
        "H  {} -  0 {} 0 0 0 {} {} {} 0 {}  0 0 0 0 0  {} {} {}  {} {} {}  0 0 0 0 0",
        world.scan_id,
        world.views.len(),
        world.objects.len(),
        cats.len(),
        world.rooms.len(),
        world.levels.len(),
        f(lo[0]),
        f(lo[1]),
        f(lo[2]),
        f(hi[0]),
        f(hi[1]),
        f(hi[2])
    );
    for (li, l) in world.levels.iter().enumerate() {
        let rooms: Vec<_> = world.rooms.iter().filter(|r| r.level == li).collect();
        let zhi = rooms.iter().map(|r| r.z1).fold(l.z, f64::max);
        let _ = writeln!(
            s,
            "L  {li}  {}  -  {} {} {}  {} {} {}  {} {} {}  0 0 0 0 0",
            rooms.len(),
            f(l.rect.cx()),
            f(l.rect.cy()),
            f(l.z),
            f(l.rect.x0),
            f(l.rect.y0),
            f(l.z),
            f(l.rect.x1),
            f(l.rect.y1),
            f(zhi)
        );
    }
    for (ri, r) in world.rooms.iter().enumerate() {
        let _ = writeln!(
            s,
            "R  {ri} {}  0 0  {}  {} {} {}  {} {} {}  {} {} {}  {}  0 0 0 0",
            r.level,
            r.kind.code(),
            f(r.rect.cx()),
            f(r.rect.cy()),
            f(r.z0),
            f(r.rect.x0),
            f(r.rect.y0),
            f(r.z0),
            f(r.rect.x1),
            f(r.rect.y1),
            f(r.z1),
            f(r.z1 - r.z0)
        );
    }
    for (pi, v) in world.views.iter().enumerate() {
        let [x, y, z] = v.pos();
        let region = v.room.map_or(-1, |r| r as i64);
        let _ = writeln!(
            s,
            "P  {}  {pi} {region}  0  {} {} {}  0 0 0 0 0",
            v.id,
            f(x),
            f(y),
            f(z)
        );
    }
    for (ci, k) in cats.iter().enumerate() {
        let (idx, name) = k.mpcat40();
        let _ = writeln!(
            s,
            "C  {ci} {} {} {idx} {name}  0 0 0 0 0",
            ci + 1,
            k.name().replace(' ', "#")
        );
    }
    for (oi, o) in world.objects.iter().enumerate() {
        let c = [
            (o.lo.x + o.hi.x) * 0.5,
            (o.lo.y + o.hi.y) * 0.5,
            (o.lo.z + o.hi.z) * 0.5,
        ];
        let r = [
            (o.hi.x - o.lo.x) * 0.5,
            (o.hi.y - o.lo.y) * 0.5,
            (o.hi.z - o.lo.z) * 0.5,
        ];
        let cat = cats
            .iter()
            .position(|&k| k == o.kind)
            .map_or(-1, |p| p as i64);
        let _ = writeln!(
            s,
            "O  {oi} {} {cat}  {} {} {}  1 0 0  0 1 0  {} {} {}  0 0 0 0 0 0 0 0",
            o.room,
            f(c[0] as f64),
            f(c[1] as f64),
            f(c[2] as f64),
            f(r[0] as f64),
            f(r[1] as f64),
            f(r[2] as f64)
        );
    }
    s
}

fn jpeg(pixels: &[u8], w: u32, h: u32, quality: u8, path: &Path) -> Result<Vec<u8>, SynthError> {
    let mut out = Vec::new();
    JpegEncoder::new_with_quality(&mut out, quality)
        .encode(pixels, w, h, ExtendedColorType::Rgb8)
        .map_err(|source| SynthError::Image {
            path: path.to_path_buf(),
            source,
        })?;
    Ok(out)
}

/// Camera for view `i`: its position, nudged inside its room's box (real poses can sit a
/// hair outside the synthetic room), and the room index.
pub fn camera(world: &World, i: usize) -> Option<(super::geom::V3, usize)> {
    let v = &world.views[i];
    let r = v.room?;
    let room = &world.rooms[r];
    let [x, y, z] = v.pos();
    let x = clampf(x, room.rect.x0 + 0.05, room.rect.x1 - 0.05);
    let y = clampf(y, room.rect.y0 + 0.05, room.rect.y1 - 0.05);
    let z = clampf(z, room.z0 + 0.1, room.z1 - 0.1);
    Some((v3(x as f32, y as f32, z as f32), r))
}

/// Render and write every view's panorama; returns the number of image files written.
pub fn write_panoramas(
    out: &Path,
    world: &World,
    tracer: &Tracer,
    images: Images,
    quality: u8,
) -> Result<usize, SynthError> {
    let scan_dir = out.join(&world.scan_id);
    let dir: PathBuf = match images {
        Images::Equirect { .. } => scan_dir.join("matterport_stitched_images"),
        Images::Skybox { .. } => scan_dir.join("matterport_skybox_images"),
    };
    mkdir(&dir)?;
    let counts: Vec<usize> = (0..world.views.len())
        .into_par_iter()
        .map(|i| -> Result<usize, SynthError> {
            let Some((cam, room)) = camera(world, i) else {
                return Ok(0);
            };
            let id = &world.views[i].id;
            match images {
                Images::Equirect { width } => {
                    let (w, h) = (width as usize, (width / 2) as usize);
                    let px = render_equirect(tracer, cam, room, w, h);
                    let path = dir.join(format!("{id}.jpg"));
                    let bytes = jpeg(&px, w as u32, h as u32, quality, &path)?;
                    write_file(&path, &bytes)?;
                    Ok(1)
                }
                Images::Skybox { face } => {
                    for k in 0..6 {
                        let px = render_face(tracer, cam, room, k, face as usize);
                        let path = dir.join(format!("{id}_skybox{k}_sami.jpg"));
                        let bytes = jpeg(&px, face, face, quality, &path)?;
                        write_file(&path, &bytes)?;
                    }
                    Ok(6)
                }
            }
        })
        .collect::<Result<Vec<usize>, SynthError>>()?;
    Ok(counts.iter().sum())
}

/// Write the connectivity and `.house` files of one building.
pub fn write_metadata(out: &Path, world: &World) -> Result<(), SynthError> {
    let conn = out.join("connectivity");
    mkdir(&conn)?;
    write_file(
        &conn.join(format!("{}_connectivity.json", world.scan_id)),
        &connectivity_json(world),
    )?;
    let seg = out.join(&world.scan_id).join("house_segmentations");
    mkdir(&seg)?;
    write_file(
        &seg.join(format!("{}.house", world.scan_id)),
        house_text(world).as_bytes(),
    )
}

/// One line of `queries.jsonl`.
#[derive(Serialize)]
pub struct QueryLine<'a> {
    pub id: String,
    pub scan: &'a str,
    pub view: &'a str,
    pub text: String,
}

/// A dialogue line of `queries.jsonl`, after every single description.
#[derive(Serialize)]
pub struct DialogueLine<'a> {
    pub id: String,
    pub scan: &'a str,
    pub view: &'a str,
    pub kind: &'static str,
    pub turns: Vec<String>,
}

/// A negation line of `queries.jsonl`, after the dialogues.
#[derive(Serialize)]
pub struct NegationLine<'a> {
    pub id: String,
    pub scan: &'a str,
    pub view: &'a str,
    pub kind: &'static str,
    pub text: String,
    /// The object name said to be absent.
    pub negated: &'static str,
}

/// One line of `facts.jsonl`: what a view shows, for calibration and tests.
#[derive(Serialize)]
pub struct FactsLine<'a> {
    pub scan: &'a str,
    pub view: &'a str,
    pub room_type: &'static str,
    pub region_index: usize,
    pub level: usize,
    /// mpcat40 names of the drawn objects, sorted, no repeats.
    pub visible: Vec<&'static str>,
    /// Object names of the drawn objects, sorted, no repeats.
    pub objects: Vec<&'static str>,
    pub wall: String,
    pub floor: String,
}

/// A JSON line (the structs above cannot fail to serialise).
pub fn json_line(out: &mut String, line: &impl Serialize) {
    out.push_str(&serde_json::to_string(line).unwrap_or_default());
    out.push('\n');
}

#[cfg(test)]
mod tests {
    use super::js_number;

    #[test]
    fn numbers_are_written_like_javascript() {
        for (x, s) in [
            (0.0, "0"),
            (1.0, "1"),
            (-1.0, "-1"),
            (0.5, "0.5"),
            (-2.79247, "-2.79247"),
            (4.79165e-6, "0.00000479165"),
            (1.4252108727703763, "1.4252108727703763"),
            (1e-7, "1e-7"),
            (1.5e-7, "1.5e-7"),
            (123456.0, "123456"),
            (1e21, "1e+21"),
        ] {
            assert_eq!(js_number(x), s);
            assert_eq!(s.parse::<f64>().unwrap(), x);
        }
    }
}
