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
//! JPEG panoramas, `queries.jsonl` (single descriptions, then optional dialogue and
//! negation queries) and `facts.jsonl` (what each view's panorama draws: the ground truth
//! for calibrating "is X visible here") (`write`), which the `dataset` readers read back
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
    /// Dialogue queries per included view, written after all single descriptions.
    pub dialogues_per_view: usize,
    /// Negation queries per included view, written after the dialogues.
    pub negations_per_view: usize,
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
            dialogues_per_view: 0,
            negations_per_view: 0,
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
    /// Single descriptions written.
    pub queries: usize,
    /// Dialogue queries written.
    pub dialogues: usize,
    /// Negation queries written.
    pub negations: usize,
    /// Lines written to `facts.jsonl`.
    pub facts: usize,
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
    for (flag, n) in [
        ("--queries-per-view", o.queries_per_view),
        ("--dialogues-per-view", o.dialogues_per_view),
        ("--negations-per-view", o.negations_per_view),
    ] {
        if n > 20 {
            return bad(format!("{flag} must be 0..=20, got {n}"));
        }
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
    // Each building with its RNG and its stream number (the conversation queries draw from
    // a second RNG on the same stream, so adding them leaves the single descriptions as
    // they were).
    let mut worlds: Vec<(World, ChaCha8Rng, u64)> = Vec::new();
    if opts.graph_from.is_empty() {
        for i in 0..opts.scans {
            let stream = i as u64 + 1;
            let mut rng = scan_rng(opts.seed, stream);
            let mut w = native_world(&mut rng, opts);
            while worlds.iter().any(|(o, _, _)| o.scan_id == w.scan_id) {
                w.scan_id = scan_id(&mut rng);
            }
            worlds.push((w, rng, stream));
        }
    } else {
        for (i, path) in opts.graph_from.iter().enumerate() {
            let stream = 1_000_000 + i as u64;
            let mut rng = scan_rng(opts.seed, stream);
            let w = graph_world(&mut rng, path)?;
            if worlds.iter().any(|(o, _, _)| o.scan_id == w.scan_id) {
                return Err(SynthError::Options(format!(
                    "--graph-from: scan {} given twice",
                    w.scan_id
                )));
            }
            worlds.push((w, rng, stream));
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
    let (mut dialogues, mut negations, mut facts_jsonl) =
        (String::new(), String::new(), String::new());
    for (world, rng, stream) in &mut worlds {
        let mut conv_rng = scan_rng(opts.seed ^ CONVERSATION_SEED, *stream);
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
        let (mut n_dialogues, mut n_negations, mut n_facts) = (0, 0, 0);
        // Kinds anywhere in the building, for "there is no X" that is true here only.
        let mut building_kinds: Vec<catalog::ObjectKind> =
            world.objects.iter().map(|o| o.kind).collect();
        building_kinds.sort();
        building_kinds.dedup();
        for (i, v) in vis.iter().enumerate() {
            let Some(v) = v else { continue };
            let Some(facts) = describe::facts(world, i, v) else {
                continue;
            };
            let line = facts_line(world, i, v);
            write::json_line(&mut facts_jsonl, &line);
            n_facts += 1;
            for k in 0..opts.dialogues_per_view {
                let turns = describe::dialogue(&mut conv_rng, &facts);
                let line = write::DialogueLine {
                    id: format!("{}_{i:03}_d{k}", world.scan_id),
                    scan: &world.scan_id,
                    view: &world.views[i].id,
                    kind: "dialogue",
                    turns: turns.into_iter().map(|t| t.0).collect(),
                };
                write::json_line(&mut dialogues, &line);
                n_dialogues += 1;
            }
            if opts.negations_per_view > 0 {
                let absent = absent_kinds(world, i, v, &line.visible, &building_kinds);
                for k in 0..opts.negations_per_view {
                    let Some((text, negated)) = describe::negation(&mut conv_rng, &facts, &absent)
                    else {
                        break;
                    };
                    let line = write::NegationLine {
                        id: format!("{}_{i:03}_n{k}", world.scan_id),
                        scan: &world.scan_id,
                        view: &world.views[i].id,
                        kind: "negation",
                        text,
                        negated: negated.name(),
                    };
                    write::json_line(&mut negations, &line);
                    n_negations += 1;
                }
            }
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
            dialogues: n_dialogues,
            negations: n_negations,
            facts: n_facts,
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
    // Single descriptions first, exactly as before conversation queries existed, so
    // evaluations over them keep their ids, texts and order.
    queries.push_str(&dialogues);
    queries.push_str(&negations);
    write::write_file(&out.join("queries.jsonl"), queries.as_bytes())?;
    write::write_file(&out.join("facts.jsonl"), facts_jsonl.as_bytes())?;
    Ok(SynthSummary { scans: summaries })
}

/// Mixed into the seed of the conversation queries' RNG.
const CONVERSATION_SEED: u64 = 0x6469_616c_6f67_7565;

/// The `facts.jsonl` line of view `i` (which has a room), from the describer's visibility.
fn facts_line<'w>(world: &'w World, i: usize, vis: &render::Visibility) -> write::FactsLine<'w> {
    let drawn = describe::drawn(world, i, vis);
    let mut visible: Vec<&'static str> = drawn
        .iter()
        .map(|&o| world.objects[o].kind.mpcat40().1)
        .collect();
    visible.sort_unstable();
    visible.dedup();
    let mut objects: Vec<&'static str> = drawn
        .iter()
        .map(|&o| world.objects[o].kind.name())
        .collect();
    objects.sort_unstable();
    objects.dedup();
    let r = world.views[i].room.unwrap_or(0);
    let room = &world.rooms[r];
    write::FactsLine {
        scan: &world.scan_id,
        view: &world.views[i].id,
        room_type: vlloc_dataset::region_name(room.kind.code()).unwrap_or("other room"),
        region_index: r,
        level: room.level,
        visible,
        objects,
        wall: describe::wall_words(&room.wall),
        floor: describe::floor_words(&room.floor),
    }
}

/// Kinds that may be negated at view `i`: in another room of the building, none in the
/// view's own room (an occluded one would make "there is no X" false), not drawn at all in
/// this view (not even a sliver through a doorway), and not of a category that is visible
/// (so "no X" holds for X's mpcat40 category too). Stairs are left out ("no staircase"
/// next to a stairwell reads oddly).
fn absent_kinds(
    world: &World,
    i: usize,
    vis: &render::Visibility,
    visible: &[&str],
    building: &[catalog::ObjectKind],
) -> Vec<catalog::ObjectKind> {
    building
        .iter()
        .copied()
        .filter(|&k| {
            k != catalog::ObjectKind::Stairs
                && !visible.contains(&k.mpcat40().1)
                && world
                    .objects
                    .iter()
                    .zip(&vis.objects)
                    .all(|(o, &c)| o.kind != k || (c == 0.0 && Some(o.room) != world.views[i].room))
        })
        .collect()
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

    /// Two rooms without a door: a bedroom (camera, a bed in the open, a piano shut inside
    /// a wardrobe, a window decal) and a kitchen next door with a fridge.
    fn hand_built_world() -> World {
        use catalog::{Colour, FloorKind, WallPattern};
        use geom::{Rect, v3};
        use scene::{Decal, DecalLook, FloorStyle, Level, Mat, Object, Prim, Room, WallStyle};
        let room = |x0: f64, x1: f64, kind: RoomType, objects: Vec<usize>| Room {
            rect: Rect::new(x0, 0.0, x1, 4.0),
            z0: 0.0,
            z1: 2.6,
            level: 0,
            kind,
            wall: WallStyle {
                colour: Colour::Blue,
                pattern: WallPattern::Plain,
                colour2: Colour::White,
                scale: 0.3,
            },
            floor: FloorStyle {
                kind: FloorKind::Carpet,
                colour: Colour::Grey,
                colour2: Colour::Grey,
            },
            ceiling: Colour::White,
            trim: Colour::White,
            exterior: [true; 4],
            stairs: None,
            objects,
        };
        let solid = |lo: V3, hi: V3| Prim::Box {
            lo,
            hi,
            mat: Mat::Solid([0.5, 0.4, 0.3]),
        };
        let prims = vec![
            solid(v3(3.5, 1.0, 0.0), v3(4.8, 3.0, 0.6)),   // bed
            solid(v3(0.3, 0.3, 0.0), v3(0.7, 0.7, 0.5)),   // piano, inside the wardrobe
            solid(v3(0.05, 0.05, 0.0), v3(1.2, 1.2, 2.2)), // wardrobe
            solid(v3(6.0, 1.0, 0.0), v3(6.7, 1.7, 1.8)),   // fridge, next door
        ];
        let object = |kind: ObjectKind, room: usize, p: usize| {
            let (lo, hi) = prims[p].bounds();
            Object {
                kind,
                room,
                colour: None,
                lo,
                hi,
                prims: p..p + 1,
                decal: None,
            }
        };
        let window = Object {
            kind: ObjectKind::Window,
            room: 0,
            colour: None,
            lo: v3(2.0, 3.99, 1.0),
            hi: v3(3.0, 4.0, 2.0),
            prims: 0..0,
            decal: Some(Decal {
                wall: 3,
                s0: 2.0,
                s1: 3.0,
                z0: 1.0,
                z1: 2.0,
                look: DecalLook::Window,
            }),
        };
        let objects = vec![
            object(ObjectKind::Bed, 0, 0),
            object(ObjectKind::Piano, 0, 1),
            object(ObjectKind::Wardrobe, 0, 2),
            object(ObjectKind::Fridge, 1, 3),
            window,
        ];
        World {
            scan_id: "HandBuilt01".into(),
            levels: vec![Level {
                z: 0.0,
                rect: Rect::new(0.0, 0.0, 9.0, 4.0),
            }],
            rooms: vec![
                room(0.0, 5.0, RoomType::Bedroom, vec![0, 1, 2, 4]),
                room(5.0, 9.0, RoomType::Kitchen, vec![3]),
            ],
            doors: Vec::new(),
            objects,
            prims,
            views: vec![
                scene::View {
                    id: "0".repeat(32),
                    pose: scene::standard_pose(2.5, 2.0, 1.5),
                    height: Some(1.5),
                    room: Some(0),
                    included: true,
                },
                scene::View {
                    id: "1".repeat(32),
                    pose: scene::standard_pose(7.5, 3.0, 1.5),
                    height: Some(1.5),
                    room: Some(1),
                    included: true,
                },
            ],
            unobstructed: vec![vec![false; 2]; 2],
            visible: vec![vec![false; 2]; 2],
        }
    }

    #[test]
    fn facts_list_exactly_what_the_renderer_drew() {
        let world = hand_built_world();
        let tracer = Tracer::new(&world);
        let (cam, room) = write::camera(&world, 0).unwrap();
        let vis = render::visibility(&tracer, cam, room);
        // The renderer's own word: the piano (shut in the wardrobe) and the fridge (behind
        // a wall without a door) cover nothing; the rest covers a noticeable part.
        assert_eq!(vis.objects[1], 0.0, "piano occluded");
        assert_eq!(vis.objects[3], 0.0, "fridge out of view");
        let line = facts_line(&world, 0, &vis);
        assert_eq!(line.visible, ["bed", "cabinet", "window"]);
        assert_eq!(line.objects, ["bed", "wardrobe", "window"]);
        assert_eq!(
            (line.room_type, line.region_index, line.level),
            ("bedroom", 0, 0)
        );
        assert_eq!(
            (line.wall.as_str(), line.floor.as_str()),
            ("blue walls", "grey carpet")
        );
        // The same at an output resolution: the objects first hit by a 512x256 panorama's
        // rays are exactly the ones listed.
        let mut hit: Vec<&str> = (0..256)
            .flat_map(|v| (0..512).map(move |u| (u, v)))
            .filter_map(|(u, v)| {
                tracer
                    .trace(cam, equirect_dir(u, v, 512, 256), room, 0.0)
                    .object
            })
            .map(|o| world.objects[o as usize].kind.name())
            .collect();
        hit.sort_unstable();
        hit.dedup();
        assert_eq!(hit, line.objects);
        // Absent here and present elsewhere: the fridge only (the piano is in this room).
        let building = [
            ObjectKind::Bed,
            ObjectKind::Piano,
            ObjectKind::Wardrobe,
            ObjectKind::Fridge,
            ObjectKind::Window,
        ];
        assert_eq!(
            absent_kinds(&world, 0, &vis, &line.visible, &building),
            [ObjectKind::Fridge]
        );
        // From the kitchen: the fridge alone; bed, piano, wardrobe and window are absent.
        let (cam, room) = write::camera(&world, 1).unwrap();
        let vis = render::visibility(&tracer, cam, room);
        let line = facts_line(&world, 1, &vis);
        assert_eq!(line.visible, ["appliances"]);
        assert_eq!(line.room_type, "kitchen");
        let mut absent = absent_kinds(&world, 1, &vis, &line.visible, &building);
        absent.sort();
        assert_eq!(absent.len(), 4);
    }

    /// Does `text` name kind `k` (any of its names or its plural)?
    fn names_kind(text: &[String], k: ObjectKind) -> bool {
        k.names().iter().chain([&k.plural()]).any(|n| says(text, n))
    }

    /// Worlds of a few seeds with each described view's facts, drawn kinds and facts line.
    fn described_views(
        seeds: std::ops::Range<u64>,
        mut each: impl FnMut(&World, usize, &describe::Facts, &render::Visibility),
    ) {
        for seed in seeds {
            let mut rng = scan_rng(seed, 1);
            let mut world = native_world(&mut rng, &SynthOptions::default());
            world.visible = links::visible_matrix(&world, &Tracer::new(&world));
            let tracer = Tracer::new(&world);
            for i in 0..world.views.len() {
                let Some((cam, room)) = write::camera(&world, i) else {
                    continue;
                };
                let vis = render::visibility(&tracer, cam, room);
                if let Some(f) = describe::facts(&world, i, &vis) {
                    each(&world, i, &f, &vis);
                }
            }
        }
    }

    #[test]
    fn dialogue_turns_name_visible_things_each_adding_a_new_one() {
        use describe::Mention;
        let mut rng = scan_rng(99, 1);
        let (mut checked, mut lengths) = (0, [0usize; 5]);
        described_views(0..2, |world, i, f, vis| {
            let drawn: Vec<ObjectKind> = describe::drawn(world, i, vis)
                .iter()
                .map(|&o| world.objects[o].kind)
                .collect();
            for _ in 0..4 {
                let turns = describe::dialogue(&mut rng, f);
                assert!((2..=4).contains(&turns.len()), "{turns:?}");
                lengths[turns.len()] += 1;
                // A short, general opener: the room or one object.
                assert_eq!(turns[0].1.len(), 1, "{turns:?}");
                assert!(
                    matches!(turns[0].1[0], Mention::Room(_) | Mention::Object(_)),
                    "{turns:?}"
                );
                let mut before: Vec<Mention> = Vec::new();
                for (text, named) in &turns {
                    let w = words(&text.replace("TV room", "media room"));
                    assert!(!named.is_empty(), "{text}");
                    for m in named {
                        assert!(!before.contains(m), "{m:?} again in {text:?}: {turns:?}");
                        // What a turn says it names is in its words, and was drawn.
                        let ok = match *m {
                            Mention::Room(r) => {
                                r == f.room
                                    && (r.names().iter().any(|n| says(&w, n))
                                        || r == RoomType::Stairs && says(&w, "stairs"))
                            }
                            Mention::Object(k) => drawn.contains(&k) && names_kind(&w, k),
                            Mention::Walls => says(&w, "walls") || says(&w, "wallpaper"),
                            Mention::Floor => says(&w, "floor") || says(&w, "floorboards"),
                            Mention::Doorway(r, n) => {
                                f.neighbours[n].0 == r && (says(&w, "door") || says(&w, "doorway"))
                            }
                        };
                        assert!(ok, "{m:?} in {text:?}");
                    }
                    // No object is named that the view does not draw: with the names of
                    // drawn objects and seen rooms taken out ("a coffee table" is no
                    // table, "a toilet" may be the room), no object name is left.
                    let mut rest = format!(" {} ", w.join(" "));
                    let mut seen_names: Vec<String> = drawn
                        .iter()
                        .flat_map(|k| k.names().iter().copied().chain([k.plural()]))
                        .chain(f.room.names().iter().copied())
                        .chain(
                            f.neighbours
                                .iter()
                                .flat_map(|n| n.0.names().iter().copied()),
                        )
                        .map(|n| format!(" {} ", words(n).join(" ")))
                        .collect();
                    seen_names.sort_by_key(|n| std::cmp::Reverse(n.len()));
                    for n in &seen_names {
                        rest = rest.replace(n.as_str(), " ");
                    }
                    let rest = words(&rest);
                    for k in world.objects.iter().map(|o| o.kind) {
                        assert!(
                            k == ObjectKind::Stairs || !names_kind(&rest, k),
                            "{k:?} in {text:?}"
                        );
                    }
                    before.extend(named);
                }
                checked += 1;
            }
        });
        assert!(checked > 100, "{checked}");
        assert!(
            lengths[2] > 0 && lengths[3] > 0 && lengths[4] > 0,
            "{lengths:?}"
        );
    }

    #[test]
    fn negations_name_a_kind_absent_here_and_present_elsewhere() {
        let mut rng = scan_rng(98, 1);
        let mut phrasings = [0usize; 3];
        let mut checked = 0;
        described_views(0..2, |world, i, f, vis| {
            let line = facts_line(world, i, vis);
            let mut building: Vec<ObjectKind> = world.objects.iter().map(|o| o.kind).collect();
            building.sort();
            building.dedup();
            let absent = absent_kinds(world, i, vis, &line.visible, &building);
            for _ in 0..3 {
                let Some((text, k)) = describe::negation(&mut rng, f, &absent) else {
                    assert!(absent.is_empty());
                    return;
                };
                let here = world.views[i].room;
                assert!(
                    world
                        .objects
                        .iter()
                        .any(|o| o.kind == k && Some(o.room) != here)
                );
                assert!(
                    !world
                        .objects
                        .iter()
                        .any(|o| o.kind == k && Some(o.room) == here)
                );
                assert!(!line.objects.contains(&k.name()), "{k:?} drawn: {text}");
                assert!(!line.visible.contains(&k.mpcat40().1), "{k:?}: {text}");
                let name = k.name();
                let forms = [
                    format!("There is no {name}."),
                    format!("I can't see {} {name}.", describe::article(name)),
                    format!("No {name} here."),
                ];
                let form = forms.iter().position(|p| text.ends_with(p.as_str()));
                let Some(form) = form else { panic!("{text}") };
                phrasings[form] += 1;
                // The description before it does not name the negated kind.
                let head = &text[..text.len() - forms[form].len()];
                assert!(!names_kind(&words(head), k), "{text}");
                checked += 1;
            }
        });
        assert!(checked > 100, "{checked}");
        assert!(phrasings.iter().all(|&n| n > 0), "{phrasings:?}");
    }

    /// Every file under `dir`, by relative path, with its bytes.
    fn tree(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
        let mut out = Vec::new();
        let mut stack = vec![dir.to_path_buf()];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(&d).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    stack.push(p);
                } else {
                    out.push((
                        p.strip_prefix(dir).unwrap().to_path_buf(),
                        std::fs::read(&p).unwrap(),
                    ));
                }
            }
        }
        out.sort();
        out
    }

    #[test]
    fn conversation_queries_and_facts_are_deterministic_and_leave_single_queries_alone() {
        let tmp = tempfile::tempdir().unwrap();
        let opts = SynthOptions {
            scans: 2,
            seed: 3,
            width: 32,
            rooms: Some(4),
            levels: Some(1),
            dialogues_per_view: 2,
            negations_per_view: 1,
            ..SynthOptions::default()
        };
        let (a, b, plain) = (
            tmp.path().join("a"),
            tmp.path().join("b"),
            tmp.path().join("p"),
        );
        let sa = generate(&opts, &a).unwrap();
        generate(&opts, &b).unwrap();
        assert_eq!(tree(&a), tree(&b), "same seed, same bytes");
        let sp = generate(
            &SynthOptions {
                dialogues_per_view: 0,
                negations_per_view: 0,
                ..opts.clone()
            },
            &plain,
        )
        .unwrap();
        // Without the new kinds the file is what it was; with them, it only grows at the end.
        let q = std::fs::read_to_string(a.join("queries.jsonl")).unwrap();
        let qp = std::fs::read_to_string(plain.join("queries.jsonl")).unwrap();
        assert!(q.starts_with(&qp) && q.len() > qp.len());
        assert!(
            !qp.contains("\"kind\""),
            "single lines are written as before"
        );
        assert_eq!(
            std::fs::read(a.join("facts.jsonl")).unwrap(),
            std::fs::read(plain.join("facts.jsonl")).unwrap()
        );
        // Read back by the dataset readers: every kind, one facts line per described view.
        use vlloc_dataset::queries::{QueryKind, read_queries};
        let queries = read_queries(&a.join("queries.jsonl")).unwrap();
        let facts = vlloc_dataset::facts::read_facts(&a.join("facts.jsonl")).unwrap();
        let count = |k: QueryKind| queries.iter().filter(|q| q.kind == k).count();
        let described: usize = sp.scans.iter().map(|s| s.facts).sum();
        assert_eq!(facts.len(), described);
        assert_eq!(count(QueryKind::Single), 2 * described);
        assert_eq!(count(QueryKind::Dialogue), 2 * described);
        let negations: usize = sa.scans.iter().map(|s| s.negations).sum();
        assert!(negations > described / 2, "{negations} of {described}");
        assert_eq!(count(QueryKind::Negation), negations);
        for q in &queries {
            let f = facts
                .iter()
                .find(|f| f.scan == q.scan && f.view == q.view)
                .unwrap();
            if let Some(n) = &q.negated {
                assert!(!f.objects.contains(n), "{q:?}");
            }
        }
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
