//! What a building's own annotation says about a named thing ("a piano", "the kitchen") at
//! each of its views: its `.house` objects (category names, region, centre, box size and the
//! way the box faces), its regions' room types and levels, and the connectivity file's lines
//! of sight between panoramas. The visibility curves of a calibration that has them weigh
//! this beside the phrase's CLIP score ([`super::calibration`]); it is the building's
//! knowledge, which real Matterport3D scans have too, not a guess of the model's.
//!
//! A thing in the view's room is seen more often the nearer and the larger it looks; one in
//! another room mostly through a doorway, which the annotation has no record of, but the
//! lines of sight do: a view that sees a panorama of the other room looks into it, and the
//! nearer that panorama stands to the thing, the likelier the thing is in view too.
use std::collections::HashMap;

use crate::dataset::{Scan, ScanObject, View};

use super::calibration::{BoxFaces, Placement, Visibility, apparent_size_of};

/// The box assumed for an object whose record gives no size (half a metre across: a chair),
/// and for every object of an index stored before sizes were (schema 4 and older).
pub const UNKNOWN_HALF_EXTENTS: [f64; 3] = [0.25; 3];

/// For each view of `scan`, where the annotation places what `phrase` names
/// ([`Placement`]): in the view's room when an object of that category (its raw name or its
/// mpcat40 category) is in the view's region, or when the region is of that room type (0 m:
/// the person is in it); else on the view's level when one is in another room of it, and in
/// sight when the view sees a panorama of such a room (in a scan with lines of sight; without
/// them, only in the view's room or not). `None` when the scan has no annotated objects (its
/// annotation cannot tell).
pub fn placements(scan: &Scan, phrase: &str) -> Option<Vec<Placement>> {
    if scan.objects.is_empty() {
        return None;
    }
    let candidates = Visibility::candidates(phrase);
    let matches = |name: &str| candidates.iter().any(|c| is_category(name, c));
    let room_type: Vec<bool> = (0..scan.regions.len())
        .map(|r| matches(scan.regions[r].name()))
        .collect();
    let named: Vec<Named> = scan
        .objects
        .iter()
        .filter(|o| {
            o.name.as_deref().is_some_and(matches) || o.mpcat40.as_deref().is_some_and(matches)
        })
        .map(|object| Named {
            object,
            faces: BoxFaces::new(
                object.half_extents.unwrap_or(UNKNOWN_HALF_EXTENTS),
                object.axes,
            ),
        })
        .collect();
    // Per region, its objects of the category; per view, the nearest of them in its own
    // room: what a view that has it in sight would look at.
    let mut in_region: Vec<Vec<&Named>> = vec![Vec::new(); scan.regions.len()];
    for o in &named {
        if let Some(r) = o.object.region.filter(|&r| r < in_region.len()) {
            in_region[r].push(o);
        }
    }
    let nearest_in_own_room: Vec<Option<f64>> = scan
        .views
        .iter()
        .map(|view| {
            let here = &in_region[view.region?];
            (!here.is_empty()).then(|| nearest(here, view))
        })
        .collect();
    // Regions of no known level are on no level: nothing tells that they share a floor.
    let mut on_each_level: HashMap<i64, Vec<&Named>> = HashMap::new();
    for o in &named {
        if let Some(level) = o
            .object
            .region
            .and_then(|r| scan.regions.get(r))
            .and_then(|region| region.level)
        {
            on_each_level.entry(level).or_default().push(o);
        }
    }
    let in_sight = SightLists::of(scan);
    Some(
        scan.views
            .iter()
            .enumerate()
            .map(|(v, view)| {
                let Some(r) = view.region else {
                    return Placement::OUTSIDE;
                };
                if room_type[r] {
                    return Placement::in_the_room();
                }
                let here = &in_region[r];
                if !here.is_empty() {
                    return Placement {
                        in_room: true,
                        distance_m: nearest(here, view),
                        apparent: largest_looking(here, view),
                        ..Placement::OUTSIDE
                    };
                }
                // Without lines of sight (an index stored before them, a connectivity file
                // without `visible`), "none in sight" would be a claim, not an absence of
                // knowledge: the thing is only not in the room, as the curve also knows it.
                if scan.sight.is_empty() {
                    return Placement::OUTSIDE;
                }
                let Some(level) = scan.regions[r].level else {
                    return Placement::OUTSIDE;
                };
                let on_level = |region: usize| scan.regions[region].level == Some(level);
                let Some(elsewhere) = on_each_level.get(&level) else {
                    return Placement::OUTSIDE;
                };
                // No object of it is in r, so a panorama in sight that has one in its own
                // room is in another room; one on another floor (up a stairwell) is left
                // out, as its things are.
                let in_sight_m = in_sight
                    .of_view(v)
                    .iter()
                    .filter(|&&j| scan.views[j].region.is_some_and(on_level))
                    .filter_map(|&j| nearest_in_own_room[j])
                    .min_by(f64::total_cmp);
                Placement {
                    on_level: true,
                    apparent: largest_looking(elsewhere, view),
                    in_sight_m,
                    ..Placement::OUTSIDE
                }
            })
            .collect(),
    )
}

