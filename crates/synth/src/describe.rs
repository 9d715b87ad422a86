//! Text descriptions of what a person standing at a view would say, written to
//! `queries.jsonl`. Every fact comes from the world model filtered by what the renderer
//! reports as visible from that camera ([`Visibility`]): the room type, the walls and floor
//! of the room, the objects of the room that cover a noticeable part of the panorama (with
//! counts, colours, "right next to me" / "across the room" from their distance), and the
//! rooms seen through doorways. Phrasing varies with a seeded RNG: three registers (first
//! person sentences, one descriptive sentence, a terse keyword list), synonyms, order, and
//! partial descriptions that leave out some facts, as real people do. The same facts feed
//! dialogues (turns that each add a detail) and negations ("there is no piano").

use rand::Rng;
use rand::seq::{IndexedRandom, SliceRandom};
use rand_chacha::ChaCha8Rng;

use super::catalog::{Colour, FloorKind, ObjectKind, RoomType, WallPattern};
use super::render::Visibility;
use super::scene::{FloorStyle, WallStyle, World};

/// Fraction of the sphere an object must cover to be mentioned.
const OBJECT_MIN: f32 = 0.0015;
/// Fraction of the sphere a neighbouring room must cover to be mentioned.
const ROOM_MIN: f32 = 0.004;
/// Same for an object seen in a neighbouring room.
const FAR_OBJECT_MIN: f32 = 0.002;

/// The facts a description may use, for one view.
#[derive(Clone, Debug)]
pub struct Facts {
    pub room: RoomType,
    pub wall: WallStyle,
    pub floor: FloorStyle,
    /// Visible object groups in the view's room, most visible first.
    pub objects: Vec<Group>,
    /// Visible neighbouring rooms (type, a salient visible object in it), most visible first.
    pub neighbours: Vec<(RoomType, Option<ObjectKind>)>,
}

