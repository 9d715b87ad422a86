//! Reader of Matterport3D `.house` files (`house_segmentations/<scan>.house`, ASCII 1.1).
//!
//! Produces levels, regions (room label code and name), the panorama -> region map that
//! gives every view its room, and the annotated objects (category and region: the building's
//! own record of what is in each room). Also reads the simpler `panorama_to_region.txt`. Token
//! positions follow formats.md §3 (the GAPS reader/writer), not the older documentation.
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use super::error::{DatasetError, read_text};
use super::region_name;

/// The largest .house file read (real ones are a few MB).
pub const MAX_FILE_BYTES: u64 = 256 << 20;

/// One floor of a building.
#[derive(Debug, Clone, PartialEq)]
pub struct Level {
    /// `level_index` of the L record.
    pub index: i64,
    /// Free-text label (`-` in the file becomes `None`).
    pub label: Option<String>,
}

/// An annotated room.
#[derive(Debug, Clone, PartialEq)]
pub struct Region {
    /// `region_index` of the R record, the id that panorama lines refer to.
    pub index: i64,
    /// Level the region is on, `None` for -1.
    pub level: Option<i64>,
    /// One-character Matterport label code (`a` bathroom, `k` kitchen, ...), `-` for none.
    pub code: char,
    /// Centre of the region, metres.
    pub position: [f64; 3],
    /// Bounding box, low corner then high corner.
    pub bbox: [f64; 6],
}

impl Region {
    /// Room type in words ("bathroom", "kitchen"); "unlabeled" for `-`.
    pub fn name(&self) -> &'static str {
        region_name(self.code).unwrap_or("unlabeled")
    }
}

/// A panorama line: which region a view belongs to.
#[derive(Debug, Clone, PartialEq)]
pub struct PanoramaRegion {
    /// View id (the `P` name, same string as connectivity's `image_id`).
    pub view: String,
    /// Region index, `None` when the file says -1.
    pub region: Option<i64>,
    /// Position written in the `.house` file (connectivity poses are used for distances).
    pub position: [f64; 3],
}

/// An annotated object (an O record with its C record's names).
#[derive(Debug, Clone, PartialEq)]
pub struct Object {
    /// The region it is in (`region_index`), `None` for -1.
    pub region: Option<i64>,
    /// Its category's raw name (`category_mapping_name`, "coffee table"), `None` without one.
    pub name: Option<String>,
    /// Its mpcat40 category ("table"), `None` without one.
    pub mpcat40: Option<String>,
    /// Its centre, metres.
    pub position: [f64; 3],
    /// Its oriented box's radii (half the box's extent along its three axes, metres), where
    /// the record has them (Matterport3D's do: tokens 13 to 15).
    pub half_extents: Option<[f64; 3]>,
    /// The box's first two axes (tokens 7 to 12, made unit vectors at right angles; the
    /// third is their cross product), which the radii run along; `None` without radii, or
    /// where the two do not span a plane (a zero axis, or two parallel ones), when the box is
    /// taken as aligned with the building's x, y and z. A token that is not a finite number
    /// is an error, as everywhere in the record.
    pub axes: Option<[[f64; 3]; 2]>,
}

/// What vlloc uses from a `.house` file.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct House {
    /// Levels in file order.
    pub levels: Vec<Level>,
    /// Regions in file order.
    pub regions: Vec<Region>,
    /// Panorama -> region assignments in file order.
    pub panoramas: Vec<PanoramaRegion>,
    /// Annotated objects in file order.
    pub objects: Vec<Object>,
}

impl House {
    /// Regions by index, for lookups.
    pub fn region(&self, index: i64) -> Option<&Region> {
        self.regions.iter().find(|r| r.index == index)
    }
}

/// Reads and validates a `.house` file.
pub fn read_house(path: &Path) -> Result<House, DatasetError> {
    parse_house(&read_text(path, MAX_FILE_BYTES)?, path)
}