/// Each view's views in sight ([`Scan::sight`], both ways), as one list: view v's are
/// `views[starts[v]..starts[v + 1]]`.
struct SightLists {
    starts: Vec<usize>,
    views: Vec<usize>,
}

impl SightLists {
    fn of(scan: &Scan) -> SightLists {
        let n = scan.views.len();
        let pairs = || scan.sight.iter().filter(|&&(a, b)| a < n && b < n);
        let mut starts = vec![0; n + 1];
        for &(a, b) in pairs() {
            starts[a + 1] += 1;
            starts[b + 1] += 1;
        }
        for v in 0..n {
            starts[v + 1] += starts[v];
        }
        let mut next = starts.clone();
        let mut views = vec![0; starts[n]];
        for &(a, b) in pairs() {
            views[next[a]] = b;
            next[a] += 1;
            views[next[b]] = a;
            next[b] += 1;
        }
        SightLists { starts, views }
    }

    fn of_view(&self, v: usize) -> &[usize] {
        &self.views[self.starts[v]..self.starts[v + 1]]
    }
}

/// An object of the phrase's category, with its box's faces.
struct Named<'a> {
    object: &'a ScanObject,
    faces: BoxFaces,
}

/// Metres from an object's centre to a panorama, horizontally.
fn horizontal_distance(o: &ScanObject, view: &View) -> f64 {
    (o.position[0] - view.position[0]).hypot(o.position[1] - view.position[1])
}

/// The horizontal distance from `view` to the nearest of `objects` (not empty).
fn nearest(objects: &[&Named], view: &View) -> f64 {
    objects
        .iter()
        .map(|o| horizontal_distance(o.object, view))
        .fold(f64::INFINITY, f64::min)
}

/// The [`apparent_size`] of the largest-looking of `objects` (not empty) from `view`'s
/// camera, in three dimensions, each box turned as its axes say.
fn largest_looking(objects: &[&Named], view: &View) -> f64 {
    let largest = objects
        .iter()
        .map(|o| {
            let offset = [0, 1, 2].map(|k| o.object.position[k] - view.position[k]);
            o.faces.squared_ratio(offset)
        })
        .fold(f64::NEG_INFINITY, f64::max);
    apparent_size_of(largest.sqrt())
}

