//! The `ask:K` protocol: after a query's own turns, vlloc asks K yes/no questions and a
//! simulated person answers each, in words, through the path a person's reply takes.
//!
//! - **The person** ([`Person`]) knows only `facts.jsonl`: for the view they stand at, the
//!   room type and the things the renderer drew there (its `visible` mpcat40 categories and
//!   its `objects` names). They answer truthfully: "yes" to a room question when the room
//!   type is the one asked, to a thing when it was drawn in their view; else "no". The
//!   wording varies with the query and the turn ("no", "I don't see one", "yes, there is a
//!   mirror"), and the reply is read as a turn replying to the asked question
//!   ([`crate::conversation::reply`]), encoded, and fused like any turn.
//! - **The asker** never sees the target: [`Asker::Best`] takes the question of highest
//!   expected information gain over the current posterior (what `locate --suggest` offers
//!   first: [`crate::conversation::asking::rank`]), [`Asker::Random`] a question drawn
//!   uniformly from the same vocabulary (the building's annotated categories and room
//!   types). Neither asks a question twice, nor one about what the query already names.
//!   When nothing is left worth asking the turn adds nothing.
//! - **No questions**, the third row, is the query's own answer at every turn.
//!
//! The draws depend only on (seed, query id, turn), as `choices:N`'s do.
use std::collections::{BTreeSet, HashMap};

use rand::RngCore;
use serde::Serialize;

use super::run::{EvalRunError, query_logits};
use super::{Breakdown, EvalOptions, QueryOutcome, ScanData, Scores, evaluate_one};
use crate::conversation::asking::{Question, rank};
use crate::conversation::calibration::Calibration;
use crate::conversation::evidence::{NegationMode, Polarity};
use crate::conversation::fusion;
use crate::dataset::facts::ViewFacts;
use crate::dataset::queries::Query;
use crate::locate::{LocateError, building_questions, read_turns, room_of_each_view};
use crate::model::TextEncoder;
use crate::rerank::RerankMode;
use crate::search::{Pooling, score_views};
use crate::store::index_dir::ScanSlice;

/// Who chooses the questions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Asker {
    /// The question of highest expected information gain (vlloc's suggestion).
    Best,
    /// A question drawn uniformly from the same vocabulary (a control).
    Random,
    /// No question (a control: the query's own answer).
    None,
}

impl Asker {
    /// Every asker, in the order reported.
    pub const ALL: [Asker; 3] = [Asker::Best, Asker::Random, Asker::None];

    /// How the report names it.
    pub fn as_str(self) -> &'static str {
        match self {
            Asker::Best => "best",
            Asker::Random => "random",
            Asker::None => "none",
        }
    }
}

/// What a view shows, as the simulated person knows it.
#[derive(Debug, Clone, Default)]
struct Shown {
    room_type: String,
    things: BTreeSet<String>,
}

/// The simulated person: answers from `facts.jsonl` and nothing else.
#[derive(Debug, Clone, Default)]
pub struct Person {
    views: HashMap<(String, String), Shown>,
}

/// A category's name as compared: lowercase, `_` as a space.
fn normalised(name: &str) -> String {
    name.trim().to_lowercase().replace('_', " ")
}

impl Person {
    /// The person of these facts.
    pub fn new(facts: &[ViewFacts]) -> Person {
        let views = facts
            .iter()
            .map(|f| {
                let shown = Shown {
                    room_type: normalised(&f.room_type),
                    things: f
                        .visible
                        .iter()
                        .chain(&f.objects)
                        .map(|n| normalised(n))
                        .collect(),
                };
                ((f.scan.clone(), f.view.clone()), shown)
            })
            .collect();
        Person { views }
    }

    /// Whether the facts describe `view` of `scan` (the person can stand there).
    pub fn knows(&self, scan: &str, view: &str) -> bool {
        self.views
            .contains_key(&(scan.to_string(), view.to_string()))
    }

    /// The truthful answer at `view` of `scan`: is the asked thing there? None when the facts
    /// do not describe the view.
    pub fn sees(&self, scan: &str, view: &str, question: &Question) -> Option<bool> {
        let shown = self.views.get(&(scan.to_string(), view.to_string()))?;
        let asked = normalised(&question.category);
        Some(if question.is_room {
            shown.room_type == asked
        } else {
            shown.things.contains(&asked)
        })
    }