/// Visible objects of one kind.
#[derive(Clone, Debug)]
pub struct Group {
    pub kind: ObjectKind,
    pub count: usize,
    /// Colour to mention, when all visible instances share one.
    pub colour: Option<Colour>,
    /// Plan distance (m) from the camera to the nearest instance.
    pub dist: f64,
    pub weight: f32,
    /// Companion phrase ("with a mirror above it"), already checked to be true and visible.
    pub with: Option<(&'static str, ObjectKind)>,
}

/// Gather the facts for view `v`.
pub fn facts(world: &World, v: usize, vis: &Visibility) -> Option<Facts> {
    let view = &world.views[v];
    let r = view.room?;
    let room = &world.rooms[r];
    let [cx, cy, _] = view.pos();
    let seen: Vec<usize> = (0..world.objects.len())
        .filter(|&o| world.objects[o].room == r && vis.objects[o] >= OBJECT_MIN)
        .collect();
    let seen_kind = |k: ObjectKind| seen.iter().any(|&o| world.objects[o].kind == k);
    let mut kinds: Vec<ObjectKind> = seen.iter().map(|&o| world.objects[o].kind).collect();
    kinds.sort();
    kinds.dedup();
    let mut objects: Vec<Group> = Vec::new();
    for k in kinds {
        if k == ObjectKind::Stairs && room.kind == RoomType::Stairs {
            continue;
        }
        let inst: Vec<usize> = seen
            .iter()
            .copied()
            .filter(|&o| world.objects[o].kind == k)
            .collect();
        let colours: Vec<Option<Colour>> = inst.iter().map(|&o| world.objects[o].colour).collect();
        let colour = if k.colour_worth_saying() && colours.iter().all(|c| *c == colours[0]) {
            colours[0]
        } else {
            None
        };
        let dist = inst
            .iter()
            .map(|&o| world.objects[o].plan_dist(cx, cy))
            .fold(f64::INFINITY, f64::min);
        let weight: f32 = inst.iter().map(|&o| vis.objects[o]).sum();
        let with = match k {
            ObjectKind::Sink if seen_kind(ObjectKind::Mirror) && mirror_over_sink(world, &seen) => {
                Some(("with a mirror above it", ObjectKind::Mirror))
            }
            ObjectKind::Desk if seen_kind(ObjectKind::Computer) => {
                Some(("with a computer on it", ObjectKind::Computer))
            }
            ObjectKind::Table if seen_kind(ObjectKind::Chair) => {
                Some(("with chairs around it", ObjectKind::Chair))
            }
            ObjectKind::Sofa if seen_kind(ObjectKind::CoffeeTable) => Some((
                "with a coffee table in front of it",
                ObjectKind::CoffeeTable,
            )),
            _ => None,
        };
        objects.push(Group {
            kind: k,
            count: inst.len(),
            colour,
            dist,
            weight,
            with,
        });
    }
    objects.sort_by(|a, b| b.weight.total_cmp(&a.weight).then(a.kind.cmp(&b.kind)));
    let mut neighbours: Vec<(f32, RoomType, Option<ObjectKind>)> = Vec::new();
    for (nr, &w) in vis.rooms.iter().enumerate() {
        if nr == r || w < ROOM_MIN {
            continue;
        }
        let salient = (0..world.objects.len())
            .filter(|&o| {
                world.objects[o].room == nr
                    && vis.objects[o] >= FAR_OBJECT_MIN
                    && world.objects[o].kind != ObjectKind::Rug
            })
            .max_by(|&a, &b| vis.objects[a].total_cmp(&vis.objects[b]).then(b.cmp(&a)))
            .map(|o| world.objects[o].kind);
        neighbours.push((w, world.rooms[nr].kind, salient));
    }
    neighbours.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    Some(Facts {
        room: room.kind,
        wall: room.wall,
        floor: room.floor,
        objects,
        neighbours: neighbours.into_iter().map(|n| (n.1, n.2)).collect(),
    })
}

/// The objects drawn noticeably in view `v`'s panorama, in id order, by the thresholds the
/// descriptions use: objects of the view's room covering [`OBJECT_MIN`] of the sphere,
/// objects seen through a doorway [`FAR_OBJECT_MIN`]. Occluded parts cover nothing (the
/// coverage is the renderer's first hit per ray), so an object hidden behind another is out.
pub fn drawn(world: &World, v: usize, vis: &Visibility) -> Vec<usize> {
    let Some(r) = world.views[v].room else {
        return Vec::new();
    };
    (0..world.objects.len())
        .filter(|&o| {
            let min = if world.objects[o].room == r {
                OBJECT_MIN
            } else {
                FAR_OBJECT_MIN
            };
            vis.objects[o] >= min
        })
        .collect()
}

/// Is a visible mirror hung right above a visible sink?
fn mirror_over_sink(world: &World, seen: &[usize]) -> bool {
    seen.iter().any(|&m| {
        let mo = &world.objects[m];
        mo.kind == ObjectKind::Mirror
            && seen.iter().any(|&s| {
                let so = &world.objects[s];
                let (mx, my) = (0.5 * (mo.lo.x + mo.hi.x), 0.5 * (mo.lo.y + mo.hi.y));
                so.kind == ObjectKind::Sink
                    && mx >= so.lo.x - 0.05
                    && mx <= so.hi.x + 0.05
                    && my >= so.lo.y - 0.05
                    && my <= so.hi.y + 0.05
                    && mo.lo.z > so.lo.z
            })
    })
}

fn pick<'a>(rng: &mut ChaCha8Rng, xs: &[&'a str]) -> &'a str {
    xs.choose(rng).copied().unwrap_or("")
}

/// "a" or "an" for a following word.
pub fn article(word: &str) -> &'static str {
    let w = word.to_ascii_lowercase();
    let vowel = w.starts_with(['a', 'e', 'i', 'o', 'u']);
    let exception = w.starts_with("uni") || w.starts_with("use") || w.starts_with("utility");
    if vowel && !exception { "an" } else { "a" }
}

fn with_article(np: &str) -> String {
    format!("{} {np}", article(np))
}