struct Counts {
    panoramas: usize,
    regions: usize,
    portals: usize,
    levels: usize,
}

/// Parses a `.house` file; `path` only names the source in errors.
pub fn parse_house(text: &str, path: &Path) -> Result<House, DatasetError> {
    let bad = |line: usize, problem: String| {
        DatasetError::malformed(path, format!("line {line}: {problem}"))
    };
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l));
    let version = lines.next().map(|(_, l)| l.trim()).unwrap_or("");
    if version != "ASCII 1.1" && version != "ASCII 1.0" {
        return Err(bad(
            1,
            format!("expected `ASCII 1.1` as the first line, found {version:?}"),
        ));
    }
    let mut counts: Option<Counts> = None;
    let mut house = House::default();
    // C records by category_index: (raw name, mpcat40 name); O records resolve them after.
    let mut categories: BTreeMap<i64, (Option<String>, Option<String>)> = BTreeMap::new();
    // (line, category index, the object without its names yet): a C record may follow.
    let mut objects: Vec<(usize, i64, Object)> = Vec::new();
    let mut p_lines_seen = 0usize;
    for (n, line) in lines {
        let tokens: Vec<&str> = line.split_whitespace().collect();
        let Some(&tag) = tokens.first() else { continue };
        let fields = Fields { tokens: &tokens };
        match tag {
            "H" => {
                if tokens.len() < 13 {
                    return Err(bad(
                        n,
                        format!("H record has {} tokens, expected at least 13", tokens.len()),
                    ));
                }
                counts = Some(Counts {
                    panoramas: fields.count(4).map_err(|p| bad(n, p))?,
                    regions: fields.count(10).map_err(|p| bad(n, p))?,
                    portals: fields.count(11).map_err(|p| bad(n, p))?,
                    levels: fields.count(12).map_err(|p| bad(n, p))?,
                });
            }
            "L" | "R" | "P" | "C" | "O" if counts.is_none() => {
                return Err(bad(n, format!("{tag} record before the H header")));
            }
            "L" => {
                fields.need(12, "L").map_err(|p| bad(n, p))?;
                house.levels.push(Level {
                    index: fields.int(1).map_err(|p| bad(n, p))?,
                    label: fields.label(3),
                });
            }
            "R" => {
                fields.need(16, "R").map_err(|p| bad(n, p))?;
                let code_token = tokens[5];
                let code = parse_code(code_token).map_err(|p| bad(n, p))?;
                let level = fields.int(2).map_err(|p| bad(n, p))?;
                house.regions.push(Region {
                    index: fields.int(1).map_err(|p| bad(n, p))?,
                    level: (level >= 0).then_some(level),
                    code,
                    position: fields.floats::<3>(6).map_err(|p| bad(n, p))?,
                    bbox: fields.floats::<6>(9).map_err(|p| bad(n, p))?,
                });
            }
            "P" => {
                p_lines_seen += 1;
                let portals = counts.as_ref().map_or(0, |c| c.portals);
                // The tag is shared by portals and panoramas: the first #portals P lines are
                // portals, and a panorama has a non-numeric name as its second token.
                let is_portal = p_lines_seen <= portals
                    && tokens.get(1).is_some_and(|t| t.parse::<i64>().is_ok());
                if is_portal {
                    continue;
                }
                fields.need(8, "panorama P").map_err(|p| bad(n, p))?;
                let region = fields.int(3).map_err(|p| bad(n, p))?;
                house.panoramas.push(PanoramaRegion {
                    view: tokens[1].to_string(),
                    region: (region >= 0).then_some(region),
                    position: fields.floats::<3>(5).map_err(|p| bad(n, p))?,
                });
            }
            "C" => {
                fields.need(6, "C").map_err(|p| bad(n, p))?;
                let index = fields.int(1).map_err(|p| bad(n, p))?;
                let names = (fields.label(3), fields.label(5));
                if categories.insert(index, names).is_some() {
                    return Err(bad(n, format!("category index {index} appears twice")));
                }
            }
            "O" => {
                fields.need(7, "O").map_err(|p| bad(n, p))?;
                let region = fields.int(2).map_err(|p| bad(n, p))?;
                let category = fields.int(3).map_err(|p| bad(n, p))?;
                let position = fields.floats::<3>(4).map_err(|p| bad(n, p))?;
                let (half_extents, axes) = match fields.tokens.len() {
                    ..=7 => (None, None),
                    8..16 => {
                        return Err(bad(
                            n,
                            format!(
                                "O record has {} tokens: its box stops short of its radii \
                                 (tokens 13 to 15)",
                                fields.tokens.len()
                            ),
                        ));
                    }
                    _ => {
                        let r = fields.floats::<3>(13).map_err(|p| bad(n, p))?;
                        if r.iter().any(|x| *x < 0.0) {
                            return Err(bad(
                                n,
                                format!("an object's box radii {r:?} are negative"),
                            ));
                        }
                        let a0 = fields.floats::<3>(7).map_err(|p| bad(n, p))?;
                        let a1 = fields.floats::<3>(10).map_err(|p| bad(n, p))?;
                        (Some(r), box_axes(a0, a1))
                    }
                };
                let object = Object {
                    region: (region >= 0).then_some(region),
                    name: None,
                    mpcat40: None,
                    position,
                    half_extents,
                    axes,
                };
                objects.push((n, category, object));
            }
            _ => {}
        }
    }
    for (n, category, mut object) in objects {
        let (name, mpcat40) = match categories.get(&category) {
            Some(names) => names.clone(),
            None if category < 0 => (None, None),
            None => {
                return Err(bad(
                    n,
                    format!("the object names category {category}, which has no C record"),
                ));
            }
        };
        (object.name, object.mpcat40) = (name, mpcat40);
        house.objects.push(object);
    }
    let Some(counts) = counts else {
        return Err(DatasetError::malformed(path, "no H header record"));
    };
    let declared = [
        ("levels", counts.levels, house.levels.len()),
        ("regions", counts.regions, house.regions.len()),
        ("panoramas", counts.panoramas, house.panoramas.len()),
    ];
    for (what, said, found) in declared {
        if said != found {
            return Err(DatasetError::malformed(
                path,
                format!("the H header declares {said} {what} but the file has {found}"),
            ));
        }
    }
    check_references(&house).map_err(|p| DatasetError::malformed(path, p))?;
    Ok(house)
}

