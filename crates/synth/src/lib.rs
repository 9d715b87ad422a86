//! Synthetic buildings in the Matterport3D layout (`vlloc synth`): the data every end-to-end
//! test, the demo, the benchmarks and the demo-CLIP finetuning stand on.
//!
//! A building is planned (`plan`: hallway, rooms on both sides, big rooms at the ends,
//! optionally a second storey over a stairwell; or, with `--graph-from`, rooms cut around a
//! real building's views by `graph_from`), styled and furnished by type (`furnish`:
//! wall colours and patterns, floors, beds, toilets, sofas, pictures, mirrors, windows...;
//! the parts of each kind of furniture are built in `shapes`), given cameras and a
//! navigation graph (`links`), rendered by ray casting (`render`:
//! equirectangular or skybox, doorways show the next room, mirrors reflect), described from
//! what each camera actually sees (`describe`) and written as connectivity JSON, `.house`,
//! JPEG panoramas and `queries.jsonl` (`write`), which the `dataset` readers read back
//! like real data.
//!
//! Everything is drawn from one ChaCha8 stream per scan (scan `i` of seed `s` is the same
//! whatever `--scans` says), no hash-map order reaches the output, and rendering is a pure
//! function per pixel, so two runs with the same options write byte-identical files.

mod catalog;
mod describe;
mod furnish;
mod geom;
mod graph_from;
mod links;
mod plan;
mod render;
mod scene;
mod shapes;
mod write;

/// The renderer's 3-D vector.
pub use geom::V3;
/// The direction each pixel of a rendered panorama shows (equirect `u, v` of `w x h`;
/// skybox `face, i, j` of `n x n`): the indexer's projection must agree with these.
pub use render::{equirect_dir, skybox_dir};

use std::path::{Path, PathBuf};

use rand::seq::IndexedRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use graph_from::RealView;
use render::Tracer;
use scene::{View, World};
use vlloc_dataset::DatasetError;
use vlloc_dataset::connectivity::read_connectivity;
use write::Images;

/// Panorama image layout.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum PanoFormat {
    /// One 2:1 equirectangular JPEG per view (`matterport_stitched_images/<view>.jpg`).
    #[default]
    Equirect,
    /// Six square faces per view (`matterport_skybox_images/<view>_skybox<k>_sami.jpg`).
    Skybox,
}

/// What to generate.
#[derive(Clone, Debug)]
pub struct SynthOptions {
    /// Number of synthetic buildings (ignored with `graph_from`: one per file).
    pub scans: usize,
    /// Seed of everything.
    pub seed: u64,
    /// Real connectivity files whose views and graphs to reuse, one building each.
    pub graph_from: Vec<PathBuf>,
    /// Panorama layout.
    pub format: PanoFormat,
    /// Equirect width in pixels (height is half).
    pub width: u32,
    /// Skybox face size; `None` = `width / 2`.
    pub face_size: Option<u32>,
    /// Rooms per building; `None` = random 8..=16.
    pub rooms: Option<usize>,
    /// Levels per building (1 or 2); `None` = random, two for larger houses half the time.
    pub levels: Option<usize>,
    /// Descriptions per included view.
    pub queries_per_view: usize,
    /// JPEG quality, 1..=100.
    pub jpeg_quality: u8,
    /// Write into a non-empty output directory.
    pub force: bool,
}

impl Default for SynthOptions {
    fn default() -> Self {
        SynthOptions {
            scans: 1,
            seed: 0,
            graph_from: Vec::new(),
            format: PanoFormat::Equirect,
            width: 1024,
            face_size: None,
            rooms: None,
            levels: None,
            queries_per_view: 2,
            jpeg_quality: 90,
            force: false,
        }
    }
}

/// What was generated, per building.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ScanSummary {
    /// Scan id.
    pub id: String,
    /// Views (connectivity records).
    pub views: usize,
    /// Of which included in the graph.
    pub included: usize,
    /// Navigable undirected edges.
    pub edges: usize,
    /// Rooms (regions).
    pub rooms: usize,
    /// Levels.
    pub levels: usize,
    /// Objects (furniture and wall decorations).
    pub objects: usize,
    /// Image files written.
    pub images: usize,
    /// Descriptions written.
    pub queries: usize,
}

