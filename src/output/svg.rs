//! A top-down SVG map of one scan: rooms (their regions' bounding boxes) shaded by their
//! probability mass, navigable edges, one circle per view sized and coloured by its
//! probability, the top guesses numbered, the target starred. Levels side by side.
//!
//! Every view's circle carries `data-view` (its id), and `data-p` and `data-rank` where it
//! has them, so that `vlloc serve`'s page can make the same drawing clickable.
//!
//! The bar is the paper's Fig. 3: a reader should see at a glance where the mass is, which
//! views were guessed, and how far the best guess is from the truth.
use std::fmt::Write as _;
use std::io::Write;

use crate::dataset::Scan;

/// What to draw.
pub struct MapSpec<'a> {
    /// The scan.
    pub scan: &'a Scan,
    /// Probability per view (catalog order); views without a vector have `None`.
    pub probabilities: &'a [Option<f32>],
    /// Views in ranked order (best first); the first `numbered` get a number.
    pub ranked: &'a [usize],
    /// How many top guesses to number.
    pub numbered: usize,
    /// The true view, when known (`--target`).
    pub target: Option<usize>,
    /// Title line (the description).
    pub title: &'a str,
    /// Extra text for the subtitle (e.g. the best guess's graph distance to the target).
    pub note: Option<String>,
    /// Probability mass per region (indexed like `scan.regions`; empty: no shading).
    pub region_mass: &'a [f64],
}

const PANEL: f64 = 560.0;
const MARGIN: f64 = 30.0;
const HEADER: f64 = 64.0;
const FOOTER: f64 = 60.0;

/// Groups views into levels: the region's level when the scan has level data, otherwise by
/// floor height (camera z minus camera height), a new level starting at every gap > 1.5 m.
pub fn view_levels(scan: &Scan) -> Vec<usize> {
    let region_levels: Vec<Option<i64>> = scan
        .views
        .iter()
        .map(|v| v.region.and_then(|r| scan.regions[r].level))
        .collect();
    if region_levels.iter().all(Option::is_some) && !scan.views.is_empty() {
        let mut distinct: Vec<i64> = region_levels.iter().flatten().copied().collect();
        distinct.sort_unstable();
        distinct.dedup();
        return region_levels
            .iter()
            .map(|l| distinct.binary_search(&l.unwrap_or(0)).unwrap_or(0))
            .collect();
    }
    let floor: Vec<f64> = scan
        .views
        .iter()
        .map(|v| v.position[2] - v.height.unwrap_or(1.5))
        .collect();
    let mut order: Vec<usize> = (0..floor.len()).collect();
    order.sort_by(|&a, &b| floor[a].total_cmp(&floor[b]));
    let mut level = vec![0; floor.len()];
    let mut current = 0;
    for w in 0..order.len() {
        if w > 0 && floor[order[w]] - floor[order[w - 1]] > 1.5 {
            current += 1;
        }
        level[order[w]] = current;
    }
    level
}