fn check_references(house: &House) -> Result<(), String> {
    let levels: BTreeSet<i64> = house.levels.iter().map(|l| l.index).collect();
    let mut regions = BTreeMap::new();
    for r in &house.regions {
        if regions.insert(r.index, r).is_some() {
            return Err(format!("region index {} appears twice", r.index));
        }
        if let Some(level) = r.level
            && !levels.contains(&level)
        {
            return Err(format!(
                "region {} is on level {level}, which does not exist",
                r.index
            ));
        }
    }
    let range = match (regions.keys().next(), regions.keys().next_back()) {
        (Some(lo), Some(hi)) => format!("regions {lo}..={hi}"),
        _ => "no regions".to_string(),
    };
    for p in &house.panoramas {
        if let Some(region) = p.region
            && !regions.contains_key(&region)
        {
            return Err(format!(
                "panorama {} names region {region}, which does not exist (the file has {range})",
                p.view
            ));
        }
    }
    for (k, o) in house.objects.iter().enumerate() {
        if let Some(region) = o.region
            && !regions.contains_key(&region)
        {
            return Err(format!(
                "object {k} is in region {region}, which does not exist (the file has {range})"
            ));
        }
    }
    Ok(())
}

fn parse_code(token: &str) -> Result<char, String> {
    let mut chars = token.chars();
    match (chars.next(), chars.next()) {
        (Some(c), None) if c == '-' || region_name(c).is_some() => Ok(c),
        _ => Err(format!(
            "unknown region label code {token:?} (expected one of the Matterport codes, e.g. a=bathroom, k=kitchen, or -)"
        )),
    }
}