    /// The reply in words at `view` of `scan`; `variant` picks the wording.
    pub fn reply(
        &self,
        scan: &str,
        view: &str,
        question: &Question,
        variant: u64,
    ) -> Option<String> {
        let yes = self.sees(scan, view, question)?;
        let phrase = &question.phrase;
        let wordings: [String; 3] = match (question.is_room, yes) {
            (false, true) => [
                "yes".into(),
                format!("yes, there is {phrase}"),
                format!("yeah, I can see {phrase}"),
            ],
            (false, false) => [
                "no".into(),
                format!("no, I don't see {phrase}"),
                "I don't see one".into(),
            ],
            (true, true) => [
                "yes".into(),
                format!("yes, I'm in {phrase}"),
                "yes, I am".into(),
            ],
            (true, false) => [
                "no".into(),
                format!("no, I'm not in {phrase}"),
                "nope".into(),
            ],
        };
        Some(wordings[(variant % 3) as usize].clone())
    }
}

/// The question `asker` asks over the posterior `p` (over the scan's views; `rooms` when
/// the rooms are in doubt), among those not `excluded`: an index into `questions`, or None
/// when none is left worth asking. `rng` draws the random asker's question.
pub fn choose(
    asker: Asker,
    questions: &[Question],
    p: &[f64],
    rooms: Option<&[usize]>,
    excluded: &[bool],
    rng: &mut impl RngCore,
) -> Option<usize> {
    match asker {
        Asker::None => None,
        Asker::Best => rank(questions, p, rooms)
            .into_iter()
            .map(|(i, _, _)| i)
            .find(|&i| !excluded[i]),
        Asker::Random => {
            let open: Vec<usize> = (0..questions.len()).filter(|&i| !excluded[i]).collect();
            if open.is_empty() {
                return None;
            }
            let pick = super::protocol::uniform_below(rng, open.len() as u64) as usize;
            Some(open[pick])
        }
    }
}

/// One asked turn of one query, for `--per-query`.
#[derive(Debug, Clone, Serialize)]
pub struct AskRecord {
    /// Query id.
    pub id: String,
    /// Scan id.
    pub scan: String,
    /// Target view id.
    pub target: String,
    /// Who asked: "best", "random" or "none".
    pub asker: &'static str,
    /// The turn: 0 is the query's own turns, k the k-th question.
    pub turn: usize,
    /// The category asked about at this turn (null: turn 0, or nothing left to ask).
    pub question: Option<String>,
    /// The person's reply.
    pub reply: Option<String>,
    /// Guessed view id after this turn.
    pub guess: String,
    /// 1-based rank of the target after this turn.
    pub rank: usize,
    /// Guess → target distance, metres (null: unreachable).
    pub distance: Option<f32>,
    /// The top room is the target's (null: the target has no region).
    pub room_hit: Option<bool>,
}

/// The per-turn results of `ask:K`: for each asker, turns 0..=K.
#[derive(Debug, Clone)]
pub struct AskReport {
    /// K.
    pub follow_ups: usize,
    /// The rerank mode the turns are scored under (the first of `--rerank`).
    pub mode: RerankMode,
    /// Per asker ([`Asker::ALL`]'s order), the breakdown of each turn.
    pub turns: Vec<(Asker, Vec<Breakdown>)>,
    /// Every query's asked turns.
    pub records: Vec<AskRecord>,
    /// Queries whose target view `facts.jsonl` does not describe (left out).
    pub without_facts: usize,
}

/// One evaluation's simulated conversations: the person, the questions of each scan, the
/// replies' vectors, and the results so far.
pub(super) struct Simulation<'a> {
    encoder: &'a TextEncoder,
    calibration: &'a Calibration,
    person: Person,
    seed: u64,
    options: EvalOptions,
    questions: HashMap<String, Vec<Question>>,
    vectors: HashMap<String, Vec<f32>>,
    pub report: AskReport,
}