fn capitalise(s: &str) -> String {
    let mut c = s.chars();
    match c.next() {
        Some(f) => f.to_uppercase().collect::<String>() + c.as_str(),
        None => String::new(),
    }
}

/// "a, b and c".
fn join(items: &[String]) -> String {
    match items.len() {
        0 => String::new(),
        1 => items[0].clone(),
        n => format!("{} and {}", items[..n - 1].join(", "), items[n - 1]),
    }
}

fn number(n: usize) -> &'static str {
    match n {
        2 => "two",
        3 => "three",
        4 => "four",
        _ => "several",
    }
}

/// Noun phrase for the walls.
fn walls_np(rng: &mut ChaCha8Rng, w: &WallStyle) -> String {
    wall_colours(pick(rng, wall_templates(w.pattern)), w)
}

/// The walls in the words descriptions use, without the variation: `facts.jsonl`'s "wall".
pub fn wall_words(w: &WallStyle) -> String {
    wall_colours(wall_templates(w.pattern)[0], w)
}

/// The floor in the words descriptions use (the plain template): `facts.jsonl`'s "floor".
pub fn floor_words(f: &FloorStyle) -> String {
    let c = f.colour.name();
    match f.kind {
        FloorKind::Wood => match f.colour {
            Colour::Tan => "light wood floor".to_string(),
            Colour::DarkBrown => "dark wood floor".to_string(),
            _ => "wooden floor".to_string(),
        },
        FloorKind::Tiles => format!("{c} floor tiles"),
        FloorKind::Carpet => format!("{c} carpet"),
        FloorKind::Checker => format!("{c} and white checkered floor"),
    }
}

fn wall_templates(p: WallPattern) -> &'static [&'static str] {
    match p {
        WallPattern::Plain => &["{c} walls", "plain {c} walls", "{c} painted walls"],
        WallPattern::Stripes => &[
            "{c} walls with {c2} stripes",
            "{c} and {c2} striped wallpaper",
            "striped {c} and {c2} walls",
        ],
        WallPattern::Checks => &[
            "{c} and {c2} checked walls",
            "checkered {c} and {c2} wallpaper",
            "a {c} and {c2} check pattern on the walls",
        ],
        WallPattern::Dots => &[
            "{c} wallpaper with {c2} dots",
            "{c} walls with {c2} polka dots",
            "polka-dot wallpaper, {c2} on {c}",
        ],
        WallPattern::Diamonds => &[
            "{c} wallpaper with a {c2} diamond pattern",
            "{c} walls with {c2} diamonds",
        ],
        WallPattern::Wainscot => &[
            "{c} walls above {c2} panelling",
            "two-tone walls, {c} above {c2} panelling",
        ],
        WallPattern::Brick => &["{c} brick walls", "exposed {c} brick walls"],
    }
}

/// Sentence about the walls.
fn walls_sentence(rng: &mut ChaCha8Rng, w: &WallStyle) -> String {
    let templates: &[&str] = match w.pattern {
        WallPattern::Plain => &[
            "The walls are {c}.",
            "The walls are painted {c}.",
            "The walls are plain {c}.",
        ],
        WallPattern::Stripes => &[
            "The walls are {c} with {c2} stripes.",
            "There's {c} and {c2} striped wallpaper.",
            "The wallpaper has {c2} stripes on {c}.",
        ],
        WallPattern::Checks => &[
            "The walls have a {c} and {c2} check pattern.",
            "The walls are checkered {c} and {c2}.",
        ],
        WallPattern::Dots => &[
            "The wallpaper is {c} with {c2} polka dots.",
            "The walls are {c} with {c2} dots.",
        ],
        WallPattern::Diamonds => &[
            "The wallpaper is {c} with {c2} diamonds.",
            "The walls have a {c2} diamond pattern on {c}.",
        ],
        WallPattern::Wainscot => &[
            "The walls are {c} with {c2} panelling on the lower half.",
            "The lower part of the walls is {c2} panelling and the rest is {c}.",
        ],
        WallPattern::Brick => &[
            "The walls are {c} brick.",
            "The walls are exposed {c} brick.",
        ],
    };
    wall_colours(pick(rng, templates), w)
}