struct Fields<'a> {
    tokens: &'a [&'a str],
}

impl Fields<'_> {
    fn need(&self, n: usize, what: &str) -> Result<(), String> {
        if self.tokens.len() < n {
            return Err(format!(
                "{what} record has {} tokens, expected at least {n}",
                self.tokens.len()
            ));
        }
        Ok(())
    }

    fn int(&self, i: usize) -> Result<i64, String> {
        let t = self
            .tokens
            .get(i)
            .ok_or_else(|| format!("missing token {i}"))?;
        t.parse()
            .map_err(|_| format!("token {i} is {t:?}, expected an integer"))
    }

    fn count(&self, i: usize) -> Result<usize, String> {
        let t = self
            .tokens
            .get(i)
            .ok_or_else(|| format!("missing token {i}"))?;
        t.parse()
            .map_err(|_| format!("token {i} is {t:?}, expected a count"))
    }

    fn floats<const N: usize>(&self, start: usize) -> Result<[f64; N], String> {
        let mut out = [0.0; N];
        for (k, slot) in out.iter_mut().enumerate() {
            let i = start + k;
            let t = self
                .tokens
                .get(i)
                .ok_or_else(|| format!("missing token {i}"))?;
            let v: f64 = t
                .parse()
                .map_err(|_| format!("token {i} is {t:?}, expected a number"))?;
            if !v.is_finite() {
                return Err(format!("token {i} is {t:?}, a non-finite number"));
            }
            *slot = v;
        }
        Ok(out)
    }

    fn label(&self, i: usize) -> Option<String> {
        match self.tokens.get(i) {
            None | Some(&"-") => None,
            Some(t) => Some(t.replace('#', " ")),
        }
    }
}

/// Reads `panorama_to_region.txt`: `<index> <view> <region_index> <label>` per line.
///
/// Gives regions without levels or geometry; used when a scan has no `.house` file.
pub fn read_panorama_to_region(path: &Path) -> Result<House, DatasetError> {
    parse_panorama_to_region(&read_text(path, MAX_FILE_BYTES)?, path)
}

/// Parses `panorama_to_region.txt`; `path` only names the source in errors.
pub fn parse_panorama_to_region(text: &str, path: &Path) -> Result<House, DatasetError> {
    let mut house = House::default();
    // Region indices already listed: a lookup per line in `house.regions` would be quadratic.
    let mut listed = BTreeSet::new();
    for (i, line) in text.lines().enumerate() {
        let tokens: Vec<&str> = line.split_whitespace().collect();
        if tokens.is_empty() {
            continue;
        }
        let bad = |p: String| DatasetError::malformed(path, format!("line {}: {p}", i + 1));
        if tokens.len() < 4 {
            return Err(bad(format!(
                "{} tokens, expected `<index> <view> <region> <label>`",
                tokens.len()
            )));
        }
        let region: i64 = tokens[2]
            .parse()
            .map_err(|_| bad(format!("region {:?} is not an integer", tokens[2])))?;
        let code = parse_code(tokens[3]).map_err(bad)?;
        if region >= 0 && listed.insert(region) {
            house.regions.push(Region {
                index: region,
                level: None,
                code,
                position: [0.0; 3],
                bbox: [0.0; 6],
            });
        }
        house.panoramas.push(PanoramaRegion {
            view: tokens[1].to_string(),
            region: (region >= 0).then_some(region),
            position: [0.0; 3],
        });
    }
    Ok(house)
}

