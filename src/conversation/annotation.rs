//! What a building's own annotation says is in each room: its `.house` objects (category
//! names and region) and its regions' room types, read for a phrase ("a piano", "the
//! kitchen"). The visibility curves of a calibration that has them weigh this beside the
//! phrase's CLIP score ([`super::calibration`]); it is the building's knowledge, which real
//! Matterport3D scans have too, not a guess of the model's.
use crate::dataset::Scan;

use super::calibration::Visibility;

/// For each view of `scan`, whether the annotation puts what `phrase` names in the view's
/// room: an object of that category (its raw name or its mpcat40 category) in the view's
/// region, or a region of that room type. `None` when the scan has no annotated objects (its
/// annotation cannot tell).
pub fn in_room(scan: &Scan, phrase: &str) -> Option<Vec<bool>> {
    if scan.objects.is_empty() {
        return None;
    }
    let names = Visibility::candidates(phrase);
    let matches = |name: &str| {
        let name = name.to_lowercase().replace('_', " ");
        names.contains(&name)
    };
    let rooms: Vec<bool> = (0..scan.regions.len())
        .map(|r| {
            matches(scan.regions[r].name())
                || scan.objects.iter().any(|o| {
                    o.region == Some(r)
                        && (o.name.as_deref().is_some_and(matches)
                            || o.mpcat40.as_deref().is_some_and(matches))
                })
        })
        .collect();
    Some(
        scan.views
            .iter()
            .map(|v| v.region.is_some_and(|r| rooms[r]))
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
        assert_eq!(in_room(&scan, "a piano"), None, "no objects, no answer");
        scan.regions = vec![region(10, 'l'), region(11, 'k')];
        for (v, r) in [(0, Some(0)), (1, Some(0)), (2, Some(1)), (3, None)] {
            scan.views[v].region = r;
        }
        scan.objects = vec![
            ScanObject {
                region: Some(0),
                name: Some("Piano".into()),
                mpcat40: Some("furniture".into()),
                position: [0.0; 3],
            },
            ScanObject {
                region: Some(1),
                name: Some("coffee table".into()),
                mpcat40: Some("chest_of_drawers".into()),
                position: [0.0; 3],
            },
        ];
        let got = |p| in_room(&scan, p).unwrap();
        assert_eq!(got("a piano"), [true, true, false, false]);
        assert_eq!(got("pianos"), [true, true, false, false]);
        assert_eq!(got("coffee tables"), [false, false, true, false]);
        assert_eq!(got("a chest of drawers"), [false, false, true, false]);
        assert_eq!(got("the kitchen"), [false, false, true, false]);
        assert_eq!(got("a bathtub"), [false; 4]);
    }
}
