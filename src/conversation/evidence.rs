//! A query's turns read into the evidence that is encoded and fused, and what each piece of
//! evidence says about a view.
//!
//! Each turn is read for negation first ([`super::negation::read`]: its clauses need the whole
//! utterance), then its positive text is split to fit the context ([`super::split`]). Every
//! piece is one text to encode, with a [`Polarity`]:
//!
//! - **for**: the text describes the place; its log-likelihood at view v is λ·s(v), the
//!   paper's softmax logit (λ = logit_scale / T);
//! - **against**: a phrase said to be absent ("a window"); its log-likelihood is
//!   ln(1 − q(phrase | v)), with q the model's calibrated visibility curve
//!   ([`super::calibration`]).
//!
//! A bare "no" answers a question, and without one asked it is no evidence: the caller is
//! told which turns were such answers ([`ReadTurns::unasked_answers`]).
//!
//! [`NegationMode`] exists for the controls of an evaluation: the same queries with the
//! negated clauses dropped, or embedded as written (which is what a reader that ignores
//! negation does, and counts a denial for what it denies).
use super::calibration::{Calibration, Logistic, Placement};
use super::negation;
use super::split::{Part, PartKind, split_to_fit};

/// How a piece of evidence bears on a view.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Polarity {
    /// The text describes the place.
    For,
    /// The text names something said to be absent.
    Against,
    /// The text names something a person said yes to seeing (a structured answer).
    Present,
}

impl Polarity {
    /// `for` or `against`, for JSON.
    pub fn as_str(self) -> &'static str {
        match self {
            Polarity::For => "for",
            Polarity::Against => "against",
            Polarity::Present => "present",
        }
    }
}

/// What is done with negation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum NegationMode {
    /// Read: negated phrases are evidence against (the engine's behaviour).
    #[default]
    Read,
    /// Negated clauses are left out; what the turn says is there still counts.
    Drop,
    /// Every turn is embedded as written, negation and all.
    Literal,
}

impl NegationMode {
    /// `read`, `drop` or `literal`.
    pub fn as_str(self) -> &'static str {
        match self {
            NegationMode::Read => "read",
            NegationMode::Drop => "drop",
            NegationMode::Literal => "literal",
        }
    }
}

impl std::str::FromStr for NegationMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "read" => Ok(NegationMode::Read),
            "drop" => Ok(NegationMode::Drop),
            "literal" => Ok(NegationMode::Literal),
            _ => Err(format!(
                "unknown negation mode {s:?}: read, drop or literal"
            )),
        }
    }
}

/// One piece of evidence: a text to encode.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Evidence {
    /// The turn it comes from (0-based).
    pub turn: usize,
    /// The text, how it came out of the turn, and its token count.
    pub part: Part,
    /// For or against.
    pub polarity: Polarity,
}

/// A query's turns as evidence.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ReadTurns {
    /// The pieces, in turn order; within a turn, what is there before what is not.
    pub evidence: Vec<Evidence>,
    /// Turns that are a bare "no" (or "no, there isn't"): an answer to a question that was
    /// not asked here, so no evidence.
    pub unasked_answers: Vec<usize>,
}

/// Reads every turn into evidence (see the module docs); `count_tokens` counts a text's
/// tokens as the encoder will (bos and eos included) and `context` is the encoder's limit.
///
/// `asked[k]`, where given, is the category vlloc asked about before turn k ("mirror" for
/// "Do you see a mirror?"): that turn is read as the reply ([`super::reply`]). A "no" ("no",
/// "I don't see one") is evidence against the asked thing; a "yes" is evidence that it is in
/// view (ln q, as a structured yes), with what follows the yes read as more description
/// unless it only restates the thing. Without a question asked, a bare "no" is no evidence
/// ([`ReadTurns::unasked_answers`]) and a "yes" is read as written.
pub fn read_turns(
    turns: &[String],
    asked: &[Option<String>],
    mode: NegationMode,
    context: usize,
    count_tokens: impl Fn(&str) -> usize,
) -> ReadTurns {
    let mut out = ReadTurns::default();
    for (turn, utterance) in turns.iter().enumerate() {
        let asked = asked.get(turn).and_then(Option::as_deref);
        let reading = (mode != NegationMode::Literal).then(|| negation::read(utterance));
        let mut positive = reading.as_ref().map_or(utterance.as_str(), |r| &r.positive);
        let mut seen = None;
        if let (Some(category), Some(r)) = (asked, &reading)
            && !r.negated_answer
            && let Some(rest) = super::reply::affirmation(positive)
        {
            seen = Some(phrase_of(category));
            positive = if super::reply::restates(rest, category) {
                ""
            } else {
                rest
            };
        }
        if let Some(phrase) = seen {
            out.evidence.push(phrase_evidence(
                turn,
                phrase,
                Polarity::Present,
                context,
                &count_tokens,
            ));
        }
        if !positive.trim().is_empty() {
            for part in split_to_fit(positive, context, &count_tokens) {
                out.evidence.push(Evidence {
                    turn,
                    part,
                    polarity: Polarity::For,
                });
            }
        }
        let Some(reading) = reading else { continue };
        let mut negated = reading.negated;
        if reading.negated_answer {
            match asked {
                // The asked thing is what the "no" denies (once, if it was also named).
                Some(category) => {
                    let phrase = phrase_of(category);
                    negated.retain(|p| *p != phrase);
                    negated.insert(0, phrase);
                }
                None => out.unasked_answers.push(turn),
            }
        }
        if mode == NegationMode::Drop {
            continue;
        }
        for phrase in negated {
            out.evidence.push(phrase_evidence(
                turn,
                phrase,
                Polarity::Against,
                context,
                &count_tokens,
            ));
        }
    }
    out
}