/// Two box axes made orthonormal (the second's part along the first taken out: a box's axes
/// are at right angles), or `None` when they do not span a plane ([`Object::axes`]).
pub fn box_axes(a0: [f64; 3], a1: [f64; 3]) -> Option<[[f64; 3]; 2]> {
    let (a0, a1) = (unit(a0)?, unit(a1)?);
    let along: f64 = (0..3).map(|k| a0[k] * a1[k]).sum();
    let across = [0, 1, 2].map(|k| a1[k] - along * a0[k]);
    // The sine of the angle between the two.
    let sine = across.iter().map(|x| x * x).sum::<f64>().sqrt();
    (sine > 1e-6).then(|| [a0, across.map(|x| x / sine)])
}

/// `a` over its length, taken on `a` over its largest component so that vectors too small
/// or too large to square keep their precision; `None` for a zero or non-finite vector.
fn unit(a: [f64; 3]) -> Option<[f64; 3]> {
    let largest = a.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    if !largest.is_finite() || largest == 0.0 {
        return None;
    }
    let scaled = a.map(|x| x / largest);
    let length = scaled.iter().map(|x| x * x).sum::<f64>().sqrt();
    Some(scaled.map(|x| x / length))
}

#[cfg(test)]
mod tests {
    use std::f64::consts::FRAC_1_SQRT_2;

    use super::*;

    const EXAMPLE: &str = "ASCII 1.1
H  -  -  0 3 0 0 0 0 0 2 0  1  0 0 0 0 0  -3.2 -4.1 -0.05  6.8 5.3 2.9  0 0 0 0 0
L  0  2  -  1.6 0.6 0  -3.2 -4.1 -0.05  6.8 5.3 2.9  0 0 0 0 0
R  0 0  0 0  k  0.6 -1.5 0.01  -0.9 -4 0.01  2 1 2.6  2.59  0 0 0 0
R  1 0  0 0  h  4.4 0.6 0.02  2 -4 0.02  6.8 5.3 2.9  2.88  0 0 0 0
P  0a1b2c3d4e5f60718293a4b5c6d7e8f9  0 0  0  0.5 -1.2 1.5  0 0 0 0 0
P  ffeeddccbbaa99887766554433221100  1 1  0  2.5 -1.2 1.6  0 0 0 0 0
P  123456789abcdef0123456789abcdef0  2 -1  0  2.6 -1.1 1.6  0 0 0 0 0
";

