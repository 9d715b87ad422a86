//! Readers of the real dataset formats and the plain types they produce.
//!
//! A dataset directory (`--data DIR`) holds `connectivity/<scan>_connectivity.json` and,
//! optionally, per-scan folders `DIR/<scan>/` (or the downloader's `DIR/v1/scans/<scan>/`)
//! with `house_segmentations/<scan>.house` and panoramas. Graphs alone are a valid dataset;
//! regions and images are optional, and commands that need them say which are missing.
//! Query files are read apart from a dataset: vlloc's `queries.jsonl` ([`queries`]), the synthetic
//! ground truth `facts.jsonl` ([`facts`]) and the
//! WAY/LED benchmark's dialogues ([`way`]).
use std::collections::HashMap;
use std::path::{Path, PathBuf};

pub mod bounded;
pub mod connectivity;
mod error;
pub mod facts;
pub mod house;
pub mod panorama;
pub mod queries;
pub mod way;

pub use error::DatasetError;

use connectivity::{ViewRecord, navigable_edges, read_connectivity};
use house::{House, read_house, read_panorama_to_region};

/// Matterport3D region label codes and their room names (formats.md §3).
pub const REGION_LABELS: &[(char, &str)] = &[
    ('a', "bathroom"),
    ('b', "bedroom"),
    ('c', "closet"),
    ('d', "dining room"),
    ('e', "entryway"),
    ('f', "family room"),
    ('g', "garage"),
    ('h', "hallway"),
    ('i', "library"),
    ('j', "laundry room"),
    ('k', "kitchen"),
    ('l', "living room"),
    ('m', "meeting room"),
    ('n', "lounge"),
    ('o', "office"),
    ('p', "porch"),
    ('r', "rec room"),
    ('s', "stairs"),
    ('t', "toilet"),
    ('u', "utility room"),
    ('v', "tv room"),
    ('w', "gym"),
    ('x', "outdoor"),
    ('y', "balcony"),
    ('z', "other room"),
    ('B', "bar"),
    ('C', "classroom"),
    ('D', "dining booth"),
    ('S', "spa"),
    ('Z', "junk"),
];

/// The room name of a Matterport label code, `None` for `-` and unknown codes.
pub fn region_name(code: char) -> Option<&'static str> {
    REGION_LABELS
        .iter()
        .find(|(c, _)| *c == code)
        .map(|(_, n)| *n)
}

/// A panorama position included in the navigation graph.
#[derive(Debug, Clone, PartialEq)]
pub struct View {
    /// View id (`image_id`), unique within the scan.
    pub id: String,
    /// Index of its record in the connectivity file.
    pub record: usize,
    /// Camera centre in metres, z up.
    pub position: [f64; 3],
    /// Camera height above the floor, when the file gives it.
    pub height: Option<f64>,
    /// Index into [`Scan::regions`], when the scan has region data and the view a room.
    pub region: Option<usize>,
}

/// A navigable edge between two views (indices into [`Scan::views`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Edge {
    /// Lower view index.
    pub a: usize,
    /// Higher view index.
    pub b: usize,
    /// 3-D Euclidean length in metres.
    pub length: f64,
}

/// One building: its included views in file order, navigable edges and rooms.
#[derive(Debug, Clone, PartialEq)]
pub struct Scan {
    /// Scan id (11 characters in Matterport3D).
    pub id: String,
    /// Number of records in the connectivity file, included or not.
    pub records: usize,
    /// Included views, in connectivity-file order: this is catalog order.
    pub views: Vec<View>,
    /// Undirected navigable edges between included views.
    pub edges: Vec<Edge>,
    /// Levels from the `.house` file (empty without one).
    pub levels: Vec<house::Level>,
    /// Regions from the `.house` file (empty without one).
    pub regions: Vec<house::Region>,
    /// Annotated objects from the `.house` file (empty without one, or none annotated).
    pub objects: Vec<ScanObject>,
    /// Lines of sight between included views, from the connectivity file's `visible`: pairs
    /// `(a, b)` of view indices, `a < b`, sorted, where either record says it sees the other.
    /// Empty where the file has no `visible` lists.
    pub sight: Vec<(usize, usize)>,
    /// Which region file was read, if any.
    pub region_source: Option<PathBuf>,
}

/// An annotated object of a scan: the building's own record of what is in a room.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanObject {
    /// Index into [`Scan::regions`] of the room it is in, if any.
    pub region: Option<usize>,
    /// Its category's raw name ("coffee table").
    pub name: Option<String>,
    /// Its mpcat40 category ("table").
    pub mpcat40: Option<String>,
    /// Its centre, metres.
    pub position: [f64; 3],
    /// Its box's radii (half extents along its axes, metres), where the record has them.
    pub half_extents: Option<[f64; 3]>,
    /// Its box's first two axes, unit vectors (the third is their cross product); `None`:
    /// aligned with the building's x, y and z ([`house::Object::axes`]).
    pub axes: Option<[[f64; 3]; 2]>,
}

