//! Which yes/no question best tells the remaining candidates apart: the expected information
//! gain of asking whether a thing is visible, over the current posterior.
//!
//! With p the posterior over a scan's views and q(v) the probability that the thing is
//! visible from v (the calibration's visibility curve, [`super::calibration`]):
//!
//! ```text
//! p_yes = Σ_v p(v) q(v)
//! p(v | yes) = p(v) q(v) / p_yes        p(v | no) = p(v) (1 − q(v)) / (1 − p_yes)
//! gain = H(p) − [p_yes H(p | yes) + (1 − p_yes) H(p | no)]      (bits)
//! ```
//!
//! which is the mutual information between the answer and the view. When the answer is
//! ambiguous between rooms, the question that separates rooms is what helps the person, so
//! the gain is taken over the room posterior instead (the views' masses summed per room; a
//! view without a room is a room of its own). Pure arithmetic: nothing here encodes or reads.
//!
//! What can be asked about a building ([`vocabulary`]) and each question's q over its views
//! ([`Question::new`], from the phrase's CLIP scores through the same curve a "yes" is
//! weighed by) are computed once per scan, the phrases' text vectors stored by `vlloc index`
//! ([`phrases`] is what it encodes); [`rank`] then orders them for a posterior.
use super::calibration::Calibration;
use super::evidence::{self, Polarity, Term};
use crate::dataset::Scan;

/// A yes/no question about one building: is this thing in view (or: is this the room)?
#[derive(Debug, Clone, PartialEq)]
pub struct Question {
    /// The category, as facts.jsonl and the `.house` file name it ("piano", "kitchen").
    pub category: String,
    /// How a person says it ("a piano").
    pub phrase: String,
    /// It asks for a room type ("Are you in a kitchen?").
    pub is_room: bool,
    /// q(v): the probability of a yes at each of the scan's views (0 where a view has no
    /// vector).
    pub q: Vec<f64>,
}

impl Question {
    /// The question about `category`, its q from the phrase's scores at the scan's views
    /// (`cosines[v]`) through the curve a yes is weighed by (annotated where the scan's
    /// annotation can tell); None when the calibration has no curve for it.
    pub fn new(
        category: &str,
        cosines: Vec<Option<f32>>,
        calibration: &Calibration,
        scan: &Scan,
    ) -> Option<Question> {
        let phrase = evidence::phrase_of(category);
        let present = Term::new(Polarity::Present, &phrase, 0.0, Some(calibration))?;
        let ln_q = evidence::log_likelihoods(&[cosines], &[present], scan);
        let q = ln_q[0].iter().map(|l| l.map_or(0.0, f64::exp)).collect();
        Some(Question {
            is_room: is_room_type(category),
            category: category.to_string(),
            phrase,
            q,
        })
    }

    /// Whether a query whose text is `said` already names the thing (then it is not asked).
    pub fn is_named_in(&self, said: &str) -> bool {
        said.to_lowercase().contains(&self.category.to_lowercase())
    }

    /// How it is asked: "Do you see a piano?", "Are you in a kitchen?".
    pub fn text(&self) -> String {
        if self.is_room {
            format!("Are you in {}?", self.phrase)
        } else {
            format!("Do you see {}?", self.phrase)
        }
    }
}

/// Whether `name` is a Matterport room type ("kitchen").
pub fn is_room_type(name: &str) -> bool {
    crate::dataset::REGION_LABELS
        .iter()
        .any(|(_, label)| label.eq_ignore_ascii_case(name))
}

/// The most things a building's questions are about: far more distinct categories than a
/// Matterport3D house annotates, so that a `.house` file naming millions of them costs
/// bounded time to index and to ask about.
pub const MAX_VOCABULARY: usize = 2048;

/// The longest name asked about (as facts.jsonl's); a longer one is left out.
pub const MAX_NAME_CHARS: usize = crate::dataset::facts::MAX_NAME_CHARS;

/// What can be asked about in `scan`: its annotated objects' categories (raw and mpcat40
/// names, without the catch-alls) and its room types when it has objects, else the
/// categories the calibration has curves for (none without one); sorted, without repeats.
/// Past [`MAX_VOCABULARY`] names, the most often annotated are kept (ties by name); names
/// over [`MAX_NAME_CHARS`] are left out.
pub fn vocabulary(scan: &Scan, calibration: Option<&Calibration>) -> Vec<String> {
    const CATCH_ALLS: [&str; 7] = [
        "misc",
        "objects",
        "void",
        "wall",
        "floor",
        "ceiling",
        "unlabeled",
    ];
    let mut names: Vec<String> = if scan.objects.is_empty() {
        calibration
            .map(|c| c.visibility.categories.keys().cloned().collect())
            .unwrap_or_default()
    } else {
        scan.objects
            .iter()
            .flat_map(|o| [o.name.clone(), o.mpcat40.clone()])
            .flatten()
            .map(|n| n.replace('_', " "))
            .chain(scan.regions.iter().map(|r| r.name().to_string()))
            .collect()
    };
    names.retain(|n| {
        !CATCH_ALLS.contains(&n.to_lowercase().as_str())
            && !n.trim().is_empty()
            && n.chars().count() <= MAX_NAME_CHARS
    });
    names.sort();
    let mut counted: Vec<(usize, String)> = Vec::new();
    for name in names {
        match counted.last_mut() {
            Some((count, last)) if *last == name => *count += 1,
            _ => counted.push((1, name)),
        }
    }
    if counted.len() > MAX_VOCABULARY {
        counted.sort_by(|a, b| b.0.cmp(&a.0).then_with(|| a.1.cmp(&b.1)));
        counted.truncate(MAX_VOCABULARY);
        counted.sort_by(|a, b| a.1.cmp(&b.1));
    }
    counted.into_iter().map(|(_, name)| name).collect()
}

