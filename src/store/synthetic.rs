//! Synthetic vector stores of a chosen size and shape, for benchmarks and tests: clustered
//! unit vectors (or uniform ones, the hard case for a graph) written and committed through
//! the real [`crate::store::index_dir::Writer`], under fake scans (chains of views), so that
//! search, exact and through the HNSW graph, can be measured and compared at sizes the small
//! real scans cannot reach. Used by `vlloc bench`, `benches/search.rs` and the search tests.
use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::dataset::{Edge, Scan, View};
use crate::graph::DistMatrix;
use crate::store::StoreError;
use crate::store::index_dir::{IndexConfig, ModelInfo, Snapshot, ViewEntry, ViewVectors, Writer};
use crate::store::vectors::Dtype;

/// How a synthetic store looks.
#[derive(Debug, Clone)]
pub struct Spec {
    /// Scans ("buildings").
    pub scans: usize,
    /// Views per scan.
    pub views_per_scan: usize,
    /// Rooms per scan: views of a room cluster around the room's direction.
    pub rooms_per_scan: usize,
    /// Embedding dimension.
    pub dim: usize,
    /// Vectors per view (crops).
    pub vectors_per_view: usize,
    /// Storage type.
    pub dtype: Dtype,
    /// Every vector uniform on the sphere instead of clustered (the hard case for a
    /// graph: no structure to follow).
    pub uniform: bool,
    /// Seed of everything.
    pub seed: u64,
    /// The model recorded (None: a made-up one). Give a real model's name,
    /// fingerprint and dim to run `vlloc locate --model DIR` against the store.
    pub model: Option<ModelInfo>,
}

impl Default for Spec {
    /// 10,000 views: 100 scans of 100 views in 10 rooms, 512-d f32, one vector per view.
    fn default() -> Self {
        Spec {
            scans: 100,
            views_per_scan: 100,
            rooms_per_scan: 10,
            dim: 512,
            vectors_per_view: 1,
            dtype: Dtype::F32,
            uniform: false,
            seed: 7,
            model: None,
        }
    }
}

/// A building of `n` views in a line 1 m apart at height `z` (`view_id(i)` names view `i`),
/// each joined to the next: the smallest real-looking scan, for synthetic stores and tests.
pub fn chain_scan(id: &str, n: usize, z: f64, view_id: impl Fn(usize) -> String) -> Scan {
    Scan {
        id: id.into(),
        records: n,
        views: (0..n)
            .map(|i| View {
                id: view_id(i),
                record: i,
                position: [i as f64, 0.0, z],
                height: None,
                region: None,
            })
            .collect(),
        edges: (1..n)
            .map(|i| Edge {
                a: i - 1,
                b: i,
                length: 1.0,
            })
            .collect(),
        levels: vec![],
        regions: vec![],
        objects: Vec::new(),
        sight: Vec::new(),
        region_source: None,
    }
}

/// `dim` normal values of standard deviation `scale / sqrt(dim)` (norm ≈ `scale`).
pub fn gaussian(rng: &mut ChaCha8Rng, dim: usize, scale: f32) -> Vec<f32> {
    let sd = scale / (dim as f32).sqrt();
    (0..dim)
        .map(|_| {
            // Box–Muller.
            let u1: f32 = rng.random::<f32>().max(f32::MIN_POSITIVE);
            let u2: f32 = rng.random();
            sd * (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
        })
        .collect()
}

/// L2-normalises `v` in place.
pub fn normalize(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if n > 0.0 {
        v.iter_mut().for_each(|x| *x /= n);
    }
}

/// `a + b`, element by element.
pub fn add(a: &[f32], b: &[f32]) -> Vec<f32> {
    a.iter().zip(b).map(|(x, y)| x + y).collect()
}

/// Writes and commits a synthetic index in `root` (one generation); returns its number.
///
/// Clustered vectors: a common direction shared by everything (CLIP embeddings are far
/// from isotropic), a direction per scan, one per room, and per-view noise, so that
/// views of a room have cosine ≈ 0.75, rooms of a scan ≈ 0.55 and scans ≈ 0.3.
pub fn write_store(root: &Path, spec: &Spec) -> Result<i64, StoreError> {
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
    let model = spec.model.clone().unwrap_or_else(|| ModelInfo {
        name: "synthetic".into(),
        fingerprint: hex::encode([0x5au8; 32]),
        dim: spec.dim,
        logit_scale: 100.0,
    });
    if model.dim != spec.dim {
        return Err(StoreError::Invalid(format!(
            "synthetic store: the model has dim {}, the spec {}",
            model.dim, spec.dim
        )));
    }
    let config = IndexConfig {
        model,
        view_mode: if spec.vectors_per_view > 1 {
            format!("crops:{}:90", spec.vectors_per_view)
        } else {
            "pano".into()
        },
        vectors_per_view: spec.vectors_per_view,
        dtype: spec.dtype,
    };
    let mut writer = Writer::begin(root, config)?;
    let common = gaussian(&mut rng, spec.dim, 0.6);
    for s in 0..spec.scans {
        let id = format!("synth{s:05}");
        let scan_dir = add(&common, &gaussian(&mut rng, spec.dim, 0.8));
        let rooms: Vec<Vec<f32>> = (0..spec.rooms_per_scan.max(1))
            .map(|_| add(&scan_dir, &gaussian(&mut rng, spec.dim, 0.8)))
            .collect();
        let n = spec.views_per_scan;
        let scan = chain_scan(&id, n, 1.5, |i| format!("{id}_v{i:04}"));
        let entries = (0..n)
            .map(|i| {
                let room = &rooms[i * rooms.len() / n.max(1)];
                let view = add(room, &gaussian(&mut rng, spec.dim, 0.6));
                let mut values = Vec::with_capacity(spec.vectors_per_view * spec.dim);
                for _ in 0..spec.vectors_per_view {
                    let mut v = if spec.uniform {
                        gaussian(&mut rng, spec.dim, 1.0)
                    } else if spec.vectors_per_view > 1 {
                        add(&view, &gaussian(&mut rng, spec.dim, 0.5))
                    } else {
                        view.clone()
                    };
                    normalize(&mut v);
                    values.extend(v);
                }
                ViewEntry {
                    content_hash: Some(format!("{id}-{i}-{}", spec.seed)),
                    vectors: ViewVectors::Encoded(values),
                }
            })
            .collect();
        writer.write_scan(&scan, DistMatrix::shortest_paths(n, &scan.edges), entries)?;
    }
    Ok(writer
        .commit(&serde_json::json!({ "synthetic": true }))?
        .generation)
}

/// `n` queries like descriptions of stored views: a random row of the snapshot plus
/// noise of relative size `noise`, normalised (cosine ≈ 1/√(1+noise²) to that row).
pub fn queries(snapshot: &Snapshot, n: usize, noise: f32, seed: u64) -> Vec<Vec<f32>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let rows: Vec<(&str, usize)> = snapshot
        .scans
        .iter()
        .flat_map(|(id, s)| {
            s.rows
                .iter()
                .flat_map(move |r| r.clone().map(move |i| (id.as_str(), i)))
        })
        .collect();
    if rows.is_empty() {
        return Vec::new();
    }
    let dim = snapshot.config.model.dim;
    (0..n)
        .map(|_| {
            let (scan, row) = rows[rng.random_range(0..rows.len())];
            let base = snapshot.scans[scan].vectors.row(row);
            let mut q = add(&base, &gaussian(&mut rng, dim, noise));
            normalize(&mut q);
            q
        })
        .collect()
}