impl ScanObject {
    /// The checks of a stored box that no reader of a `.house` file would have given, each
    /// saying in words what is wrong ("box radii [..], not finite and non-negative"): what
    /// `vlloc verify` reports and the bundle reader refuses, radii first.
    pub const BOX_CHECKS: [fn(&ScanObject) -> Option<String>; 2] = [
        ScanObject::impossible_half_extents,
        ScanObject::impossible_axes,
    ];

    /// Its box radii when they cannot be (not finite, or negative).
    fn impossible_half_extents(&self) -> Option<String> {
        self.half_extents
            .filter(|r| r.iter().any(|x| !x.is_finite() || *x < 0.0))
            .map(|r| format!("box radii {r:?}, not finite and non-negative"))
    }

    /// Its box axes when they cannot be (not unit vectors at right angles, or not finite).
    fn impossible_axes(&self) -> Option<String> {
        let unit = |a: &[f64; 3]| (a.iter().map(|x| x * x).sum::<f64>() - 1.0).abs() < 1e-6;
        let square =
            |a: &[f64; 3], b: &[f64; 3]| (0..3).map(|k| a[k] * b[k]).sum::<f64>().abs() < 1e-6;
        self.axes
            .filter(|[a0, a1]| !(unit(a0) && unit(a1) && square(a0, a1)))
            .map(|a| format!("box axes {a:?}, not two unit vectors at right angles"))
    }
}

impl Scan {
    /// Records that are not part of the graph (`included: false`).
    pub fn excluded(&self) -> usize {
        self.records - self.views.len()
    }

    /// Index of a view by id.
    pub fn view_index(&self, id: &str) -> Option<usize> {
        self.views.iter().position(|v| v.id == id)
    }

    /// What an annotated scan lacks of what tells whether a thing is in view ("no lines of
    /// sight", "no object sizes", or both): a scan stored before them, or whose files have
    /// none. `None` when it has both, or no annotated objects at all.
    pub fn missing_visibility_data(&self) -> Option<&'static str> {
        if self.objects.is_empty() {
            return None;
        }
        let sizeless = self.objects.iter().all(|o| o.half_extents.is_none());
        match (self.sight.is_empty(), sizeless) {
            (true, true) => Some("no lines of sight and no object sizes"),
            (true, false) => Some("no lines of sight"),
            (false, true) => Some("no object sizes"),
            (false, false) => None,
        }
    }

    /// Builds a scan from connectivity records and optional region data.
    pub fn from_records(id: &str, records: &[ViewRecord], house: Option<(House, PathBuf)>) -> Scan {
        let mut view_of_record = vec![None; records.len()];
        let mut views = Vec::new();
        for (i, r) in records.iter().enumerate().filter(|(_, r)| r.included) {
            view_of_record[i] = Some(views.len());
            views.push(View {
                id: r.image_id.clone(),
                record: i,
                position: r.position(),
                height: r.height,
                region: None,
            });
        }
        let edges = navigable_edges(records)
            .into_iter()
            .filter_map(|(i, j, length)| {
                Some(Edge {
                    a: view_of_record[i]?,
                    b: view_of_record[j]?,
                    length,
                })
            })
            .collect();
        let (mut levels, mut regions, mut region_source) = (Vec::new(), Vec::new(), None);
        let mut objects = Vec::new();
        if let Some((house, path)) = house {
            // Maps, not a search per panorama: a large region file must not cost
            // panoramas x views.
            // (The first of equal ids wins, as a search from the front would find it.)
            let mut view_of_id = HashMap::new();
            for (i, v) in views.iter().enumerate() {
                view_of_id.entry(v.id.clone()).or_insert(i);
            }
            let mut position_of_region = HashMap::new();
            for (i, r) in house.regions.iter().enumerate() {
                position_of_region.entry(r.index).or_insert(i);
            }
            for p in &house.panoramas {
                let Some(region) = p.region else { continue };
                if let Some(&v) = view_of_id.get(&p.view) {
                    views[v].region = position_of_region.get(&region).copied();
                }
            }
            objects = house
                .objects
                .into_iter()
                .map(|o| ScanObject {
                    region: o.region.and_then(|r| position_of_region.get(&r).copied()),
                    name: o.name,
                    mpcat40: o.mpcat40,
                    position: o.position,
                    half_extents: o.half_extents,
                    axes: o.axes,
                })
                .collect();
            levels = house.levels;
            regions = house.regions;
            region_source = Some(path);
        }
        Scan {
            id: id.to_string(),
            records: records.len(),
            views,
            edges,
            levels,
            regions,
            objects,
            sight: lines_of_sight(records, &view_of_record),
            region_source,
        }
    }
}