/// A query's evidence so far: each piece's polarity and text, and its cosines at the views.
struct Said {
    pieces: Vec<(Polarity, String)>,
    cosines: Vec<Vec<Option<f32>>>,
}

impl<'a> Simulation<'a> {
    pub(super) fn new(
        follow_ups: usize,
        mode: RerankMode,
        encoder: &'a TextEncoder,
        calibration: &'a Calibration,
        person: Person,
        seed: u64,
        options: EvalOptions,
    ) -> Simulation<'a> {
        let turns = Asker::ALL
            .iter()
            .map(|&a| (a, vec![Breakdown::new(); follow_ups + 1]))
            .collect();
        Simulation {
            encoder,
            calibration,
            person,
            seed,
            options,
            questions: HashMap::new(),
            vectors: HashMap::new(),
            report: AskReport {
                follow_ups,
                mode,
                turns,
                records: Vec::new(),
                without_facts: 0,
            },
        }
    }

    /// The questions about `slice`'s building, computed on its first query.
    fn questions_of(&mut self, scan: &str, slice: &ScanSlice) -> Result<(), EvalRunError> {
        if self.questions.contains_key(scan) {
            return Ok(());
        }
        // Encoded here rather than read from the index: once per building over all its
        // queries, and the same vectors (the tests hold stored and encoded ones equal).
        let phrases = crate::conversation::asking::phrases(&slice.scan, Some(self.calibration));
        let none_stored = HashMap::new();
        let questions = building_questions(
            self.encoder,
            slice,
            &phrases,
            self.calibration,
            Pooling::Max,
            &none_stored,
        )?;
        self.questions.insert(scan.to_string(), questions);
        Ok(())
    }

    /// The vector of an encoded text, from the cache when seen before.
    fn vector(
        &mut self,
        tokens: &crate::model::Tokens,
        text: &str,
    ) -> Result<&[f32], EvalRunError> {
        if !self.vectors.contains_key(text) {
            let e = self.encoder.encode_tokens(std::slice::from_ref(tokens))?;
            let row = e.rows().next().map(<[f32]>::to_vec).unwrap_or_default();
            self.vectors.insert(text.to_string(), row);
        }
        Ok(&self.vectors[text])
    }

    /// Runs every asker's conversation for one query whose own turns gave `pieces` (with
    /// their `cosines` at the scan's views), and `first`: their logits over the candidates
    /// and the outcome under the report's mode.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn converse(
        &mut self,
        q: &Query,
        slice: &ScanSlice,
        data: &ScanData<'_>,
        candidates: &[usize],
        target: usize,
        pieces: &[(Polarity, String)],
        cosines: &[Vec<Option<f32>>],
        scale: f32,
        first: (&[f32], &QueryOutcome),
    ) -> Result<(), EvalRunError> {
        self.questions_of(&q.scan, slice)?;
        let said = q.turns.join("\n");
        let named: Vec<bool> = self.questions[&q.scan]
            .iter()
            .map(|question| question.is_named_in(&said))
            .collect();
        let rooms = room_of_each_view(&slice.scan);
        let mode = self.report.mode;
        for (a, asker) in Asker::ALL.into_iter().enumerate() {
            self.record(q, slice, a, 0, first.1, None, None);
            let mut excluded = named.clone();
            let mut said = Said {
                pieces: pieces.to_vec(),
                cosines: cosines.to_vec(),
            };
            // What was said so far, scored: the query's own, then after each reply.
            let mut logits = first.0.to_vec();
            let mut outcome = first.1.clone();
            for turn in 1..=self.report.follow_ups {
                let p = over_views(&logits, candidates, slice.scan.views.len());
                let ambiguous = fusion::ambiguous(sorted_masses(&p, &rooms).into_iter());
                let mut rng = super::protocol::seeded_rng(
                    b"vlloc/eval/ask/v1\0",
                    self.seed,
                    &format!("{}\0{turn}", q.id),
                );
                let questions = &self.questions[&q.scan];
                let chosen = choose(
                    asker,
                    questions,
                    &p,
                    ambiguous.then_some(rooms.as_slice()),
                    &excluded,
                    &mut rng,
                );
                let mut asked = None;
                if let Some(i) = chosen {
                    excluded[i] = true;
                    let question = questions[i].clone();
                    let reply = self
                        .person
                        .reply(&q.scan, &q.view, &question, rng.next_u64())
                        .expect("the person knows the target: checked before");
                    self.hear(&mut said, &reply, &question.category, slice)?;
                    logits = self.logits(&said, candidates, scale, slice)?;
                    outcome = evaluate_one(
                        data,
                        candidates,
                        Scores::Logits(&logits),
                        target,
                        &mode,
                        &self.options,
                    )
                    .map_err(|source| EvalRunError::Eval {
                        id: q.id.clone(),
                        source,
                    })?;
                    asked = Some((question.category, reply));
                }
                let (question, reply) = asked.unzip();
                self.record(q, slice, a, turn, &outcome, question, reply);
            }
        }
        Ok(())
    }

    /// The reply read as a turn replying to the question about `category`, its pieces
    /// encoded and added to what was said.
    fn hear(
        &mut self,
        said: &mut Said,
        reply: &str,
        category: &str,
        slice: &ScanSlice,
    ) -> Result<(), EvalRunError> {
        let read = read_turns(
            self.encoder.tokenizer(),
            &[reply.to_string()],
            &[Some(category.to_string())],
            NegationMode::Read,
        )?;
        for (evidence, tokens) in read.parts {
            let vector = self.vector(&tokens, &evidence.part.text)?;
            said.cosines.push(score_views(slice, vector, Pooling::Max));
            said.pieces.push((evidence.polarity, evidence.part.text));
        }
        Ok(())
    }

    /// The candidates' logits for what was said, as `vlloc eval` scores any query.
    fn logits(
        &self,
        said: &Said,
        candidates: &[usize],
        scale: f32,
        slice: &ScanSlice,
    ) -> Result<Vec<f32>, EvalRunError> {
        query_logits(
            &said.pieces,
            &said.cosines,
            candidates,
            scale,
            Some(self.calibration),
            &slice.scan,
        )
        .ok_or_else(|| {
            EvalRunError::Locate(LocateError::Invalid(
                "a reply needs the model's calibration".into(),
            ))
        })
    }

    #[allow(clippy::too_many_arguments)]
    fn record(
        &mut self,
        q: &Query,
        slice: &ScanSlice,
        asker: usize,
        turn: usize,
        outcome: &QueryOutcome,
        question: Option<String>,
        reply: Option<String>,
    ) {
        let (who, turns) = &mut self.report.turns[asker];
        turns[turn].add(&q.scan, q.kind, outcome);
        self.report.records.push(AskRecord {
            id: q.id.clone(),
            scan: q.scan.clone(),
            target: q.view.clone(),
            asker: who.as_str(),
            turn,
            question,
            reply,
            guess: slice.scan.views[outcome.guess].id.clone(),
            rank: outcome.rank,
            distance: outcome.distance,
            room_hit: outcome.room_hit,
        });
    }
}

