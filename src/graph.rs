//! The navigation graph of a scan and its all-pairs shortest-path distances.
//!
//! Edge weight is the 3-D Euclidean distance between view positions, and graph distance is
//! the Dijkstra shortest path over navigable edges, exactly as the R2R evaluation computes it
//! with networkx. Views in different connected components (real: 8 isolated views in 6 of
//! the 90 Matterport3D scans) are **unreachable**: stored as `f32::INFINITY`, returned as
//! `None` by [`DistMatrix::get`] and written as JSON `null`. Later metrics never average an
//! infinity: eval counts a guess that cannot reach its target as not close (and reports
//! how many such queries there were) and leaves it out of the mean error in metres.
use std::cmp::Ordering;
use std::collections::BinaryHeap;

use crate::dataset::Edge;

/// Dense n x n matrix of graph distances in metres, row-major, `INFINITY` = unreachable.
#[derive(Debug, Clone, PartialEq)]
pub struct DistMatrix {
    n: usize,
    data: Vec<f32>,
}

impl DistMatrix {
    /// All-pairs shortest paths over `edges` between `n` views. An edge of negative or NaN
    /// length (no reader gives one) joins nothing: Dijkstra's search would never end on it.
    pub fn shortest_paths(n: usize, edges: &[Edge]) -> DistMatrix {
        let adjacency = adjacency(n, edges);
        let mut data = vec![f32::INFINITY; n * n];
        for (source, row) in data.chunks_mut(n.max(1)).enumerate().take(n) {
            for (v, d) in dijkstra(&adjacency, source).into_iter().enumerate() {
                row[v] = d as f32;
            }
        }
        DistMatrix { n, data }
    }

    /// Wraps a row-major matrix (e.g. read back from the catalog).
    pub fn from_raw(n: usize, data: Vec<f32>) -> Option<DistMatrix> {
        (n.checked_mul(n) == Some(data.len())).then_some(DistMatrix { n, data })
    }

    /// Number of views.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Whether the matrix has no views.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Distance from `a` to `b` in metres, `None` when unreachable.
    pub fn get(&self, a: usize, b: usize) -> Option<f32> {
        let d = self.data[a * self.n + b];
        d.is_finite().then_some(d)
    }

    /// Row `a`: distances from `a` to every view (`INFINITY` = unreachable).
    pub fn row(&self, a: usize) -> &[f32] {
        &self.data[a * self.n..(a + 1) * self.n]
    }

    /// The raw row-major values.
    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }

    /// Number of unordered pairs of distinct views that cannot reach each other.
    pub fn unreachable_pairs(&self) -> usize {
        let mut count = 0;
        for a in 0..self.n {
            count += self.row(a)[a + 1..]
                .iter()
                .filter(|d| !d.is_finite())
                .count();
        }
        count
    }
}

fn adjacency(n: usize, edges: &[Edge]) -> Vec<Vec<(usize, f64)>> {
    let mut adj = vec![Vec::new(); n];
    for e in edges.iter().filter(|e| e.length >= 0.0) {
        adj[e.a].push((e.b, e.length));
        adj[e.b].push((e.a, e.length));
    }
    adj
}

#[derive(PartialEq)]
struct Entry(f64, usize);

impl Eq for Entry {}

impl Ord for Entry {
    // Reversed, so the max-heap pops the nearest view first.
    fn cmp(&self, other: &Self) -> Ordering {
        other
            .0
            .total_cmp(&self.0)
            .then_with(|| other.1.cmp(&self.1))
    }
}

impl PartialOrd for Entry {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

fn dijkstra(adj: &[Vec<(usize, f64)>], source: usize) -> Vec<f64> {
    let mut dist = vec![f64::INFINITY; adj.len()];
    let mut heap = BinaryHeap::new();
    dist[source] = 0.0;
    heap.push(Entry(0.0, source));
    while let Some(Entry(d, u)) = heap.pop() {
        if d > dist[u] {
            continue;
        }
        for &(v, w) in &adj[u] {
            let nd = d + w;
            if nd < dist[v] {
                dist[v] = nd;
                heap.push(Entry(nd, v));
            }
        }
    }
    dist
}

/// Number of connected components among `n` views (an isolated view is one component).
pub fn components(n: usize, edges: &[Edge]) -> usize {
    let mut parent: Vec<usize> = (0..n).collect();
    fn root(parent: &mut [usize], mut x: usize) -> usize {
        while parent[x] != x {
            parent[x] = parent[parent[x]];
            x = parent[x];
        }
        x
    }
    let mut count = n;
    for e in edges {
        let (ra, rb) = (root(&mut parent, e.a), root(&mut parent, e.b));
        if ra != rb {
            parent[ra] = rb;
            count -= 1;
        }
    }
    count
}

#[cfg(test)]
mod tests {
    use super::*;

    fn edge(a: usize, b: usize, length: f64) -> Edge {
        Edge { a, b, length }
    }

    #[test]
    fn shortest_path_prefers_two_short_hops() {
        let edges = [edge(0, 1, 1.0), edge(1, 2, 1.0), edge(0, 2, 3.0)];
        let d = DistMatrix::shortest_paths(3, &edges);
        assert_eq!(d.get(0, 2), Some(2.0));
        assert_eq!(d.get(2, 0), Some(2.0));
        assert_eq!(d.get(1, 1), Some(0.0));
    }

    #[test]
    fn an_edge_of_negative_or_nan_length_joins_nothing_and_the_search_ends() {
        let edges = [edge(0, 1, -1.0), edge(1, 2, f64::NAN), edge(0, 2, 2.0)];
        let d = DistMatrix::shortest_paths(3, &edges);
        assert_eq!(d.get(0, 1), None);
        assert_eq!(d.get(0, 2), Some(2.0));
    }

    #[test]
    fn unreachable_is_explicit() {
        let edges = [edge(0, 1, 1.5)];
        let d = DistMatrix::shortest_paths(3, &edges);
        assert_eq!(d.get(0, 2), None);
        assert_eq!(d.get(2, 2), Some(0.0));
        assert_eq!(d.unreachable_pairs(), 2);
        assert_eq!(components(3, &edges), 2);
    }

    #[test]
    fn empty_graph() {
        let d = DistMatrix::shortest_paths(0, &[]);
        assert!(d.is_empty());
        assert_eq!(components(0, &[]), 0);
    }
}