/// Whether an annotation's `name` ("Coffee_Table") is the category `candidate` ("coffee
/// table", as [`Visibility::candidates`] gives it: lower case), underscores read as spaces.
fn is_category(name: &str, candidate: &str) -> bool {
    let mut a = name
        .chars()
        .flat_map(char::to_lowercase)
        .map(|c| if c == '_' { ' ' } else { c });
    let mut b = candidate.chars();
    loop {
        match (a.next(), b.next()) {
            (None, None) => return true,
            (Some(x), Some(y)) if x == y => {}
            _ => return false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::ScanObject;
    use crate::store::synthetic::chain_scan;

    fn region(index: i64, code: char) -> crate::dataset::house::Region {
        crate::dataset::house::Region {
            index,
            level: Some(0),
            code,
            position: [0.0; 3],
            bbox: [0.0; 6],
        }
    }

    #[test]
    fn a_phrase_is_in_the_rooms_whose_objects_or_type_it_names() {
        let mut scan = chain_scan("s", 4, 1.5, |i| format!("v{i}"));
        assert_eq!(placements(&scan, "a piano"), None, "no objects, no answer");
        scan.regions = vec![region(10, 'l'), region(11, 'k')];
        for (v, r) in [(0, Some(0)), (1, Some(0)), (2, Some(1)), (3, None)] {
            scan.views[v].region = r;
        }
        scan.objects = vec![
            ScanObject {
                region: Some(0),
                name: Some("Piano".into()),
                mpcat40: Some("furniture".into()),
                position: [3.0, 4.0, 1.0],
                half_extents: Some([0.8, 0.3, 0.5]),
                axes: None,
            },
            ScanObject {
                region: Some(1),
                name: Some("coffee table".into()),
                mpcat40: Some("chest_of_drawers".into()),
                position: [0.0; 3],
                half_extents: None,
                axes: None,
            },
        ];
        let in_room = |p| -> Vec<bool> {
            placements(&scan, p)
                .unwrap()
                .iter()
                .map(|at| at.in_room)
                .collect()
        };
        assert_eq!(in_room("a piano"), [true, true, false, false]);
        assert_eq!(in_room("pianos"), [true, true, false, false]);
        assert_eq!(in_room("coffee tables"), [false, false, true, false]);
        assert_eq!(in_room("a chest of drawers"), [false, false, true, false]);
        assert_eq!(in_room("the kitchen"), [false, false, true, false]);
        assert_eq!(in_room("a bathtub"), [false; 4]);
        // The piano at (3, 4): 5 m from view 0 at the origin, horizontally; the kitchen is
        // where a person in it stands.
        let at = placements(&scan, "a piano").unwrap();
        let origin = scan.views[0].position;
        let expected = (3.0 - origin[0]).hypot(4.0 - origin[1]);
        assert!((at[0].distance_m - expected).abs() < 1e-12, "{:?}", at[0]);
        // View 2, in the kitchen on the piano's level: a scan without lines of sight does
        // not tell whether it sees into the piano's room, so the piano is only not there.
        assert_eq!(at[2], Placement::OUTSIDE);
        assert_eq!(at[3], Placement::OUTSIDE, "a view in no room");
        // With lines of sight, none of which reach the piano's room: on the level, not in
        // sight.
        scan.sight = vec![(0, 1)];
        let at = placements(&scan, "a piano").unwrap();
        assert!(at[2].on_level && !at[2].in_room && at[2].in_sight_m.is_none());
        assert_eq!(
            placements(&scan, "a kitchen").unwrap()[2],
            Placement::in_the_room()
        );
    }

    #[test]
    fn a_thing_in_another_room_is_in_sight_through_the_panoramas_a_view_sees() {
        let mut scan = chain_scan("s", 4, 1.5, |i| format!("v{i}"));
        scan.regions = vec![region(10, 'l'), region(11, 'k'), region(12, 'b')];
        scan.regions[2].level = Some(1);
        for (v, r) in [(0, 0), (1, 0), (2, 1), (3, 2)] {
            scan.views[v].region = Some(r);
        }
        let piano = ScanObject {
            region: Some(0),
            name: Some("piano".into()),
            mpcat40: None,
            position: [0.0, 2.0, 1.0],
            half_extents: Some([0.8, 0.3, 0.5]),
            axes: None,
        };
        scan.objects = vec![piano.clone()];
        // View 2 (the kitchen) sees view 1 (the piano's room) and view 3 (upstairs).
        scan.sight = vec![(1, 2), (2, 3)];
        let at = placements(&scan, "a piano").unwrap();
        let view1 = scan.views[1].position;
        let expected = (0.0 - view1[0]).hypot(2.0 - view1[1]);
        assert_eq!(at[2].in_sight_m, Some(expected));
        assert!(at[2].on_level);
        assert_eq!(at[3], Placement::OUTSIDE, "another level");
        // Nearer things look larger, and so do larger ones.
        assert!(at[0].apparent > at[2].apparent, "{at:?}");
        scan.objects[0].half_extents = Some([1.6, 0.6, 1.0]);
        let larger = placements(&scan, "a piano").unwrap();
        assert!(larger[0].apparent > at[0].apparent);
        assert_eq!(larger[2].in_sight_m, at[2].in_sight_m, "sight is not size");
        // Without a size, the object counts as a box of UNKNOWN_HALF_EXTENTS.
        scan.objects[0].half_extents = None;
        let unknown = placements(&scan, "a piano").unwrap();
        scan.objects[0].half_extents = Some(UNKNOWN_HALF_EXTENTS);
        assert_eq!(unknown, placements(&scan, "a piano").unwrap());
    }
}