/// The softmax of the candidates' logits as a distribution over all `views` (0 elsewhere).
fn over_views(logits: &[f32], candidates: &[usize], views: usize) -> Vec<f64> {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let weights: Vec<f64> = logits.iter().map(|&l| f64::from(l - max).exp()).collect();
    let total: f64 = weights.iter().sum();
    let mut p = vec![0.0; views];
    for (&c, w) in candidates.iter().zip(weights) {
        p[c] = w / total;
    }
    p
}

/// The rooms' masses (each view's room as given), largest first.
fn sorted_masses(p: &[f64], rooms: &[usize]) -> Vec<f64> {
    let n = rooms.iter().max().map_or(0, |m| m + 1);
    let mut masses = vec![0.0; n];
    for (room, x) in rooms.iter().zip(p) {
        masses[*room] += x;
    }
    masses.sort_by(|a, b| b.total_cmp(a));
    masses
}

#[cfg(test)]
mod tests {
    use super::*;

    fn facts(view: &str, room: &str, visible: &[&str], objects: &[&str]) -> ViewFacts {
        ViewFacts {
            scan: "s".into(),
            view: view.into(),
            room_type: room.into(),
            region_index: 0,
            level: 0,
            visible: visible.iter().map(|s| s.to_string()).collect(),
            objects: objects.iter().map(|s| s.to_string()).collect(),
            wall: String::new(),
            floor: String::new(),
        }
    }