/// Each of `scan`'s [`vocabulary`] with the phrase a question about it says (and whose
/// text vector it is scored by): (category, phrase).
pub fn phrases(scan: &Scan, calibration: Option<&Calibration>) -> Vec<(String, String)> {
    vocabulary(scan, calibration)
        .into_iter()
        .map(|name| {
            let phrase = evidence::phrase_of(&name);
            (name, phrase)
        })
        .collect()
}

/// The phrases of every question about `scans` ([`phrases`]), sorted, each once: what
/// `vlloc index` encodes for the buildings it commits.
pub fn phrases_of_buildings<'a>(
    scans: impl IntoIterator<Item = &'a Scan>,
    calibration: Option<&Calibration>,
) -> Vec<String> {
    let mut all: Vec<String> = scans
        .into_iter()
        .flat_map(|scan| phrases(scan, calibration))
        .map(|(_, phrase)| phrase)
        .collect();
    all.sort();
    all.dedup();
    all
}

/// The questions worth asking over the posterior `p` (over the scan's views; `rooms` as in
/// [`expected_gain`]), best first: (index into `questions`, gain in bits, p_yes), those that
/// tell nothing left out, ties by category.
pub fn rank(questions: &[Question], p: &[f64], rooms: Option<&[usize]>) -> Vec<(usize, f64, f64)> {
    let mut ranked: Vec<(usize, f64, f64)> = questions
        .iter()
        .enumerate()
        .map(|(i, question)| {
            let (gain, p_yes) = expected_gain(p, &question.q, rooms);
            (i, gain, p_yes)
        })
        .filter(|&(_, gain, _)| gain > 1e-9)
        .collect();
    ranked.sort_by(|a, b| {
        b.1.total_cmp(&a.1)
            .then_with(|| questions[a.0].category.cmp(&questions[b.0].category))
    });
    ranked
}

/// The expected information gain, in bits, of asking about a thing visible from view v with
/// probability `q[v]`, over the posterior `p` (over views, or over the views' rooms when
/// `rooms` gives each view's room index); and p_yes.
pub fn expected_gain(p: &[f64], q: &[f64], rooms: Option<&[usize]>) -> (f64, f64) {
    let p_yes: f64 = p.iter().zip(q).map(|(p, q)| p * q).sum();
    let (yes, no): (Vec<f64>, Vec<f64>) =
        p.iter().zip(q).map(|(p, q)| (p * q, p * (1.0 - q))).unzip();
    let grouped = |w: &[f64]| -> Vec<f64> {
        match rooms {
            None => w.to_vec(),
            Some(rooms) => {
                let n = rooms.iter().max().map_or(0, |m| m + 1);
                let mut out = vec![0.0; n];
                for (room, x) in rooms.iter().zip(w) {
                    out[*room] += x;
                }
                out
            }
        }
    };
    // p_yes·H(p | yes) + p_no·H(p | no) = E(p·q) + E(p·(1 − q)) − H(p_yes), with E the
    // Σ −w log w of unnormalised masses.
    let prior = entropy(&grouped(p));
    let expected_after =
        entropy(&grouped(&yes)) + entropy(&grouped(&no)) - binary_entropy_mass(p_yes);
    let gain = prior - expected_after;
    (gain.max(0.0), p_yes)
}

/// Σ −w log₂ w over masses w (0 log 0 = 0); for a distribution, its entropy.
pub fn entropy(w: &[f64]) -> f64 {
    w.iter().filter(|&&x| x > 0.0).map(|&x| -x * x.log2()).sum()
}