/// A wall template with its colours filled in (`{c}` the wall, `{c2}` the pattern's).
fn wall_colours(template: &str, w: &WallStyle) -> String {
    template
        .replace("{c2}", w.colour2.name())
        .replace("{c}", w.colour.name())
}

/// Noun phrase for the floor ("a dark wood floor", "grey carpet").
fn floor_np(rng: &mut ChaCha8Rng, f: &FloorStyle) -> String {
    let templates: &[&str] = match f.kind {
        FloorKind::Wood => {
            let w = wood_word(rng, f.colour);
            return pick(rng, &["a {w} floor", "{w} floorboards"]).replace("{w}", &w);
        }
        FloorKind::Tiles => &[
            "{c} floor tiles",
            "a {c} tiled floor",
            "{c} tiles on the floor",
        ],
        FloorKind::Carpet => &["{c} carpet", "a {c} carpeted floor", "{c} carpeting"],
        FloorKind::Checker => &[
            "a {c} and white checkered floor",
            "{c} and white checkerboard tiles",
        ],
    };
    pick(rng, templates).replace("{c}", f.colour.name())
}

fn wood_word(rng: &mut ChaCha8Rng, c: Colour) -> String {
    match c {
        Colour::Tan => pick(rng, &["light wood", "light wooden", "pale wood"]),
        Colour::DarkBrown => pick(rng, &["dark wood", "dark wooden", "dark brown wooden"]),
        _ => pick(rng, &["wooden", "wood", "brown wooden", "hardwood"]),
    }
    .to_string()
}

fn floor_sentence(rng: &mut ChaCha8Rng, f: &FloorStyle) -> String {
    let templates: &[&str] = match f.kind {
        FloorKind::Wood => {
            let w = wood_word(rng, f.colour);
            let templates = [
                "The floor is {w}.",
                "There's a {w} floor.",
                "The floor is made of {w} boards.",
            ];
            return pick(rng, &templates)
                .replace("{w}", &w)
                .replace("wooden.", "wood.")
                .replace("made of wood boards", "made of wooden boards");
        }
        FloorKind::Tiles => &[
            "The floor is {c} tiles.",
            "The floor is tiled in {c}.",
            "There are {c} tiles on the floor.",
        ],
        FloorKind::Carpet => &[
            "The floor is {c} carpet.",
            "There's {c} carpet on the floor.",
            "The floor is carpeted in {c}.",
        ],
        FloorKind::Checker => &[
            "The floor is {c} and white checkered tiles.",
            "There's a {c} and white checkerboard floor.",
        ],
    };
    pick(rng, templates).replace("{c}", f.colour.name())
}

/// Noun phrase for a group of objects, with an article or a number.
fn object_np(rng: &mut ChaCha8Rng, g: &Group, detail: bool) -> String {
    if g.count >= 2 {
        let base = g.kind.plural();
        let col = g
            .colour
            .filter(|_| detail)
            .map(|c| format!("{} ", c.name()))
            .unwrap_or_default();
        return format!("{} {col}{base}", number(g.count));
    }
    let name = pick(rng, g.kind.names());
    let mut np = match (g.kind, g.colour) {
        (ObjectKind::Bed, Some(c)) if detail => format!("bed with a {} blanket", c.name()),
        (_, Some(c)) if detail && name == g.kind.name() => format!("{} {name}", c.name()),
        _ => name.to_string(),
    };
    if detail && let Some((w, _)) = g.with {
        np = format!("{np} {w}");
    }
    with_article(&np)
}