    fn question(category: &str, is_room: bool, q: &[f64]) -> Question {
        Question {
            category: category.into(),
            phrase: crate::conversation::evidence::phrase_of(category),
            is_room,
            q: q.to_vec(),
        }
    }

    #[test]
    fn the_person_answers_from_the_facts_of_their_view_only() {
        let person = Person::new(&[
            facts(
                "a",
                "bathroom",
                &["chest_of_drawers", "mirror"],
                &["framed picture"],
            ),
            facts("b", "kitchen", &["sink"], &[]),
        ]);
        let ask =
            |view, category, is_room| person.sees("s", view, &question(category, is_room, &[]));
        assert_eq!(ask("a", "mirror", false), Some(true));
        assert_eq!(ask("a", "chest of drawers", false), Some(true));
        assert_eq!(ask("a", "framed picture", false), Some(true));
        assert_eq!(
            ask("a", "sink", false),
            Some(false),
            "the sink is in another view"
        );
        assert_eq!(ask("b", "sink", false), Some(true));
        assert_eq!(ask("a", "bathroom", true), Some(true));
        assert_eq!(ask("a", "kitchen", true), Some(false));
        assert_eq!(ask("c", "sink", false), None, "no facts, no answer");
        assert!(person.knows("s", "a") && !person.knows("s", "c"));
    }

    #[test]
    fn every_wording_of_a_reply_reads_as_that_answer() {
        use crate::conversation::evidence::{NegationMode, Polarity, read_turns};
        let person = Person::new(&[facts("a", "bathroom", &["mirror"], &[])]);
        for (category, is_room, yes) in [
            ("mirror", false, true),
            ("sink", false, false),
            ("bathroom", true, true),
            ("kitchen", true, false),
        ] {
            let q = question(category, is_room, &[]);
            for variant in 0..3 {
                let reply = person.reply("s", "a", &q, variant).unwrap();
                let turns = ["A room.".to_string(), reply.clone()];
                let read = read_turns(
                    &turns,
                    &[None, Some(category.to_string())],
                    NegationMode::Read,
                    77,
                    |t| t.split_whitespace().count() + 2,
                );
                let said: Vec<(&str, Polarity)> = read
                    .evidence
                    .iter()
                    .filter(|e| e.turn == 1)
                    .map(|e| (e.part.text.as_str(), e.polarity))
                    .collect();
                let polarity = if yes {
                    Polarity::Present
                } else {
                    Polarity::Against
                };
                assert_eq!(said, [(q.phrase.as_str(), polarity)], "{reply:?}");
            }
        }
    }

    #[test]
    fn the_best_asker_takes_the_most_telling_open_question_and_random_any_open_one() {
        let p = [0.25; 4];
        let questions = [
            question("lamp", false, &[0.9; 4]),
            question("towel", false, &[0.6, 0.4, 0.6, 0.4]),
            question("bathtub", false, &[0.05, 0.05, 0.95, 0.95]),
        ];
        let mut rng = super::super::protocol::seeded_rng(b"test", 1, "q");
        let open = [false; 3];
        assert_eq!(
            choose(Asker::Best, &questions, &p, None, &open, &mut rng),
            Some(2)
        );
        let asked = [false, false, true];
        assert_eq!(
            choose(Asker::Best, &questions, &p, None, &asked, &mut rng),
            Some(1)
        );
        let all = [true; 3];
        assert_eq!(
            choose(Asker::Best, &questions, &p, None, &all, &mut rng),
            None
        );
        assert_eq!(
            choose(Asker::Random, &questions, &p, None, &all, &mut rng),
            None
        );
        assert_eq!(
            choose(Asker::None, &questions, &p, None, &open, &mut rng),
            None
        );
        let mut drawn = BTreeSet::new();
        for _ in 0..100 {
            drawn.insert(choose(Asker::Random, &questions, &p, None, &asked, &mut rng).unwrap());
        }
        assert_eq!(
            drawn,
            BTreeSet::from([0, 1]),
            "uniform over the open questions"
        );
    }
}