/// Summary of a `generate` run.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SynthSummary {
    /// One entry per building, in `scans.txt` order.
    pub scans: Vec<ScanSummary>,
}

/// Why generation failed.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    /// A file or directory could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The path involved.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A `--graph-from` input could not be read or parsed.
    #[error("--graph-from: {0}")]
    Input(#[from] DatasetError),
    /// The output directory is not usable.
    #[error("{}: {problem}", path.display())]
    Output {
        /// The output directory.
        path: PathBuf,
        /// What is wrong with it.
        problem: String,
    },
    /// Options out of range.
    #[error("{0}")]
    Options(String),
    /// JPEG encoding failed.
    #[error("{}: cannot encode image: {source}", path.display())]
    Image {
        /// The image being written.
        path: PathBuf,
        /// The encoder's error.
        source: image::ImageError,
    },
}

/// The RNG of building `index` (its own stream, so buildings do not depend on each other).
fn scan_rng(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream);
    rng
}

/// An 11-character alphanumeric scan id.
fn scan_id(rng: &mut ChaCha8Rng) -> String {
    const ALPHABET: &[u8] = b"0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz";
    (0..11)
        .map(|_| *ALPHABET.choose(rng).unwrap_or(&b'x') as char)
        .collect()
}

fn check_options(o: &SynthOptions) -> Result<(), SynthError> {
    let bad = |m: String| Err(SynthError::Options(m));
    if o.graph_from.is_empty() && !(1..=1000).contains(&o.scans) {
        return bad(format!("--scans must be 1..=1000, got {}", o.scans));
    }
    if !(16..=8192).contains(&o.width) || !o.width.is_multiple_of(2) {
        return bad(format!(
            "--width must be an even number of pixels in 16..=8192, got {}",
            o.width
        ));
    }
    if let Some(f) = o.face_size
        && !(8..=4096).contains(&f)
    {
        return bad(format!("--face-size must be 8..=4096 pixels, got {f}"));
    }
    if let Some(r) = o.rooms
        && !(1..=60).contains(&r)
    {
        return bad(format!("--rooms must be 1..=60, got {r}"));
    }
    if let Some(l) = o.levels
        && !(1..=2).contains(&l)
    {
        return bad(format!("--levels must be 1 or 2, got {l}"));
    }
    if o.queries_per_view > 20 {
        return bad(format!(
            "--queries-per-view must be 0..=20, got {}",
            o.queries_per_view
        ));
    }
    if !(1..=100).contains(&o.jpeg_quality) {
        return bad(format!("--quality must be 1..=100, got {}", o.jpeg_quality));
    }
    Ok(())
}