/// Noun phrases for chosen groups; `p_detail` is the chance of colours and companions.
/// A companion named in a phrase ("a sink with a mirror above it") is not listed again.
fn object_nps(rng: &mut ChaCha8Rng, objs: &[&Group], p_detail: f64) -> Vec<String> {
    let details: Vec<bool> = objs.iter().map(|_| rng.random_bool(p_detail)).collect();
    let consumed: Vec<ObjectKind> = objs
        .iter()
        .zip(&details)
        .filter_map(|(g, &d)| if d { g.with.map(|w| w.1) } else { None })
        .collect();
    objs.iter()
        .zip(&details)
        .filter(|(g, _)| !consumed.contains(&g.kind))
        .map(|(g, &d)| object_np(rng, g, d))
        .collect()
}

/// Drop a leading article (keyword lists read "grey carpet", not "a grey carpet").
fn bare(np: &str) -> &str {
    np.strip_prefix("a ")
        .or_else(|| np.strip_prefix("an "))
        .unwrap_or(np)
}

/// Short keyword form of an object group.
fn object_keyword(g: &Group) -> String {
    let base = if g.count >= 2 {
        g.kind.plural()
    } else {
        g.kind.name()
    };
    match g.colour {
        Some(c) if g.count == 1 => format!("{} {base}", c.name()),
        _ => base.to_string(),
    }
}

fn room_word(rng: &mut ChaCha8Rng, k: RoomType) -> &'static str {
    pick(rng, k.names())
}

fn room_sentence(rng: &mut ChaCha8Rng, k: RoomType) -> String {
    if k == RoomType::Stairs {
        return pick(
            rng,
            &[
                "I'm in a stairwell.",
                "I'm by the stairs.",
                "This is a stairwell.",
                "I'm at the staircase.",
            ],
        )
        .to_string();
    }
    let r = room_word(rng, k);
    let t = pick(
        rng,
        &[
            "I'm in {a}.",
            "I am standing in {a}.",
            "This is {a}.",
            "Looks like I'm in {a}.",
            "I think this is {a}.",
            "It's {a}.",
            "I'm in what looks like {a}.",
        ],
    );
    t.replace("{a}", &with_article(r))
}

/// Weighted choice of up to `k` object groups, more visible ones more likely.
fn choose_objects<'f>(rng: &mut ChaCha8Rng, groups: &'f [Group], k: usize) -> Vec<&'f Group> {
    let mut pool: Vec<&Group> = groups.iter().collect();
    let mut out = Vec::new();
    while out.len() < k && !pool.is_empty() {
        let total: f32 = pool.iter().map(|g| g.weight.sqrt()).sum();
        let mut x = rng.random_range(0.0..total.max(1e-9));
        let mut idx = pool.len() - 1;
        for (i, g) in pool.iter().enumerate() {
            x -= g.weight.sqrt();
            if x <= 0.0 {
                idx = i;
                break;
            }
        }
        out.push(pool.remove(idx));
    }
    out
}

fn neighbour_np(
    rng: &mut ChaCha8Rng,
    n: &(RoomType, Option<ObjectKind>),
    own: RoomType,
    detail: bool,
) -> String {
    let r = room_word(rng, n.0);
    let base = if n.0 == own {
        format!("another {r}")
    } else {
        with_article(r)
    };
    match n.1 {
        Some(o) if detail && n.0 != RoomType::Stairs => {
            format!("{base} with {}", with_article(pick(rng, o.names())))
        }
        _ => base,
    }
}