/// A phrase said to be or not to be in view, as a piece of evidence.
fn phrase_evidence(
    turn: usize,
    phrase: String,
    polarity: Polarity,
    context: usize,
    count_tokens: impl Fn(&str) -> usize,
) -> Evidence {
    let tokens = count_tokens(&phrase);
    Evidence {
        turn,
        part: Part {
            text: phrase,
            kind: PartKind::Whole,
            tokens,
            // A phrase is a few words; one over the context is cut by the encoder.
            clause_exceeds_context: tokens > context,
        },
        polarity,
    }
}

/// The terms of a query's pieces (polarity and text, in order) at λ = `scale` (the
/// logit scale over the caller's temperature): several descriptions are fused at the
/// calibration's turn temperature, one alone at the paper's. None when a piece is against
/// and there is no calibration to weigh it.
pub fn terms<'a>(
    pieces: impl Iterator<Item = (Polarity, &'a str)> + Clone,
    scale: f64,
    calibration: Option<&Calibration>,
) -> Option<Vec<Term>> {
    let descriptions = pieces.clone().filter(|p| p.0 == Polarity::For).count();
    let turn_temperature = match calibration {
        Some(c) if descriptions > 1 => c.turn_temperature,
        _ => 1.0,
    };
    pieces
        .map(|(polarity, text)| Term::new(polarity, text, scale / turn_temperature, calibration))
        .collect()
}

/// The phrase a person's "there is no {name}" is read into ("a piano", "windows"): how a
/// category is phrased for its visibility curve, when fitted and when asked about.
pub fn phrase_of(name: &str) -> String {
    negation::read(&format!("there is no {name}"))
        .negated
        .into_iter()
        .next()
        .unwrap_or_else(|| format!("a {name}"))
}

/// Each piece's log-likelihood of each view of `scan` from its scores there (None where a
/// view has none): `per_part[k][v]` is piece k's cosine with view v.
pub fn log_likelihoods(
    per_part: &[Vec<Option<f32>>],
    terms: &[Term],
    scan: &crate::dataset::Scan,
) -> Vec<Vec<Option<f64>>> {
    per_part
        .iter()
        .zip(terms)
        .map(|(scores, term)| {
            let placed = term.annotated(scan);
            scores
                .iter()
                .enumerate()
                .map(|(v, s)| {
                    let at = placed.as_ref().and_then(|p| p.get(v).copied());
                    s.map(|s| term.log_likelihood(s, at))
                })
                .collect()
        })
        .collect()
}

/// What one piece of evidence says about a view, given its score there.
#[derive(Debug, Clone, PartialEq)]
pub enum Term {
    /// λ·s: a description's softmax logit.
    For {
        /// λ = logit_scale / T.
        scale: f64,
    },
    /// ln(1 − q) for a phrase said to be absent, ln q for a structured yes.
    Visible {
        /// The phrase ("a window").
        phrase: String,
        /// A yes (the thing is in view); else it is said to be absent.
        seen: bool,
        /// Its curve of the score alone.
        curve: Logistic,
        /// Its curve of the score and the building's annotation, when the calibration has
        /// one; used in the scans whose annotation can tell ([`Term::annotated`]).
        annotated: Option<Logistic>,
    },
}

impl Term {
    /// The term of a piece of evidence: `scale` for what is there, the phrase's curves for
    /// what is said to be or not to be in view (None for that without a calibration).
    pub fn new(
        polarity: Polarity,
        text: &str,
        scale: f64,
        calibration: Option<&Calibration>,
    ) -> Option<Term> {
        if polarity == Polarity::For {
            return Some(Term::For { scale });
        }
        calibration.map(|c| Term::Visible {
            phrase: text.to_string(),
            seen: polarity == Polarity::Present,
            curve: *c.visibility.curve(text),
            annotated: c.annotated.as_ref().map(|a| *a.curve(text)),
        })
    }