/// The pairs of included views either of whose records sees the other (`visible`), as view
/// indices `a < b`, sorted.
fn lines_of_sight(records: &[ViewRecord], view_of_record: &[Option<usize>]) -> Vec<(usize, usize)> {
    let mut pairs = std::collections::BTreeSet::new();
    for (i, r) in records.iter().enumerate() {
        let Some(a) = view_of_record[i] else { continue };
        for (j, seen) in r.visible.iter().enumerate() {
            if let (true, Some(Some(b))) = (*seen, view_of_record.get(j))
                && a != *b
            {
                pairs.insert((a.min(*b), a.max(*b)));
            }
        }
    }
    pairs.into_iter().collect()
}

/// A dataset directory in the Matterport3D layout.
#[derive(Debug, Clone)]
pub struct Dataset {
    root: PathBuf,
}

impl Dataset {
    /// Opens a dataset directory; it must contain `connectivity/`.
    pub fn open(root: &Path) -> Result<Dataset, DatasetError> {
        let connectivity = root.join("connectivity");
        if !connectivity.is_dir() {
            return Err(DatasetError::Missing {
                path: root.to_path_buf(),
                problem: "not a dataset: it has no connectivity/ folder (expected connectivity/<scan>_connectivity.json)".into(),
            });
        }
        Ok(Dataset {
            root: root.to_path_buf(),
        })
    }

    /// The dataset directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Scan ids with a connectivity file, sorted.
    pub fn scan_ids(&self) -> Result<Vec<String>, DatasetError> {
        let dir = self.root.join("connectivity");
        let entries = std::fs::read_dir(&dir).map_err(|e| DatasetError::io(&dir, e))?;
        let mut ids = Vec::new();
        for entry in entries {
            let entry = entry.map_err(|e| DatasetError::io(&dir, e))?;
            let name = entry.file_name();
            if let Some(id) = name
                .to_str()
                .and_then(|n| n.strip_suffix("_connectivity.json"))
            {
                ids.push(id.to_string());
            }
        }
        ids.sort();
        Ok(ids)
    }

    /// Path of a scan's connectivity file.
    pub fn connectivity_path(&self, scan: &str) -> PathBuf {
        self.root
            .join("connectivity")
            .join(format!("{scan}_connectivity.json"))
    }

    /// The per-scan folder (`DIR/<scan>` or `DIR/v1/scans/<scan>`), if it exists.
    pub fn scan_dir(&self, scan: &str) -> Option<PathBuf> {
        [
            self.root.join(scan),
            self.root.join("v1").join("scans").join(scan),
        ]
        .into_iter()
        .find(|p| p.is_dir())
    }

    /// Where region data for a scan would be, whichever exists: the `.house` file first,
    /// then `panorama_to_region.txt`.
    pub fn region_file(&self, scan: &str) -> Option<PathBuf> {
        let seg = self.scan_dir(scan)?.join("house_segmentations");
        [
            seg.join(format!("{scan}.house")),
            seg.join("panorama_to_region.txt"),
        ]
        .into_iter()
        .find(|p| p.is_file())
    }

    /// Looks up every view's panorama, in catalog order.
    pub fn panoramas(&self, scan: &Scan) -> Result<Vec<panorama::Lookup>, DatasetError> {
        let Some(dir) = self.scan_dir(&scan.id) else {
            return Ok(vec![panorama::Lookup::Missing; scan.views.len()]);
        };
        let files = panorama::PanoramaFiles::list(&dir).map_err(|e| DatasetError::io(&dir, e))?;
        Ok(scan.views.iter().map(|v| files.find(&v.id)).collect())
    }

    /// Reads one scan: its graph and, when present, its regions.
    pub fn load_scan(&self, scan: &str) -> Result<Scan, DatasetError> {
        let path = self.connectivity_path(scan);
        if !path.is_file() {
            return Err(DatasetError::Missing {
                path,
                problem: format!("scan {scan} has no connectivity file"),
            });
        }
        let records = read_connectivity(&path)?;
        let house = match self.region_file(scan) {
            Some(p) if p.extension().is_some_and(|e| e == "house") => Some((read_house(&p)?, p)),
            Some(p) => Some((read_panorama_to_region(&p)?, p)),
            None => None,
        };
        Ok(Scan::from_records(scan, &records, house))
    }
}