/// Generate one description from the facts.
pub fn describe(rng: &mut ChaCha8Rng, f: &Facts) -> String {
    // Which facts to use: people mention only some.
    let mut say_room = rng.random_bool(0.85);
    let mut say_walls = rng.random_bool(0.55);
    let say_floor = rng.random_bool(0.35);
    let n_obj = if f.objects.is_empty() || rng.random_bool(0.1) {
        0
    } else {
        rng.random_range(1..=f.objects.len().min(4))
    };
    let say_neigh = !f.neighbours.is_empty() && rng.random_bool(0.5);
    let facts_count = say_room as usize
        + say_walls as usize
        + say_floor as usize
        + (n_obj > 0) as usize
        + say_neigh as usize;
    if facts_count < 2 {
        say_room = true;
        say_walls = true;
    }
    let objs = choose_objects(rng, &f.objects, n_obj);
    let neigh: Vec<&(RoomType, Option<ObjectKind>)> = if say_neigh {
        f.neighbours
            .iter()
            .take(rng.random_range(1..=f.neighbours.len().min(2)))
            .collect()
    } else {
        Vec::new()
    };
    let style = rng.random_range(0..100);
    if style < 15 {
        // Keywords, like RxR landmark spans.
        let mut words: Vec<String> = Vec::new();
        if say_room {
            words.push(room_word(rng, f.room).to_string());
        }
        words.extend(objs.iter().map(|g| object_keyword(g)));
        if say_walls {
            words.push(bare(&walls_np(rng, &f.wall)).to_string());
        }
        if say_floor {
            words.push(bare(&floor_np(rng, &f.floor)).to_string());
        }
        for n in &neigh {
            words.push(format!(
                "doorway to {}",
                neighbour_np(rng, n, f.room, false)
            ));
        }
        return words.join(", ");
    }
    if style < 45 {
        // One descriptive sentence: "A bathroom with ..., ... and ...".
        let mut parts: Vec<String> = Vec::new();
        parts.extend(object_nps(rng, &objs, 1.0));
        if say_walls {
            parts.push(walls_np(rng, &f.wall));
        }
        if say_floor {
            parts.push(floor_np(rng, &f.floor));
        }
        for n in &neigh {
            parts.push(
                pick(
                    rng,
                    &[
                        "a doorway to {n}",
                        "an opening into {n}",
                        "a door through to {n}",
                    ],
                )
                .replace("{n}", &neighbour_np(rng, n, f.room, false)),
            );
        }
        let head = if say_room || parts.is_empty() {
            if f.room == RoomType::Stairs {
                "A staircase".to_string()
            } else {
                capitalise(&with_article(room_word(rng, f.room)))
            }
        } else {
            pick(rng, &["A room", "A space", "Somewhere"]).to_string()
        };
        let lead = match pick(rng, &["", "", "I'm in ", "I see "]) {
            _ if head == "Somewhere" => "",
            "I'm in " if f.room == RoomType::Stairs && say_room => "I'm on ",
            other => other,
        };
        let head = if lead.is_empty() {
            head
        } else {
            format!(
                "{lead}{}",
                head.to_lowercase().replace("tv room", "TV room")
            )
        };
        let text = if parts.is_empty() {
            head
        } else {
            format!("{head} with {}", join(&parts))
        };
        return capitalise(&format!("{text}."));
    }
    // First-person sentences in a shuffled order (room first, usually).
    let mut sentences: Vec<String> = Vec::new();
    if !objs.is_empty() {
        let lone = objs.len() == 1 && objs[0].count == 1;
        if lone && objs[0].dist < 1.3 && rng.random_bool(0.6) {
            let np = object_np(rng, objs[0], true);
            sentences.push(
                pick(
                    rng,
                    &[
                        "Right next to me there's {o}.",
                        "I'm standing beside {o}.",
                        "There's {o} right by me.",
                    ],
                )
                .replace("{o}", &np),
            );
        } else if lone && objs[0].dist > 3.5 && rng.random_bool(0.6) {
            let np = object_np(rng, objs[0], true);
            sentences.push(
                pick(
                    rng,
                    &[
                        "Across the room there's {o}.",
                        "There's {o} on the far side of the room.",
                    ],
                )
                .replace("{o}", &np),
            );
        } else {
            let nps = object_nps(rng, &objs, 0.7);
            let t = pick(
                rng,
                &[
                    "There's {l}.",
                    "I can see {l}.",
                    "The room has {l}.",
                    "There is {l} here.",
                    "I see {l}.",
                ],
            );
            sentences.push(t.replace("{l}", &join(&nps)));
        }
    }
    if say_walls {
        sentences.push(walls_sentence(rng, &f.wall));
    }
    if say_floor {
        sentences.push(floor_sentence(rng, &f.floor));
    }
    sentences.shuffle(rng);
    if !neigh.is_empty() {
        let nps: Vec<String> = neigh
            .iter()
            .map(|n| {
                let detail = rng.random_bool(0.4);
                neighbour_np(rng, n, f.room, detail)
            })
            .collect();
        let t = if nps.len() == 1 {
            pick(
                rng,
                &[
                    "Through a doorway I can see {n}.",
                    "There's a doorway to {n}.",
                    "I can see into {n} through the door.",
                    "The door leads to {n}.",
                ],
            )
        } else {
            pick(
                rng,
                &[
                    "Through the doorways I can see {n}.",
                    "There are doorways to {n}.",
                ],
            )
        };
        sentences.push(t.replace("{n}", &join(&nps)));
    }
    if say_room {
        sentences.insert(0, room_sentence(rng, f.room));
    }
    sentences.join(" ")
}