/// A perceptually ordered colour for t in [0, 1] (dark blue -> teal -> yellow, viridis-like).
fn colour(t: f64) -> String {
    const STOPS: [(f64, [f64; 3]); 5] = [
        (0.0, [68.0, 1.0, 84.0]),
        (0.25, [59.0, 82.0, 139.0]),
        (0.5, [33.0, 145.0, 140.0]),
        (0.75, [94.0, 201.0, 98.0]),
        (1.0, [253.0, 231.0, 37.0]),
    ];
    let t = t.clamp(0.0, 1.0);
    let i = STOPS
        .iter()
        .rposition(|(s, _)| *s <= t)
        .unwrap_or(0)
        .min(STOPS.len() - 2);
    let (s0, c0) = STOPS[i];
    let (s1, c1) = STOPS[i + 1];
    let f = (t - s0) / (s1 - s0);
    let c: Vec<u8> = (0..3)
        .map(|k| (c0[k] + (c1[k] - c0[k]) * f).round() as u8)
        .collect();
    format!("#{:02x}{:02x}{:02x}", c[0], c[1], c[2])
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// `text` cut with an ellipsis to about what `width` pixels hold at `font_size`: Helvetica's
/// characters average a little over half an em, so this errs towards cutting.
fn fit(text: &str, width: f64, font_size: f64) -> String {
    let most = (width / (0.56 * font_size)).max(1.0) as usize;
    if text.chars().count() <= most {
        return text.to_string();
    }
    let kept: String = text.chars().take(most.saturating_sub(1)).collect();
    format!("{}…", kept.trim_end())
}

fn star(cx: f64, cy: f64, r: f64) -> String {
    (0..10)
        .map(|i| {
            let rr = if i % 2 == 0 { r } else { r * 0.45 };
            let a = std::f64::consts::PI * (i as f64) / 5.0 - std::f64::consts::FRAC_PI_2;
            format!("{:.1},{:.1}", cx + rr * a.cos(), cy + rr * a.sin())
        })
        .collect::<Vec<_>>()
        .join(" ")
}

/// Writes the map.
pub fn write_map(spec: &MapSpec, out: &mut impl Write) -> std::io::Result<()> {
    let scan = spec.scan;
    let levels = view_levels(scan);
    let n_levels = levels.iter().max().map_or(1, |m| m + 1);
    let width = MARGIN + n_levels as f64 * (PANEL + MARGIN);
    let height = HEADER + PANEL + FOOTER;
    let p_max = spec
        .probabilities
        .iter()
        .flatten()
        .copied()
        .fold(0.0f32, f32::max)
        .max(f32::MIN_POSITIVE) as f64;
    let mass_max = spec
        .region_mass
        .iter()
        .copied()
        .fold(0.0f64, f64::max)
        .max(f64::MIN_POSITIVE);
    let rank_of: std::collections::HashMap<usize, usize> = spec
        .ranked
        .iter()
        .take(spec.numbered)
        .enumerate()
        .map(|(r, &v)| (v, r + 1))
        .collect();

    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{width:.0}" height="{height:.0}" viewBox="0 0 {width:.0} {height:.0}" font-family="Helvetica, Arial, sans-serif">"#
    );
    let _ = writeln!(s, r##"<rect width="100%" height="100%" fill="#ffffff"/>"##);
    // Cut to what the map's width holds (a conversation's title joins all its turns); the
    // whole text stays in a tooltip.
    let line = width - 2.0 * MARGIN;
    let title = format!("“{}”", spec.title);
    let _ = writeln!(
        s,
        r##"<text x="{MARGIN}" y="24" font-size="15" fill="#222"><title>{}</title>{}</text>"##,
        escape(&title),
        escape(&fit(&title, line, 15.0))
    );
    let mut subtitle = format!("scan {} · {} views", scan.id, scan.views.len());
    if let Some(note) = &spec.note {
        let _ = write!(subtitle, " · {note}");
    }
    let _ = writeln!(
        s,
        r##"<text x="{MARGIN}" y="44" font-size="12" fill="#555"><title>{}</title>{}</text>"##,
        escape(&subtitle),
        escape(&fit(&subtitle, line, 12.0))
    );

    for level in 0..n_levels {
        let members: Vec<usize> = (0..scan.views.len())
            .filter(|&v| levels[v] == level)
            .collect();
        let ox = MARGIN + level as f64 * (PANEL + MARGIN);
        let _ = writeln!(
            s,
            r##"<rect x="{ox:.1}" y="{HEADER:.1}" width="{PANEL:.1}" height="{PANEL:.1}" fill="#f7f7f4" stroke="#ccc"/>"##
        );
        if n_levels > 1 {
            let _ = writeln!(
                s,
                r##"<text x="{:.1}" y="{:.1}" font-size="12" fill="#555">level {}</text>"##,
                ox + 6.0,
                HEADER + 16.0,
                level
            );
        }
        if members.is_empty() {
            continue;
        }
        let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for &v in &members {
            let [x, y, _] = scan.views[v].position;
            (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
        }
        let span = (x1 - x0).max(y1 - y0).max(1.0);
        let inner = PANEL - 60.0;
        let scale = inner / span;
        let cx = ox + 30.0 + (inner - (x1 - x0) * scale) / 2.0;
        let cy = HEADER + 30.0 + (inner - (y1 - y0) * scale) / 2.0;
        // World y grows up; SVG y grows down.
        let to_svg = |x: f64, y: f64| (cx + (x - x0) * scale, cy + (y1 - y) * scale);
        let at = |v: usize| {
            let [x, y, _] = scan.views[v].position;
            to_svg(x, y)
        };
        // Rooms first, under everything: a region's box is larger than its views' extent,
        // so it is clipped to the panel.
        let mut on_level: Vec<usize> = members
            .iter()
            .filter_map(|&v| scan.views[v].region)
            .collect();
        on_level.sort_unstable();
        on_level.dedup();
        let _ = writeln!(
            s,
            r##"<clipPath id="panel{level}"><rect x="{ox:.1}" y="{HEADER:.1}" width="{PANEL:.1}" height="{PANEL:.1}"/></clipPath><g clip-path="url(#panel{level})">"##
        );
        for r in on_level {
            let mass = spec.region_mass.get(r).copied().unwrap_or(0.0);
            if mass <= 0.0 {
                continue;
            }
            let t = (mass / mass_max).clamp(0.0, 1.0);
            let [bx0, by0, _, bx1, by1, _] = scan.regions[r].bbox;
            let (left, top) = to_svg(bx0.min(bx1), by0.max(by1));
            let (w, h) = ((bx1 - bx0).abs() * scale, (by1 - by0).abs() * scale);
            let _ = writeln!(
                s,
                r##"<rect x="{left:.1}" y="{top:.1}" width="{w:.1}" height="{h:.1}" fill="{}" fill-opacity="{:.3}" stroke="none"><title>{}: room probability {mass:.4}</title></rect>"##,
                colour(t),
                0.08 + 0.42 * t,
                escape(scan.regions[r].name())
            );
        }
        let _ = writeln!(s, "</g>");
        for e in &scan.edges {
            if levels[e.a] == level && levels[e.b] == level {
                let ((ax, ay), (bx, by)) = (at(e.a), at(e.b));
                let _ = writeln!(
                    s,
                    r##"<line x1="{ax:.1}" y1="{ay:.1}" x2="{bx:.1}" y2="{by:.1}" stroke="#b8b8b8" stroke-width="1.2"/>"##
                );
            }
        }
        // Room names at the centroid of their views, under everything else.
        let mut rooms: std::collections::BTreeMap<usize, (f64, f64, usize)> = Default::default();
        for &v in &members {
            if let Some(r) = scan.views[v].region {
                let (x, y) = at(v);
                let e = rooms.entry(r).or_insert((0.0, 0.0, 0));
                (e.0, e.1, e.2) = (e.0 + x, e.1 + y, e.2 + 1);
            }
        }
        for (r, (x, y, n)) in rooms {
            let _ = writeln!(
                s,
                r##"<text x="{:.1}" y="{:.1}" font-size="10" fill="#9a9a9a" text-anchor="middle">{}</text>"##,
                x / n as f64,
                y / n as f64 + 16.0,
                escape(scan.regions[r].name())
            );
        }
        // Faint views first so the likely ones are drawn on top.
        let mut order = members.clone();
        order.sort_by(|&a, &b| {
            let pa = spec.probabilities[a].unwrap_or(-1.0);
            let pb = spec.probabilities[b].unwrap_or(-1.0);
            pa.total_cmp(&pb)
        });
        for v in order {
            let (x, y) = at(v);
            let id = escape(&scan.views[v].id);
            match spec.probabilities[v] {
                None => {
                    let _ = writeln!(
                        s,
                        r##"<circle cx="{x:.1}" cy="{y:.1}" r="3" fill="none" stroke="#999" stroke-dasharray="2,1" data-view="{id}"><title>{id}: no vector</title></circle>"##
                    );
                }
                Some(p) => {
                    let t = (p as f64 / p_max).sqrt();
                    let r = 3.0 + 15.0 * t;
                    let (stroke, sw) = if rank_of.contains_key(&v) {
                        ("#d62728", 2.2)
                    } else {
                        ("#ffffff", 0.8)
                    };
                    let rank = rank_of
                        .get(&v)
                        .map_or(String::new(), |r| format!(r#" data-rank="{r}""#));
                    let _ = writeln!(
                        s,
                        r##"<circle cx="{x:.1}" cy="{y:.1}" r="{r:.1}" fill="{}" fill-opacity="0.9" stroke="{stroke}" stroke-width="{sw}" data-view="{id}" data-p="{p:.6}"{rank}><title>{id}: p = {p:.4}</title></circle>"##,
                        colour(t)
                    );
                }
            }
        }
        for &v in spec.ranked.iter().take(spec.numbered) {
            if levels[v] != level {
                continue;
            }
            let (x, y) = at(v);
            let rank = rank_of[&v];
            let _ = writeln!(
                s,
                r##"<text x="{:.1}" y="{:.1}" font-size="13" font-weight="bold" fill="#d62728" stroke="#fff" stroke-width="3" paint-order="stroke">{rank}</text>"##,
                x + 10.0,
                y - 10.0
            );
        }
        if let Some(t) = spec.target.filter(|&t| levels[t] == level) {
            let (x, y) = at(t);
            let _ = writeln!(
                s,
                r##"<polygon points="{}" fill="#ff7f0e" stroke="#000" stroke-width="1"><title>target {}</title></polygon>"##,
                star(x, y, 9.0),
                escape(&scan.views[t].id)
            );
        }
        // Scale bar: the largest round length that fits a quarter of the panel.
        let metres = [50.0, 20.0, 10.0, 5.0, 2.0, 1.0, 0.5]
            .into_iter()
            .find(|m| m * scale <= PANEL / 4.0)
            .unwrap_or(0.5);
        let bar = metres * scale;
        let (bx, by) = (ox + 12.0, HEADER + PANEL - 14.0);
        let _ = writeln!(
            s,
            r##"<line x1="{bx:.1}" y1="{by:.1}" x2="{:.1}" y2="{by:.1}" stroke="#333" stroke-width="2"/><text x="{:.1}" y="{:.1}" font-size="10" fill="#333">{metres} m</text>"##,
            bx + bar,
            bx + bar + 4.0,
            by + 3.0
        );
    }
    // Legend: a colour ramp (rects, so the only circles are views), star and numbers.
    let ly = HEADER + PANEL + 18.0;
    for i in 0..20 {
        let _ = writeln!(
            s,
            r##"<rect x="{:.1}" y="{ly:.1}" width="6" height="10" fill="{}"/>"##,
            MARGIN + i as f64 * 6.0,
            colour(i as f64 / 19.0)
        );
    }
    let _ = writeln!(
        s,
        r##"<text x="{:.1}" y="{:.1}" font-size="11" fill="#333">probability: circle area and colour, relative to the best view (p = {:.3})</text>"##,
        MARGIN + 128.0,
        ly + 9.0,
        p_max
    );
    // Two lines: one would run past a one-level map's width.
    let _ = writeln!(
        s,
        r##"<text x="{MARGIN:.1}" y="{:.1}" font-size="11" fill="#333">red numbers: the top {} guesses · star: the target · grey lines: navigable edges</text>"##,
        ly + 24.0,
        spec.numbered
    );
    let _ = writeln!(
        s,
        r##"<text x="{MARGIN:.1}" y="{:.1}" font-size="11" fill="#333">dashed: no vector · shaded boxes: rooms, by probability mass</text>"##,
        ly + 38.0,
    );
    let _ = writeln!(s, "</svg>");
    out.write_all(s.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{Edge, View};

    #[test]
    fn one_circle_per_view_and_a_star() {
        let scan = Scan {
            id: "S".into(),
            records: 3,
            views: (0..3)
                .map(|i| View {
                    id: format!("v{i}"),
                    record: i,
                    position: [i as f64 * 2.0, 1.0, 1.5],
                    height: Some(1.5),
                    region: None,
                })
                .collect(),
            edges: vec![Edge {
                a: 0,
                b: 1,
                length: 2.0,
            }],
            levels: vec![],
            regions: vec![],
            objects: Vec::new(),
            sight: Vec::new(),
            region_source: None,
        };
        let mut out = Vec::new();
        let spec = MapSpec {
            scan: &scan,
            probabilities: &[Some(0.7), Some(0.3), None],
            ranked: &[0, 1],
            numbered: 2,
            target: Some(1),
            title: "a <bed>",
            note: None,
            region_mass: &[],
        };
        write_map(&spec, &mut out).unwrap();
        let svg = String::from_utf8(out).unwrap();
        assert_eq!(svg.matches("<circle").count(), 3);
        assert_eq!(svg.matches("<polygon").count(), 1);
        assert!(svg.contains("a &lt;bed&gt;"));
        assert_eq!(svg.matches("data-view=").count(), 3);
        // A title longer than the map is wide is cut, and kept whole in its tooltip.
        let long = "there is a sofa by the window and a lamp ".repeat(4);
        let mut out = Vec::new();
        write_map(
            &MapSpec {
                title: &long,
                ..spec
            },
            &mut out,
        )
        .unwrap();
        let svg = String::from_utf8(out).unwrap();
        let line = svg.lines().find(|l| l.contains(r#"y="24""#)).unwrap();
        let shown = line
            .rsplit("</title>")
            .next()
            .unwrap()
            .trim_end_matches("</text>");
        assert!(shown.ends_with('…'), "{shown}");
        let holds = ((MARGIN + PANEL + MARGIN - 2.0 * MARGIN) / (0.56 * 15.0)) as usize;
        assert!(
            shown.chars().count() <= holds,
            "{} > {holds}",
            shown.chars().count()
        );
        assert!(line.contains(&format!("<title>“{long}”</title>")), "{line}");
        assert!(svg.contains(r#"data-view="v0" data-p="0.700000" data-rank="1""#));
    }

    #[test]
    fn levels_split_on_floor_gaps() {
        let mk = |z: f64| View {
            id: String::new(),
            record: 0,
            position: [0.0, 0.0, z],
            height: Some(1.5),
            region: None,
        };
        let scan = Scan {
            id: "S".into(),
            records: 3,
            views: vec![mk(1.5), mk(4.6), mk(1.6)],
            edges: vec![],
            levels: vec![],
            regions: vec![],
            objects: Vec::new(),
            sight: Vec::new(),
            region_source: None,
        };
        assert_eq!(view_levels(&scan), vec![0, 1, 0]);
    }
}
