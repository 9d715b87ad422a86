//! What a building's own annotation says is in each room: its `.house` objects (category
//! names and region) and its regions' room types, read for a phrase ("a piano", "the
//! kitchen"). The visibility curves of a calibration that has them weigh this beside the
//! phrase's CLIP score ([`super::calibration`]); it is the building's knowledge, which real
//! Matterport3D scans have too, not a guess of the model's.
use crate::dataset::Scan;

use super::calibration::{Placement, Visibility};

/// For each view of `scan`, where the annotation places what `phrase` names: in the view's
/// room when an object of that category (its raw name or its mpcat40 category) is in the
/// view's region, the nearest of them so many metres away (horizontally, centre to
/// panorama), or when the region is of that room type (0 m: the person is in it). `None`
/// when the scan has no annotated objects (its annotation cannot tell).
pub fn placements(scan: &Scan, phrase: &str) -> Option<Vec<Placement>> {
    if scan.objects.is_empty() {
        return None;
    }
    let names = Visibility::candidates(phrase);
    let matches = |name: &str| {
        let name = name.to_lowercase().replace('_', " ");
        names.contains(&name)
    };
    let room_type: Vec<bool> = (0..scan.regions.len())
        .map(|r| matches(scan.regions[r].name()))
        .collect();
    let named: Vec<&crate::dataset::ScanObject> = scan
        .objects
        .iter()
        .filter(|o| {
            o.name.as_deref().is_some_and(matches) || o.mpcat40.as_deref().is_some_and(matches)
        })
        .collect();
    Some(
        scan.views
            .iter()
            .map(|v| {
                let Some(r) = v.region else {
                    return Placement::OUTSIDE;
                };
                if room_type[r] {
                    return Placement::inside(0.0);
                }
                named
                    .iter()
                    .filter(|o| o.region == Some(r))
                    .map(|o| (o.position[0] - v.position[0]).hypot(o.position[1] - v.position[1]))
                    .min_by(f64::total_cmp)
                    .map_or(Placement::OUTSIDE, Placement::inside)
            })
            .collect(),
    )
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
            },
            ScanObject {
                region: Some(1),
                name: Some("coffee table".into()),
                mpcat40: Some("chest_of_drawers".into()),
                position: [0.0; 3],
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
        assert_eq!(
            placements(&scan, "a kitchen").unwrap()[2],
            Placement::inside(0.0)
        );
        assert_eq!(at[2], Placement::OUTSIDE);
    }
}