/// Make sure `out` is a directory we may write into.
fn prepare_out(out: &Path, force: bool) -> Result<(), SynthError> {
    let problem = |p: &str| SynthError::Output {
        path: out.to_path_buf(),
        problem: p.to_string(),
    };
    match std::fs::metadata(out) {
        Ok(m) if !m.is_dir() => return Err(problem("exists and is not a directory")),
        Ok(_) => {
            let mut entries = std::fs::read_dir(out).map_err(|source| SynthError::Io {
                path: out.to_path_buf(),
                source,
            })?;
            if !force && entries.next().is_some() {
                return Err(problem(
                    "is not empty (pass --force to write into it anyway)",
                ));
            }
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(source) => {
            return Err(SynthError::Io {
                path: out.to_path_buf(),
                source,
            });
        }
    }
    write::mkdir(out)
}

/// Generate the dataset described by `opts` into `out`.
pub fn generate(opts: &SynthOptions, out: &Path) -> Result<SynthSummary, SynthError> {
    check_options(opts)?;
    // Read inputs before touching the output, so a bad input leaves nothing behind.
    let mut worlds: Vec<(World, ChaCha8Rng)> = Vec::new();
    if opts.graph_from.is_empty() {
        for i in 0..opts.scans {
            let mut rng = scan_rng(opts.seed, i as u64 + 1);
            let mut w = native_world(&mut rng, opts);
            while worlds.iter().any(|(o, _)| o.scan_id == w.scan_id) {
                w.scan_id = scan_id(&mut rng);
            }
            worlds.push((w, rng));
        }
    } else {
        for (i, path) in opts.graph_from.iter().enumerate() {
            let mut rng = scan_rng(opts.seed, 1_000_000 + i as u64);
            let w = graph_world(&mut rng, path)?;
            if worlds.iter().any(|(o, _)| o.scan_id == w.scan_id) {
                return Err(SynthError::Options(format!(
                    "--graph-from: scan {} given twice",
                    w.scan_id
                )));
            }
            worlds.push((w, rng));
        }
    }
    prepare_out(out, opts.force)?;
    let images = match opts.format {
        PanoFormat::Equirect => Images::Equirect { width: opts.width },
        PanoFormat::Skybox => Images::Skybox {
            face: opts.face_size.unwrap_or(opts.width / 2),
        },
    };
    let mut summaries = Vec::new();
    let mut queries = String::new();
    for (world, rng) in &mut worlds {
        if world.visible.is_empty() {
            let visible = links::visible_matrix(world, &Tracer::new(world));
            world.visible = visible;
        }
        let world = &*world;
        let tracer = Tracer::new(world);
        write::write_metadata(out, world)?;
        let n_images = write::write_panoramas(out, world, &tracer, images, opts.jpeg_quality)?;
        // What each camera sees, at a fixed resolution so descriptions do not depend on
        // --width or --format.
        let vis: Vec<Option<render::Visibility>> = (0..world.views.len())
            .into_par_iter()
            .map(|i| {
                let (cam, room) = write::camera(world, i)?;
                world.views[i]
                    .included
                    .then(|| render::visibility(&tracer, cam, room))
            })
            .collect();
        let mut n_queries = 0;
        for (i, v) in vis.iter().enumerate() {
            let Some(v) = v else { continue };
            let Some(facts) = describe::facts(world, i, v) else {
                continue;
            };
            let mut seen: Vec<String> = Vec::new();
            for k in 0..opts.queries_per_view {
                let mut text = describe::describe(rng, &facts);
                for _ in 0..5 {
                    if !seen.contains(&text) {
                        break;
                    }
                    text = describe::describe(rng, &facts);
                }
                seen.push(text.clone());
                let line = write::QueryLine {
                    id: format!("{}_{i:03}_{k}", world.scan_id),
                    scan: &world.scan_id,
                    view: &world.views[i].id,
                    text,
                };
                queries.push_str(&serde_json::to_string(&line).unwrap_or_default());
                queries.push('\n');
                n_queries += 1;
            }
        }
        let n = world.views.len();
        let edges = (0..n)
            .map(|i| {
                (i + 1..n)
                    .filter(|&j| {
                        world.views[i].included
                            && world.views[j].included
                            && world.unobstructed[i][j]
                    })
                    .count()
            })
            .sum();
        summaries.push(ScanSummary {
            id: world.scan_id.clone(),
            views: n,
            included: world.views.iter().filter(|v| v.included).count(),
            edges,
            rooms: world.rooms.len(),
            levels: world.levels.len(),
            objects: world.objects.len(),
            images: n_images,
            queries: n_queries,
        });
    }
    let mut scans_txt = String::new();
    for s in &summaries {
        scans_txt.push_str(&s.id);
        scans_txt.push('\n');
    }
    write::write_file(
        &out.join("connectivity").join("scans.txt"),
        scans_txt.as_bytes(),
    )?;
    write::write_file(&out.join("queries.jsonl"), queries.as_bytes())?;
    Ok(SynthSummary { scans: summaries })
}

/// A fully synthetic building.
fn native_world(rng: &mut ChaCha8Rng, opts: &SynthOptions) -> World {
    let scan_id = scan_id(rng);
    let rooms = opts.rooms.unwrap_or_else(|| rng.random_range(8..=16));
    let levels = opts.levels.unwrap_or_else(|| {
        if rooms >= 11 || (rooms >= 9 && rng.random_bool(0.5)) {
            2
        } else {
            1
        }
    });
    let ceiling = rng.random_range(2.5..2.8);
    let mut layout = plan::native_layout(rng, rooms, levels, ceiling);
    let mut objects = Vec::new();
    let mut prims = Vec::new();
    furnish::furnish(
        rng,
        &mut layout.rooms,
        &layout.doors,
        &mut objects,
        &mut prims,
        &[],
    );
    let mut world = World {
        scan_id,
        levels: layout.levels,
        rooms: layout.rooms,
        doors: layout.doors,
        objects,
        prims,
        views: Vec::new(),
        unobstructed: Vec::new(),
        visible: Vec::new(),
    };
    links::place_views(rng, &mut world);
    links::link_views(&mut world);
    world
}

/// Scan id from a `<scan>_connectivity.json` file name, when it is a Matterport-style id.
fn id_from_path(path: &Path) -> Option<String> {
    let name = path.file_name()?.to_str()?;
    let id = name.strip_suffix("_connectivity.json")?;
    (id.len() == 11 && id.chars().all(|c| c.is_ascii_alphanumeric())).then(|| id.to_string())
}

/// Synthetic rooms around a real building's views; views and graph are kept exactly.
fn graph_world(rng: &mut ChaCha8Rng, path: &Path) -> Result<World, SynthError> {
    let records = read_connectivity(path)?;
    let generated = scan_id(rng);
    let scan_id = id_from_path(path).unwrap_or(generated);
    let real: Vec<RealView> = records
        .iter()
        .map(|r| RealView {
            pos: r.position(),
            included: r.included,
            height: r.height,
        })
        .collect();
    let unobstructed: Vec<Vec<bool>> = records.iter().map(|r| r.unobstructed.clone()).collect();
    let ceiling = rng.random_range(2.5..2.8);
    let (mut layout, room_of) = graph_from::graph_layout(rng, &real, &unobstructed, ceiling);
    let mut fixed: Vec<Vec<(f64, f64)>> = vec![Vec::new(); layout.rooms.len()];
    for (i, r) in room_of.iter().enumerate() {
        if let Some(r) = r {
            fixed[*r].push((real[i].pos[0], real[i].pos[1]));
        }
    }
    let mut objects = Vec::new();
    let mut prims = Vec::new();
    furnish::furnish(
        rng,
        &mut layout.rooms,
        &layout.doors,
        &mut objects,
        &mut prims,
        &fixed,
    );
    let views = records
        .iter()
        .zip(&room_of)
        .map(|(r, &room)| View {
            id: r.image_id.clone(),
            pose: r.pose,
            height: r.height,
            room,
            included: r.included,
        })
        .collect();
    Ok(World {
        scan_id,
        levels: layout.levels,
        rooms: layout.rooms,
        doors: layout.doors,
        objects,
        prims,
        views,
        unobstructed,
        visible: records.iter().map(|r| r.visible.clone()).collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use catalog::{ObjectKind, RoomType};

    fn words(text: &str) -> Vec<String> {
        text.to_lowercase()
            .split(|c: char| !c.is_alphanumeric())
            .filter(|w| !w.is_empty())
            .map(String::from)
            .collect()
    }

    /// Does `text` contain `phrase` as whole words?
    fn says(text: &[String], phrase: &str) -> bool {
        let p = words(phrase);
        text.windows(p.len()).any(|w| w == p.as_slice())
    }

    #[test]
    fn descriptions_name_only_what_the_view_shows() {
        let opts = SynthOptions {
            rooms: Some(12),
            levels: Some(2),
            ..SynthOptions::default()
        };
        let rooms: &[(RoomType, &str)] = &[
            (RoomType::Bathroom, "bathroom"),
            (RoomType::Bedroom, "bedroom"),
            (RoomType::Kitchen, "kitchen"),
            (RoomType::Living, "living room"),
            (RoomType::Dining, "dining room"),
            (RoomType::Office, "office"),
            (RoomType::Laundry, "laundry room"),
            (RoomType::Gym, "gym"),
            (RoomType::Library, "library"),
            (RoomType::Stairs, "stairwell"),
        ];
        let things: &[(ObjectKind, &str)] = &[
            (ObjectKind::Bed, "bed"),
            (ObjectKind::Sofa, "sofa"),
            (ObjectKind::Sofa, "couch"),
            (ObjectKind::Fridge, "fridge"),
            (ObjectKind::Stove, "stove"),
            (ObjectKind::Bathtub, "bathtub"),
            (ObjectKind::Piano, "piano"),
            (ObjectKind::Treadmill, "treadmill"),
            (ObjectKind::Fireplace, "fireplace"),
            (ObjectKind::Mirror, "mirror"),
            (ObjectKind::Window, "window"),
            (ObjectKind::Tv, "tv"),
            (ObjectKind::Tv, "television"),
            (ObjectKind::Bookshelf, "bookshelf"),
            (ObjectKind::WashingMachine, "washing machine"),
            (ObjectKind::PoolTable, "pool table"),
            (ObjectKind::Desk, "desk"),
            (ObjectKind::Rug, "rug"),
            (ObjectKind::Clock, "clock"),
        ];
        let mut checked = 0;
        for seed in 0..3 {
            let mut rng = scan_rng(seed, 1);
            let mut world = native_world(&mut rng, &opts);
            let visible = links::visible_matrix(&world, &Tracer::new(&world));
            world.visible = visible;
            let tracer = Tracer::new(&world);
            for i in 0..world.views.len() {
                let Some((cam, room)) = write::camera(&world, i) else {
                    continue;
                };
                let vis = render::visibility(&tracer, cam, room);
                let Some(f) = describe::facts(&world, i, &vis) else {
                    continue;
                };
                let seen: Vec<ObjectKind> = f
                    .objects
                    .iter()
                    .map(|g| g.kind)
                    .chain(f.neighbours.iter().filter_map(|n| n.1))
                    .chain(f.objects.iter().filter_map(|g| g.with.map(|w| w.1)))
                    .collect();
                let near_rooms: Vec<RoomType> = std::iter::once(f.room)
                    .chain(f.neighbours.iter().map(|n| n.0))
                    .collect();
                for _ in 0..6 {
                    let text = describe::describe(&mut rng, &f);
                    // "TV room" names a room, not a TV.
                    let w = words(&text.to_lowercase().replace("tv room", "media room"));
                    for &(k, name) in rooms {
                        assert!(!says(&w, name) || near_rooms.contains(&k), "{name}? {text}");
                    }
                    for &(k, name) in things {
                        assert!(!says(&w, name) || seen.contains(&k), "{name}? {text}");
                    }
                    checked += 1;
                }
            }
        }
        assert!(checked > 300);
    }

    #[test]
    fn every_room_has_its_defining_object_and_every_view_a_room() {
        for seed in 0..6 {
            let mut rng = scan_rng(seed, 1);
            let w = native_world(&mut rng, &SynthOptions::default());
            for (r, room) in w.rooms.iter().enumerate() {
                let kinds: Vec<ObjectKind> =
                    room.objects.iter().map(|&o| w.objects[o].kind).collect();
                let need: &[ObjectKind] = match room.kind {
                    RoomType::Bedroom => &[ObjectKind::Bed],
                    RoomType::Bathroom | RoomType::Toilet => &[ObjectKind::Toilet],
                    RoomType::Kitchen => &[ObjectKind::Stove, ObjectKind::Counter],
                    _ => &[],
                };
                assert!(
                    need.is_empty() || need.iter().any(|k| kinds.contains(k)),
                    "seed {seed} room {r} {:?}: {kinds:?}",
                    room.kind
                );
                assert!(
                    w.views.iter().any(|v| v.room == Some(r)),
                    "seed {seed}: room {r} has no view"
                );
            }
            assert!(
                (20..=90).contains(&w.views.len()),
                "seed {seed}: {} views",
                w.views.len()
            );
        }
    }
}