    /// For a phrase with an annotated curve, where the scan's annotation places its thing at
    /// each view ([`super::annotation::placements`]); None otherwise (or when the scan has no
    /// annotated objects).
    pub fn annotated(&self, scan: &crate::dataset::Scan) -> Option<Vec<Placement>> {
        match self {
            Term::Visible {
                phrase,
                annotated: Some(_),
                ..
            } => super::annotation::placements(scan, phrase),
            _ => None,
        }
    }

    /// The log-likelihood (up to a constant) of a view with score `s`; `at` is the
    /// annotation's word on it, where [`Term::annotated`] gave one.
    pub fn log_likelihood(&self, s: f32, at: Option<Placement>) -> f64 {
        match self {
            Term::For { scale } => scale * f64::from(s),
            Term::Visible {
                seen,
                curve,
                annotated,
                ..
            } => {
                let (curve, at) = match (annotated, at) {
                    (Some(annotated), Some(at)) => (annotated, at),
                    _ => (curve, Placement::OUTSIDE),
                };
                if *seen {
                    curve.log_present(f64::from(s), at)
                } else {
                    curve.log_absent(f64::from(s), at)
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conversation::calibration::{FittedOn, Visibility};

    fn words(t: &str) -> usize {
        t.split_whitespace().count() + 2
    }

    fn texts(r: &ReadTurns) -> Vec<(usize, &str, Polarity)> {
        r.evidence
            .iter()
            .map(|e| (e.turn, e.part.text.as_str(), e.polarity))
            .collect()
    }

    #[test]
    fn a_turn_without_negation_is_one_piece_for_unchanged() {
        let turns = vec!["I'm in a bedroom with a lamp.".to_string()];
        for mode in [
            NegationMode::Read,
            NegationMode::Drop,
            NegationMode::Literal,
        ] {
            let r = read_turns(&turns, &[], mode, 77, words);
            assert_eq!(texts(&r), [(0, turns[0].as_str(), Polarity::For)]);
            assert_eq!(r.evidence[0].part.kind, PartKind::Whole);
            assert!(r.unasked_answers.is_empty());
        }
    }

    #[test]
    fn negated_phrases_are_against_dropped_or_kept_as_written_by_mode() {
        let turns = vec![
            "A bathroom with a sink.".to_string(),
            "There is no window.".to_string(),
        ];
        let read = read_turns(&turns, &[], NegationMode::Read, 77, words);
        assert_eq!(
            texts(&read),
            [
                (0, "A bathroom with a sink.", Polarity::For),
                (1, "a window", Polarity::Against)
            ]
        );
        let dropped = read_turns(&turns, &[], NegationMode::Drop, 77, words);
        assert_eq!(
            texts(&dropped),
            [(0, "A bathroom with a sink.", Polarity::For)]
        );
        let literal = read_turns(&turns, &[], NegationMode::Literal, 77, words);
        assert_eq!(
            texts(&literal),
            [
                (0, "A bathroom with a sink.", Polarity::For),
                (1, "There is no window.", Polarity::For)
            ]
        );
    }

    #[test]
    fn a_bare_no_is_an_unasked_answer_and_no_evidence() {
        let turns = vec!["A kitchen.".to_string(), "No.".to_string()];
        let r = read_turns(&turns, &[], NegationMode::Read, 77, words);
        assert_eq!(texts(&r), [(0, "A kitchen.", Polarity::For)]);
        assert_eq!(r.unasked_answers, [1]);
    }

    /// Each reply to "Do you see {asked}?" after a first description, as evidence.
    fn replied(asked: &str, reply: &str) -> Vec<(String, Polarity)> {
        let turns = vec!["A bathroom.".to_string(), reply.to_string()];
        let r = read_turns(
            &turns,
            &[None, Some(asked.to_string())],
            NegationMode::Read,
            77,
            words,
        );
        assert!(r.unasked_answers.is_empty(), "{reply:?}");
        r.evidence
            .iter()
            .filter(|e| e.turn == 1)
            .map(|e| (e.part.text.clone(), e.polarity))
            .collect()
    }

    #[test]
    fn a_reply_to_an_asked_question_is_evidence_about_the_asked_thing() {
        let against = vec![("a mirror".to_string(), Polarity::Against)];
        let present = vec![("a mirror".to_string(), Polarity::Present)];
        for no in [
            "no",
            "No.",
            "nope",
            "I don't see one",
            "no, there isn't",
            "no, I don't see a mirror",
            "there is no mirror",
        ] {
            assert_eq!(replied("mirror", no), against, "{no:?}");
        }
        for yes in [
            "yes",
            "Yeah!",
            "yes, there is a mirror",
            "I can see one",
            "yep, I see the mirror",
        ] {
            assert_eq!(replied("mirror", yes), present, "{yes:?}");
        }
        assert_eq!(
            replied("mirror", "yes, a big one above the sink"),
            [
                ("a mirror".to_string(), Polarity::Present),
                ("a big one above the sink".to_string(), Polarity::For)
            ]
        );
        assert_eq!(
            replied("mirror", "no, but there is a sink"),
            [
                ("there is a sink".to_string(), Polarity::For),
                ("a mirror".to_string(), Polarity::Against)
            ]
        );
        // Rooms: "Are you in a kitchen?"
        assert_eq!(
            replied("kitchen", "no, I'm not in a kitchen"),
            [("a kitchen".to_string(), Polarity::Against)]
        );
        assert_eq!(
            replied("kitchen", "yes, I'm in a kitchen"),
            [("a kitchen".to_string(), Polarity::Present)]
        );
        // Not a reply: read as any turn.
        assert_eq!(
            replied("mirror", "there's a sink"),
            [("there's a sink".to_string(), Polarity::For)]
        );
    }

    #[test]
    fn a_long_positive_text_is_split_and_its_negation_kept_apart() {
        let long = "There is a bed here. ".repeat(20) + "I can't see a piano.";
        let r = read_turns(&[long], &[], NegationMode::Read, 30, words);
        let fors = r
            .evidence
            .iter()
            .filter(|e| e.polarity == Polarity::For)
            .count();
        assert!(fors > 1, "{:?}", texts(&r));
        assert!(r.evidence.iter().all(|e| e.part.tokens <= 30));
        assert_eq!(
            r.evidence
                .last()
                .map(|e| (e.part.text.as_str(), e.polarity)),
            Some(("a piano", Polarity::Against))
        );
    }

    #[test]
    fn terms_are_the_logit_and_the_log_of_absence() {
        let calibration = Calibration {
            format: 1,
            model_fingerprint: String::new(),
            turn_temperature: 2.0,
            visibility: Visibility {
                shared: Logistic::of_score(10.0, -2.0),
                categories: Default::default(),
            },
            annotated: Some(Visibility {
                shared: Logistic {
                    a: 10.0,
                    b: -2.0,
                    room: 4.0,
                    distance: -0.5,
                    ..Logistic::default()
                },
                categories: Default::default(),
            }),
            fitted_on: FittedOn::default(),
        };
        let r = read_turns(
            &["A hall. No window here.".to_string()],
            &[],
            NegationMode::Read,
            77,
            words,
        );
        let pieces = r
            .evidence
            .iter()
            .map(|e| (e.polarity, e.part.text.as_str()));
        let terms = super::terms(pieces.clone(), 50.0, Some(&calibration)).expect("calibrated");
        // One description: no turn temperature.
        assert_eq!(terms[0].log_likelihood(0.2, None), 50.0 * f64::from(0.2f32));
        let q = calibration
            .visibility
            .shared
            .probability(f64::from(0.3f32), Placement::OUTSIDE);
        assert!((terms[1].log_likelihood(0.3, None) - (1.0 - q).ln()).abs() < 1e-12);
        let q_room = 1.0 / (1.0 + (-(10.0 * f64::from(0.3f32) - 2.0 + 4.0)).exp());
        let in_room = Some(Placement::inside(0.0));
        assert!((terms[1].log_likelihood(0.3, in_room) - (1.0 - q_room).ln()).abs() < 1e-12);
        // Evidence against falls as the phrase's score rises, and where the annotation has it.
        assert!(terms[1].log_likelihood(0.1, None) > terms[1].log_likelihood(0.5, None));
        assert!(
            terms[1].log_likelihood(0.3, Some(Placement::OUTSIDE))
                > terms[1].log_likelihood(0.3, in_room)
        );
        assert_eq!(
            super::terms(pieces, 50.0, None),
            None,
            "against needs a calibration"
        );
        let two = [(Polarity::For, "a"), (Polarity::For, "b")];
        let fused = super::terms(two.into_iter(), 50.0, Some(&calibration)).unwrap();
        assert_eq!(
            fused[0],
            Term::For { scale: 25.0 },
            "two descriptions at T = 2"
        );
        assert_eq!("drop".parse(), Ok(NegationMode::Drop));
        assert!("ignore".parse::<NegationMode>().is_err());
    }
}