/// −a log₂ a − (1 − a) log₂ (1 − a), the entropy of the answer itself.
fn binary_entropy_mass(a: f64) -> f64 {
    entropy(&[a, 1.0 - a])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_vocabulary_is_bounded_keeping_the_most_annotated_things() {
        let object = |name: &str| crate::dataset::ScanObject {
            region: None,
            name: Some(name.to_string()),
            mpcat40: Some("misc".into()),
            position: [0.0; 3],
            half_extents: None,
            axes: None,
        };
        let mut scan = Scan {
            id: "S".into(),
            records: 0,
            views: Vec::new(),
            edges: Vec::new(),
            levels: Vec::new(),
            regions: Vec::new(),
            objects: (0..MAX_VOCABULARY + 10)
                .map(|i| object(&format!("thing {i:05}")))
                .collect(),
            sight: Vec::new(),
            region_source: None,
        };
        scan.objects.extend((0..3).map(|_| object("zither")));
        scan.objects.push(object("Misc"));
        scan.objects
            .extend((0..5).map(|_| object(&"x".repeat(MAX_NAME_CHARS + 1))));
        let names = vocabulary(&scan, None);
        assert_eq!(names.len(), MAX_VOCABULARY);
        assert!(names.windows(2).all(|w| w[0] < w[1]), "sorted, once each");
        assert_eq!(
            names.last().unwrap(),
            "zither",
            "the most annotated is kept"
        );
        assert_eq!(names[0], "thing 00000", "then by name");
        assert!(!names.iter().any(|n| n.eq_ignore_ascii_case("misc")));
        assert!(names.iter().all(|n| n.len() <= MAX_NAME_CHARS));
        // Under the bound, every name once.
        scan.objects.truncate(5);
        assert_eq!(vocabulary(&scan, None).len(), 5);
    }

    /// The gain by its definition: the entropies of the normalised posteriors.
    fn by_definition(p: &[f64], q: &[f64]) -> f64 {
        let p_yes: f64 = p.iter().zip(q).map(|(p, q)| p * q).sum();
        let yes: Vec<f64> = p.iter().zip(q).map(|(p, q)| p * q / p_yes).collect();
        let no: Vec<f64> = p
            .iter()
            .zip(q)
            .map(|(p, q)| p * (1.0 - q) / (1.0 - p_yes))
            .collect();
        entropy(p) - (p_yes * entropy(&yes) + (1.0 - p_yes) * entropy(&no))
    }

    #[test]
    fn the_gain_is_the_drop_in_entropy_expected_over_the_answers() {
        let p = [0.4, 0.3, 0.2, 0.1];
        for q in [
            [0.9, 0.1, 0.5, 0.2],
            [0.5, 0.5, 0.5, 0.5],
            [0.99, 0.01, 0.99, 0.01],
        ] {
            let (gain, p_yes) = expected_gain(&p, &q, None);
            assert!((gain - by_definition(&p, &q)).abs() < 1e-12, "{q:?}");
            assert!((p_yes - p.iter().zip(&q).map(|(p, q)| p * q).sum::<f64>()).abs() < 1e-15);
        }
        // A thing visible everywhere alike tells nothing; one that splits the mass in half
        // with certainty tells one bit.
        assert!(expected_gain(&p, &[0.5; 4], None).0 < 1e-12);
        let (one_bit, _) = expected_gain(&[0.25; 4], &[1.0, 1.0, 0.0, 0.0], None);
        assert!((one_bit - 1.0).abs() < 1e-12);
    }

    fn question(category: &str, q: &[f64]) -> Question {
        Question {
            category: category.into(),
            phrase: format!("a {category}"),
            is_room: false,
            q: q.to_vec(),
        }
    }

    #[test]
    fn the_question_that_splits_two_equal_rooms_ranks_first() {
        // Two rooms of two views each, equally likely: a bathtub only in room 1 splits them;
        // a lamp in every view, and a door in none, tell nothing and are not offered.
        let p = [0.25; 4];
        let rooms = [0, 0, 1, 1];
        let questions = [
            question("lamp", &[0.9; 4]),
            question("door", &[0.0; 4]),
            question("towel", &[0.6, 0.4, 0.6, 0.4]),
            question("bathtub", &[0.05, 0.05, 0.95, 0.95]),
        ];
        let ranked = rank(&questions, &p, Some(&rooms));
        let order: Vec<&str> = ranked
            .iter()
            .map(|r| questions[r.0].category.as_str())
            .collect();
        assert_eq!(
            order,
            ["bathtub"],
            "within-room questions tell nothing about rooms"
        );
        let over_views = rank(&questions, &p, None);
        let order: Vec<&str> = over_views
            .iter()
            .map(|r| questions[r.0].category.as_str())
            .collect();
        assert_eq!(order, ["bathtub", "towel"]);
        assert!((over_views[0].2 - 0.5).abs() < 1e-12, "p_yes");
    }

    #[test]
    fn over_rooms_a_question_inside_one_room_tells_nothing() {
        // Views 0, 1 in room 0; views 2, 3 in room 1.
        let p = [0.25; 4];
        let rooms = [0, 0, 1, 1];
        let (within, _) = expected_gain(&p, &[1.0, 0.0, 1.0, 0.0], Some(&rooms));
        assert!(within < 1e-12, "{within}");
        let (between, _) = expected_gain(&p, &[1.0, 1.0, 0.0, 0.0], Some(&rooms));
        assert!((between - 1.0).abs() < 1e-12);
        let (views, _) = expected_gain(&p, &[1.0, 0.0, 1.0, 0.0], None);
        assert!((views - 1.0).abs() < 1e-12, "over views it splits in half");
    }
}