    fn err(text: &str) -> String {
        parse_house(text, Path::new("s.house"))
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn formats_md_example() {
        let h = parse_house(EXAMPLE, Path::new("s.house")).unwrap();
        assert_eq!(h.levels.len(), 1);
        assert_eq!(h.regions.len(), 2);
        assert_eq!(h.regions[0].name(), "kitchen");
        assert_eq!(h.regions[1].name(), "hallway");
        assert_eq!(h.regions[1].bbox, [2.0, -4.0, 0.02, 6.8, 5.3, 2.9]);
        let regions: Vec<_> = h.panoramas.iter().map(|p| p.region).collect();
        assert_eq!(regions, vec![Some(0), Some(1), None]);
    }

    /// EXAMPLE with two categories and three objects: a table in the kitchen, a piano in the
    /// hallway, and one in no region of an unknown category.
    fn with_objects() -> String {
        EXAMPLE.to_string()
            + "C  0 7 coffee#table 5 table  0 0 0 0 0
C  1 3 piano 39 furniture  0 0 0 0 0
O  0 0 0  0.5 -1 0.4  1 0 0  0 1 0  0.5 0.5 0.2  0 0 0 0 0 0 0 0
O  1 1 1  4 0.5 0.6  1 0 0  0 1 0  0.7 0.4 0.5  0 0 0 0 0 0 0 0
O  2 -1 -1  1 1 1  1 0 0  0 1 0  0.1 0.1 0.1  0 0 0 0 0 0 0 0
"
    }

    #[test]
    fn objects_carry_their_category_names_and_region() {
        let h = parse_house(&with_objects(), Path::new("s.house")).unwrap();
        let got: Vec<_> = h
            .objects
            .iter()
            .map(|o| (o.region, o.name.as_deref(), o.mpcat40.as_deref()))
            .collect();
        assert_eq!(
            got,
            vec![
                (Some(0), Some("coffee table"), Some("table")),
                (Some(1), Some("piano"), Some("furniture")),
                (None, None, None)
            ]
        );
        assert_eq!(h.objects[1].position, [4.0, 0.5, 0.6]);
        assert_eq!(h.objects[1].half_extents, Some([0.7, 0.4, 0.5]));
        assert!(
            parse_house(EXAMPLE, Path::new("s.house"))
                .unwrap()
                .objects
                .is_empty()
        );
    }

    #[test]
    fn objects_naming_a_missing_category_or_region_are_errors() {
        let e = err(&with_objects().replace("O  1 1 1 ", "O  1 1 4 "));
        assert!(
            e.contains("s.house") && e.contains("category 4, which has no C record"),
            "{e}"
        );
        let e = err(&with_objects().replace("O  1 1 1 ", "O  1 9 1 "));
        assert!(e.contains("object 1 is in region 9"), "{e}");
        let e = err(&with_objects().replace("C  1 3 piano", "C  0 3 piano"));
        assert!(e.contains("category index 0 appears twice"), "{e}");
        let e = err(&with_objects().replace("O  2 -1 -1  1 1 1", "O  2 -1 -1  1 x 1"));
        assert!(e.contains("expected a number"), "{e}");
        let e = err(&with_objects().replace("0.7 0.4 0.5", "0.7 -0.4 0.5"));
        assert!(e.contains("line 12") && e.contains("negative"), "{e}");
        let cut = "O  1 1 1  4 0.5 0.6  1 0 0  0 1 0  0.7 0.4";
        let e = err(&with_objects().replace(
            "O  1 1 1  4 0.5 0.6  1 0 0  0 1 0  0.7 0.4 0.5  0 0 0 0 0 0 0 0",
            cut,
        ));
        assert!(e.contains("line 12") && e.contains("15 tokens"), "{e}");
    }

    #[test]
    fn an_object_record_without_its_box_has_no_size() {
        let short = with_objects().replace(
            "O  1 1 1  4 0.5 0.6  1 0 0  0 1 0  0.7 0.4 0.5  0 0 0 0 0 0 0 0",
            "O  1 1 1  4 0.5 0.6",
        );
        let h = parse_house(&short, Path::new("s.house")).unwrap();
        assert_eq!(h.objects[1].position, [4.0, 0.5, 0.6]);
        assert_eq!(h.objects[1].half_extents, None);
        assert_eq!(h.objects[1].axes, None);
        assert_eq!(h.objects[0].half_extents, Some([0.5, 0.5, 0.2]));
    }

    #[test]
    fn an_object_box_faces_along_its_axes_normalised_or_the_buildings_when_they_span_no_plane() {
        let turned = with_objects().replace(
            "O  1 1 1  4 0.5 0.6  1 0 0  0 1 0",
            "O  1 1 1  4 0.5 0.6  0 2 0  -3 0 0",
        );
        let h = parse_house(&turned, Path::new("s.house")).unwrap();
        assert_eq!(h.objects[1].axes, Some([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]));
        assert_eq!(h.objects[0].axes, Some([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]));
        for degenerate in ["0 0 0  0 1 0", "1 0 0  2 0 0", "1 1 0  -2 -2 0"] {
            let text = with_objects().replace(
                "O  1 1 1  4 0.5 0.6  1 0 0  0 1 0",
                &format!("O  1 1 1  4 0.5 0.6  {degenerate}"),
            );
            let h = parse_house(&text, Path::new("s.house")).unwrap();
            assert_eq!(h.objects[1].axes, None, "{degenerate}");
            assert_eq!(
                h.objects[1].half_extents,
                Some([0.7, 0.4, 0.5]),
                "{degenerate}"
            );
        }
        let e =
            err(&with_objects()
                .replace("O  1 1 1  4 0.5 0.6  1 0 0", "O  1 1 1  4 0.5 0.6  nan 0 0"));
        assert!(e.contains("line 12") && e.contains("non-finite"), "{e}");
    }

    #[test]
    fn box_axes_come_out_at_right_angles_and_of_unit_length_whatever_their_scale() {
        // Skewed by 45 degrees: the second axis loses its part along the first.
        let h = FRAC_1_SQRT_2;
        assert_eq!(
            box_axes([1.0, 0.0, 0.0], [1.0, 1.0, 0.0]),
            Some([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        );
        let [a0, a1] = box_axes([1.0, 1.0, 0.0], [0.0, 1.0, 0.0]).unwrap();
        assert!((a0[0] - h).abs() < 1e-15 && (a0[1] - h).abs() < 1e-15);
        assert!((a1[0] + h).abs() < 1e-15 && (a1[1] - h).abs() < 1e-15);
        // Vectors too small or too large to square keep their direction exactly.
        for scale in [1e-160, 1e-310, 1e160] {
            assert_eq!(
                box_axes([scale, 0.0, 0.0], [0.0, 0.0, -scale]),
                Some([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]),
                "{scale}"
            );
        }
        for [a0, a1] in [
            [[1.0, 0.0, 0.0], [1.0, 1e-9, 0.0]],
            [[f64::MAX, f64::MAX, 0.0], [1.0, 1.0, 0.0]],
        ] {
            assert_eq!(box_axes(a0, a1), None, "{a0:?} {a1:?}");
        }
    }

    #[test]
    fn portals_are_skipped_by_position_and_shape() {
        let text = EXAMPLE
            .replace("0 2 0  1  0 0 0 0 0", "0 2 1  1  0 0 0 0 0")
            .replace("P  0a1b", "P  0 0 1 -  0 0 0 1 1 1  0 0 0 0\nP  0a1b");
        let h = parse_house(&text, Path::new("s.house")).unwrap();
        assert_eq!(h.panoramas.len(), 3);
    }

    #[test]
    fn unknown_region_code() {
        let e = err(&EXAMPLE.replace("  k  ", "  q  "));
        assert!(
            e.contains("s.house")
                && e.contains("line 4")
                && e.contains("unknown region label code \"q\""),
            "{e}"
        );
    }

    #[test]
    fn panorama_naming_a_missing_region() {
        let e = err(&EXAMPLE.replace("1 1  0  2.5", "1 7  0  2.5"));
        assert!(
            e.contains("names region 7, which does not exist") && e.contains("regions 0..=1"),
            "{e}"
        );
    }

    #[test]
    fn header_counts_must_match() {
        let e = err(&EXAMPLE.replace("0 3 0 0 0 0 0 2 0", "0 4 0 0 0 0 0 2 0"));
        assert!(e.contains("declares 4 panoramas but the file has 3"), "{e}");
    }

    #[test]
    fn bad_version_and_numbers() {
        assert!(err(&EXAMPLE.replace("ASCII 1.1", "PLY")).contains("ASCII 1.1"));
        let e = err(&EXAMPLE.replace("0.6 -1.5 0.01", "0.6 nan 0.01"));
        assert!(e.contains("line 4") && e.contains("non-finite"), "{e}");
        let e = err(&EXAMPLE.replace("0.6 -1.5 0.01", "0.6 x 0.01"));
        assert!(e.contains("expected a number"), "{e}");
    }

    #[test]
    fn panorama_to_region_txt() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("panorama_to_region.txt");
        std::fs::write(&p, "0 aaa 0 k\n1 bbb -1 -\n2 ccc 0 k\n").unwrap();
        let h = read_panorama_to_region(&p).unwrap();
        assert_eq!(h.regions.len(), 1);
        assert_eq!(h.panoramas[1].region, None);
    }
}