/// A thing one dialogue turn names, so a test can check that each turn adds a new one.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mention {
    Room(RoomType),
    Object(ObjectKind),
    Walls,
    Floor,
    /// The `n`-th visible neighbouring room, of this type.
    Doorway(RoomType, usize),
}

/// A dialogue about one view, as a person adds details: 2 to 4 turns, the first short and
/// general (the room, or the most visible object), each later one naming things no earlier
/// turn named (an object, possibly with its colour, companion or distance; the walls; the
/// floor; a room through a doorway). Every turn comes with what it names.
pub fn dialogue(rng: &mut ChaCha8Rng, f: &Facts) -> Vec<(String, Vec<Mention>)> {
    #[derive(Clone, Copy)]
    enum Atom {
        Object(usize),
        Walls,
        Floor,
        Doorway(usize),
    }
    let mut turns: Vec<(String, Vec<Mention>)> = Vec::new();
    let mut used: Vec<ObjectKind> = Vec::new();
    let opener = if !f.objects.is_empty() && rng.random_bool(0.3) {
        let g = Group {
            with: None,
            ..f.objects[0].clone()
        };
        let np = object_np(rng, &g, false);
        let t = pick(rng, &["I see {o}.", "There's {o}.", "I'm next to {o}."]);
        let t = if g.dist >= 1.3 && t.starts_with("I'm next") {
            "I see {o}."
        } else {
            t
        };
        used.push(g.kind);
        (
            t.replace("{o}", &np),
            vec![Mention::Object(g.kind)],
            Some(0),
        )
    } else {
        (
            room_sentence(rng, f.room),
            vec![Mention::Room(f.room)],
            None,
        )
    };
    let mut atoms: Vec<Atom> = (0..f.objects.len())
        .filter(|&i| Some(i) != opener.2)
        .map(Atom::Object)
        .chain([Atom::Walls, Atom::Floor])
        .chain((0..f.neighbours.len().min(2)).map(Atom::Doorway))
        .collect();
    turns.push((opener.0, opener.1));
    atoms.shuffle(rng);
    let want = 1 + rng.random_range(1..=3usize);
    for atom in atoms {
        if turns.len() >= want {
            break;
        }
        let turn = match atom {
            Atom::Object(i) => {
                let g = &f.objects[i];
                if used.contains(&g.kind) {
                    continue;
                }
                // A companion already named (or named later on its own) is not repeated.
                let with = g
                    .with
                    .filter(|w| !used.contains(&w.1) && rng.random_bool(0.6));
                let g = Group { with, ..g.clone() };
                let np = object_np(rng, &g, true);
                let lone = g.count == 1;
                let t = if lone && g.dist < 1.3 {
                    pick(
                        rng,
                        &["Right next to me there's {o}.", "There's {o} right by me."],
                    )
                } else if lone && g.dist > 3.5 {
                    pick(
                        rng,
                        &[
                            "Across the room there's {o}.",
                            "There's {o} on the far side of the room.",
                        ],
                    )
                } else {
                    pick(
                        rng,
                        &[
                            "There's also {o}.",
                            "I can also see {o}.",
                            "And there's {o}.",
                            "Oh, and {o}.",
                        ],
                    )
                };
                let mut m = vec![Mention::Object(g.kind)];
                used.push(g.kind);
                if let Some((_, k)) = with {
                    m.push(Mention::Object(k));
                    used.push(k);
                }
                (t.replace("{o}", &np), m)
            }
            Atom::Walls => (walls_sentence(rng, &f.wall), vec![Mention::Walls]),
            Atom::Floor => (floor_sentence(rng, &f.floor), vec![Mention::Floor]),
            Atom::Doorway(i) => {
                let n = f.neighbours[i];
                let detail = n.1.is_some_and(|o| !used.contains(&o)) && rng.random_bool(0.4);
                let np = neighbour_np(rng, &n, f.room, detail);
                let t = pick(
                    rng,
                    &[
                        "Through a doorway I can see {n}.",
                        "There's a doorway to {n}.",
                        "The door leads to {n}.",
                    ],
                );
                let mut m = vec![Mention::Doorway(n.0, i)];
                if let Some(o) = n.1.filter(|_| detail && n.0 != RoomType::Stairs) {
                    m.push(Mention::Object(o));
                    used.push(o);
                }
                (t.replace("{n}", &np), m)
            }
        };
        turns.push(turn);
    }
    turns
}

/// A description plus a sentence saying that one of `absent` (kinds not drawn in the view
/// but present elsewhere in the building) is not there, with varied phrasing. Returns the
/// text and the negated kind; `None` when nothing is absent.
pub fn negation(
    rng: &mut ChaCha8Rng,
    f: &Facts,
    absent: &[ObjectKind],
) -> Option<(String, ObjectKind)> {
    let k = *absent.choose(rng)?;
    let base = describe(rng, f);
    let name = k.name();
    let neg = match rng.random_range(0..3) {
        0 => format!("There is no {name}."),
        1 => format!("I can't see {}.", with_article(name)),
        _ => format!("No {name} here."),
    };
    // Keyword lists have no full stop; the negation is a sentence of its own.
    let sep = if base.ends_with('.') { " " } else { ". " };
    Some((format!("{base}{sep}{neg}"), k))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::catalog::Colour;
    use rand::SeedableRng;

    fn facts() -> Facts {
        Facts {
            room: RoomType::Bathroom,
            wall: WallStyle {
                colour: Colour::Blue,
                pattern: WallPattern::Stripes,
                colour2: Colour::White,
                scale: 0.3,
            },
            floor: FloorStyle {
                kind: FloorKind::Tiles,
                colour: Colour::Grey,
                colour2: Colour::Grey,
            },
            objects: vec![
                Group {
                    kind: ObjectKind::Toilet,
                    count: 1,
                    colour: None,
                    dist: 2.0,
                    weight: 0.02,
                    with: None,
                },
                Group {
                    kind: ObjectKind::Picture,
                    count: 2,
                    colour: None,
                    dist: 2.0,
                    weight: 0.01,
                    with: None,
                },
            ],
            neighbours: vec![(RoomType::Kitchen, Some(ObjectKind::Fridge))],
        }
    }

    #[test]
    fn descriptions_only_use_given_facts() {
        let f = facts();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..300 {
            let t = describe(&mut rng, &f).to_lowercase();
            assert!(!t.is_empty());
            for bad in [
                "bed",
                "sofa",
                "carpet",
                "wood",
                "red",
                "green",
                "bedroom",
                "living room",
                "checker",
            ] {
                assert!(!t.contains(bad), "{bad} in {t}");
            }
            // Two pictures are never "a framed picture" alone.
            assert!(
                !t.contains("a framed picture") && !t.contains("a painting"),
                "{t}"
            );
        }
    }

    #[test]
    fn articles() {
        assert_eq!(article("office"), "an");
        assert_eq!(article("utility room"), "a");
        assert_eq!(article("TV room"), "a");
        assert_eq!(article("entryway"), "an");
    }
}
