//! Negation in an utterance: what is said to be absent, read apart from what is said to be
//! there, because CLIP's text encoder does not read "no": "there is no piano" embeds close
//! to "a piano", and would be evidence *for* the views that show one.
//!
//! [`read`] cuts an utterance into clauses and classifies each by the first rule of the table
//! below that matches it. A clause is positive evidence (its text, or the part before the
//! negation, is embedded), negated evidence (its phrases are evidence *against*, normalised to
//! a short positive phrase: "there is no window" gives "a window"; the caller scores
//! 1 − q(phrase | view)), an answer "no" to the question that was asked, or no evidence at
//! all. The [`Reading`] gathers them: [`Reading::positive`] (the text to embed),
//! [`Reading::negated`] (the phrases) and [`Reading::negated_answer`]. An utterance with no
//! negation word at all (`no`, `not`, `n't`, `never`, `none`, `nothing`, `nobody`,
//! `neither`, `nor`, `without`, `nope`, `nah`) is one positive clause and its positive text
//! is the utterance unchanged, the same string; so is an utterance whose every clause is kept
//! as written (an idiom, a hedge).
//!
//! | rule | example | reading |
//! |---|---|---|
//! | [`Rule::NoNegation`] | "a bed and a lamp" | positive, as written |
//! | [`Rule::NotOnlyBut`] | "not only a bed but also a desk" | positive, as written: both are there |
//! | [`Rule::Idiom`] | "no doubt there's a piano" | positive, as written: "no" negates the doubt |
//! | [`Rule::Hedge`] | "I'm not sure it's a kitchen" | positive, as written: uncertainty, not absence |
//! | [`Rule::Nobody`] | "nobody is here" | positive, as written: people are not in the map |
//! | [`Rule::DoubleNegation`] | "it's not that there's no window" | positive, as written: the negations cancel |
//! | [`Rule::AnswerNo`] | "no" (in "no, I'm in the hall") | a negated answer |
//! | [`Rule::ElidedNegation`] | "there isn't" (in "no, there isn't") | a negated answer: no object named |
//! | [`Rule::ThereIsNo`] | "there aren't any chairs" | against "chairs" |
//! | [`Rule::CannotSee`] | "I can't see a bed" | against "a bed" |
//! | [`Rule::HasNo`] | "the bathroom has no window" | for "the bathroom", against "a window" |
//! | [`Rule::NotIn`] | "I'm not in the kitchen" | against "the kitchen" |
//! | [`Rule::NotA`] | "it's not the bathroom" | against "the bathroom" |
//! | [`Rule::NeitherNor`] | "neither a bed nor a desk" | against "a bed" and "a desk" |
//! | [`Rule::Without`] | "a bathroom without windows" | for "a bathroom", against "windows" |
//! | [`Rule::NoNoun`] | "no windows here" | against "windows" |
//! | [`Rule::Nothing`] | "nothing on the walls" | no evidence: no object is named |
//! | [`Rule::Unread`] | "the room is not big" | no evidence: what is denied is not an object |
//!
//! Clauses: an utterance is cut into sentences ([`super::split::sentence_spans`]), and a
//! sentence after a comma or colon when the next word starts a new clause (a subject, a
//! connector, a negation, a place preposition) or when nothing so far is negated; before
//! `but`, `although`, `though`, `whereas`, `while` (not in "not only ... but", "nothing
//! but"); before `and`, `or`, `so`, `plus` when a new clause follows them; and after a
//! leading `no`/`nope`/`nah` followed by a pronoun, `there` or `not` ("no I'm in the hall").
//! A comma that does not start a new clause keeps a list under its negation: "no windows,
//! doors or rugs" denies all three.
//!
//! Phrases: what follows the negation, cut at `that`, `because`, `which`, ...; without place
//! fillers at the end (`here`, `in this room`, `at all`, `either`, ...) and without `any`,
//! `some`, `sign of`; split at `or`, `nor`, `and` and commas; a bare singular count noun gets
//! `a`/`an` ("no window" → "a window"), a plural or mass noun stays bare ("no windows" →
//! "windows", "no furniture" → "furniture"). A phrase that is only a pronoun ("I don't see
//! it", "there isn't one") names no object: the clause is an [`Rule::ElidedNegation`].
//!
//! The first matching rule decides the whole clause: a hedge or idiom with a real negation in
//! the same clause ("I'm not sure there's no tv") is kept as written. A bare "no" answers
//! the question asked ([`Reading::negated_answer`]) unless another clause of the utterance
//! names what is denied ("no, it's not the bathroom": the bathroom is the object).
//!
//! English only: the cue words, contractions (`isn't`, `can't`, `there's`, and their
//! apostrophe-less spellings `isnt`, `cant`), articles and plurals are English; any other
//! language goes through as positive text, unread.
use std::ops::Range;

use super::split::{sentence_spans, word_spans};

/// What an utterance says is there and what it says is not.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Reading {
    /// The text to embed as evidence for: the utterance unchanged when no clause was changed,
    /// else its positive clauses (and the positive parts of negated ones) joined; empty when
    /// nothing positive is left.
    pub positive: String,
    /// The negated phrases, normalised to short positive phrases ("a window"), in order:
    /// evidence against.
    pub negated: Vec<String>,
    /// The utterance is a "no" to the question that was asked, without naming what it
    /// denies ("no", "nope", "no, there isn't"): the asked category is the negated phrase.
    pub negated_answer: bool,
    /// Every clause in order, with the rule that read it.
    pub clauses: Vec<Clause>,
}

/// One clause of an utterance and how it was read.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Clause {
    /// The clause's text, a slice of the utterance.
    pub text: String,
    /// The rule that read it.
    pub rule: Rule,
    /// Its text to embed as evidence for, if any: the clause for the rules that keep it as
    /// written, the words before the negation for [`Rule::Without`], [`Rule::NoNoun`] and
    /// [`Rule::HasNo`] when they say something ("a room without windows" → "a room").
    pub positive: Option<String>,
    /// Its negated phrases, normalised.
    pub negated: Vec<String>,
}

/// The rules of the module docs' table, in the order they are tried.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Rule {
    /// No negation word: positive, as written.
    NoNegation,
    /// "not only X but (also) Y": both are there; positive, as written.
    NotOnlyBut,
    /// "no doubt", "no problem", "no wonder", "no matter", "no way", "no worries",
    /// "nothing but": the negation is not about an object; positive, as written.
    Idiom,
    /// "I'm not sure", "not certain", "I don't know", "I can't tell", "I don't remember",
    /// "no idea": the speaker's uncertainty, not an absence; positive, as written.
    Hedge,
    /// "nobody", "no one": people are not part of the map; positive, as written.
    Nobody,
    /// Two negations in one clause ("it's not that there's no window", "not without a view",
    /// "I can't not see it"): read as cancelling; positive, as written.
    DoubleNegation,
    /// The clause is only "no", "nope", "nah", "not really" or "not at all": a negated answer.
    AnswerNo,
    /// A negation whose object is left out or is a pronoun ("there isn't", "I don't see it"):
    /// a negated answer.
    ElidedNegation,
    /// "there is no X", "there's no X", "there isn't a X", "there aren't any X": against X.
    ThereIsNo,
    /// "I can't see X", "I don't see X", "I cannot find X", "I see no X": against X.
    CannotSee,
    /// "has no X", "doesn't have X", "hasn't got X": against X; the subject stays positive
    /// when it says something ("the bathroom").
    HasNo,
    /// "not in the X", "not inside X", "not at X", "not on X": against the place X.
    NotIn,
    /// "not a X", "not the X", "isn't a X", "not any X", "not my X": against X.
    NotA,
    /// "neither X nor Y": against X and Y.
    NeitherNor,
    /// "without X": against X; the words before it stay positive.
    Without,
    /// "no X" anywhere else ("no windows here", "a room with no rug"): against X; the words
    /// before it stay positive.
    NoNoun,
    /// "nothing", "none", "nowhere": no object is named (embedding "nothing on the walls"
    /// would read as "things on the walls", the opposite); no evidence.
    Nothing,
    /// Any other negation ("the room is not big", "I've never been here"): what is denied is
    /// not an object phrase, and embedding it would read as its opposite; no evidence.
    Unread,
}

impl Rule {
    /// Every rule, in the order they are tried.
    pub const ALL: [Rule; 18] = [
        Rule::NoNegation,
        Rule::NotOnlyBut,
        Rule::Idiom,
        Rule::Hedge,
        Rule::Nobody,
        Rule::DoubleNegation,
        Rule::AnswerNo,
        Rule::ElidedNegation,
        Rule::ThereIsNo,
        Rule::CannotSee,
        Rule::HasNo,
        Rule::NotIn,
        Rule::NotA,
        Rule::NeitherNor,
        Rule::Without,
        Rule::NoNoun,
        Rule::Nothing,
        Rule::Unread,
    ];

    /// The rule's name in kebab case (`there-is-no`), for JSON and messages.
    pub fn name(self) -> &'static str {
        match self {
            Rule::NoNegation => "no-negation",
            Rule::NotOnlyBut => "not-only-but",
            Rule::Idiom => "idiom",
            Rule::Hedge => "hedge",
            Rule::Nobody => "nobody",
            Rule::DoubleNegation => "double-negation",
            Rule::AnswerNo => "answer-no",
            Rule::ElidedNegation => "elided-negation",
            Rule::ThereIsNo => "there-is-no",
            Rule::CannotSee => "cannot-see",
            Rule::HasNo => "has-no",
            Rule::NotIn => "not-in",
            Rule::NotA => "not-a",
            Rule::NeitherNor => "neither-nor",
            Rule::Without => "without",
            Rule::NoNoun => "no-noun",
            Rule::Nothing => "nothing",
            Rule::Unread => "unread",
        }
    }

    /// Whether the rule keeps its clause as written, as positive evidence.
    pub fn keeps_clause(self) -> bool {
        matches!(
            self,
            Rule::NoNegation
                | Rule::NotOnlyBut
                | Rule::Idiom
                | Rule::Hedge
                | Rule::Nobody
                | Rule::DoubleNegation
        )
    }

    /// Whether the rule reads its clause as a "no" to the question asked.
    pub fn is_answer(self) -> bool {
        matches!(self, Rule::AnswerNo | Rule::ElidedNegation)
    }
}

/// Reads an utterance's negations (rules in the module docs).
pub fn read(utterance: &str) -> Reading {
    let words = tokenize(utterance, 0..utterance.len());
    if !words
        .iter()
        .any(|t| is_negator(&t.norm) || ANSWER_WORDS.contains(&t.norm.as_str()))
    {
        return Reading {
            positive: utterance.to_string(),
            negated: Vec::new(),
            negated_answer: false,
            clauses: vec![Clause {
                text: utterance.to_string(),
                rule: Rule::NoNegation,
                positive: Some(utterance.to_string()),
                negated: Vec::new(),
            }],
        };
    }
    let clauses: Vec<Clause> = clause_spans(utterance)
        .into_iter()
        .map(|range| read_clause(utterance, range))
        .collect();
    let negated: Vec<String> = clauses.iter().flat_map(|c| c.negated.clone()).collect();
    let negated_answer = negated.is_empty() && clauses.iter().any(|c| c.rule.is_answer());
    let positive = if clauses.iter().all(|c| c.rule.keeps_clause()) {
        utterance.to_string()
    } else {
        join_positive(clauses.iter().filter_map(|c| c.positive.as_deref()))
    };
    Reading {
        positive,
        negated,
        negated_answer,
        clauses,
    }
}

/// A word of the utterance after normalisation: lower case, curly apostrophes straightened,
/// punctuation around it removed, contractions expanded (one word may give two tokens).
#[derive(Debug, Clone)]
struct Token {
    norm: String,
    /// The byte range of the word it comes from.
    word: Range<usize>,
    /// The word ends with a comma, semicolon or colon (and this is its last token).
    comma_after: bool,
}

/// Contractions, and their spellings without the apostrophe, expanded.
const CONTRACTIONS: &[(&str, &[&str])] = &[
    ("can't", &["can", "not"]),
    ("cant", &["can", "not"]),
    ("cannot", &["can", "not"]),
    ("won't", &["will", "not"]),
    ("ain't", &["is", "not"]),
    ("shan't", &["shall", "not"]),
    ("i'm", &["i", "am"]),
    ("im", &["i", "am"]),
    ("there's", &["there", "is"]),
    ("theres", &["there", "is"]),
    ("there're", &["there", "are"]),
    ("it's", &["it", "is"]),
    ("that's", &["that", "is"]),
    ("thats", &["that", "is"]),
    ("here's", &["here", "is"]),
    ("what's", &["what", "is"]),
    ("where's", &["where", "is"]),
    ("dont", &["do", "not"]),
    ("doesnt", &["does", "not"]),
    ("didnt", &["did", "not"]),
    ("isnt", &["is", "not"]),
    ("arent", &["are", "not"]),
    ("wasnt", &["was", "not"]),
    ("werent", &["were", "not"]),
    ("hasnt", &["has", "not"]),
    ("havent", &["have", "not"]),
    ("hadnt", &["had", "not"]),
    ("couldnt", &["could", "not"]),
    ("wouldnt", &["would", "not"]),
    ("shouldnt", &["should", "not"]),
];

fn tokenize(text: &str, range: Range<usize>) -> Vec<Token> {
    let mut tokens = Vec::new();
    for word in word_spans(text, range) {
        let raw = &text[word.clone()];
        let comma_after = raw
            .trim_end_matches(['"', ')', '\'', '’', '”'])
            .ends_with([',', ';', ':']);
        let norm: String = raw
            .replace('’', "'")
            .trim_matches(|c: char| !c.is_alphanumeric())
            .to_lowercase();
        if norm.is_empty() {
            continue;
        }
        let expanded: Vec<String> =
            if let Some((_, parts)) = CONTRACTIONS.iter().find(|(c, _)| *c == norm) {
                parts.iter().map(|p| p.to_string()).collect()
            } else if let Some(base) = norm.strip_suffix("n't") {
                vec![base.to_string(), "not".to_string()]
            } else if let Some((base, tail)) = norm
                .rsplit_once('\'')
                .filter(|(_, t)| ["re", "ve", "ll", "d"].contains(t))
            {
                let tail = match tail {
                    "re" => "are",
                    "ve" => "have",
                    "ll" => "will",
                    _ => "would",
                };
                vec![base.to_string(), tail.to_string()]
            } else {
                vec![norm]
            };
        let expanded: Vec<String> = expanded.into_iter().filter(|t| !t.is_empty()).collect();
        let last = expanded.len().saturating_sub(1);
        for (k, norm) in expanded.into_iter().enumerate() {
            tokens.push(Token {
                norm,
                word: word.clone(),
                comma_after: comma_after && k == last,
            });
        }
    }
    tokens
}

const NEGATORS: &[&str] = &[
    "no", "not", "never", "none", "nothing", "nobody", "noone", "nowhere", "neither", "nor",
    "without",
];

/// Words that answer "no" on their own.
const ANSWER_WORDS: &[&str] = &["no", "nope", "nah"];

fn is_negator(word: &str) -> bool {
    NEGATORS.contains(&word)
}

/// Words that start a new clause after a comma or a connector.
const STARTERS: &[&str] = &[
    "there", "here", "i", "it", "this", "that", "these", "those", "we", "you", "he", "she", "they",
    "my", "our", "your", "the", "then", "also", "just", "only", "maybe", "perhaps", "probably",
    "yes", "yeah", "and", "but", "so", "no", "not", "nope", "nah", "without", "nothing", "nobody",
    "neither", "none", "never", "on", "in", "at", "to", "next", "behind", "above", "below",
    "under", "near", "beside", "left", "right", "facing", "looking", "standing", "sitting",
];

/// Connectors that always start a new clause (unless "not only ... but", "nothing but").
const ALWAYS_CUT_BEFORE: &[&str] = &["but", "although", "though", "whereas", "while"];

/// Connectors that start a new clause when a clause starter follows them.
const CUT_BEFORE_IF_STARTER: &[&str] = &["and", "or", "so", "plus"];

/// After a leading "no", these words mean the "no" is an answer on its own.
const ANSWER_FOLLOWERS: &[&str] = &[
    "i", "it", "its", "there", "that", "this", "we", "you", "they", "he", "she", "not", "sorry",
];

/// The utterance's clauses, as trimmed byte ranges (rules in the module docs). Linear in
/// the length: the state of the open clause is kept as it grows.
fn clause_spans(text: &str) -> Vec<Range<usize>> {
    let mut spans = Vec::new();
    for sentence in sentence_spans(text) {
        let words = word_spans(text, sentence.clone());
        let tokens: Vec<Vec<Token>> = words.iter().map(|w| tokenize(text, w.clone())).collect();
        let first = |k: usize| -> &str {
            tokens
                .get(k)
                .and_then(|t| t.first())
                .map_or("", |t| t.norm.as_str())
        };
        let mut from = sentence.start;
        let mut open = OpenClause::default();
        for k in 0..words.len() {
            let (here, next, last) = (first(k), first(k + 1), k + 1 == words.len());
            let cut_before = !open.is_empty()
                && ((ALWAYS_CUT_BEFORE.contains(&here)
                    && !last
                    && !(here == "but" && open.keeps_but()))
                    || (CUT_BEFORE_IF_STARTER.contains(&here) && STARTERS.contains(&next)));
            if cut_before {
                spans.push(from..words[k].start);
                from = words[k].start;
                open = OpenClause::default();
            }
            let leading_answer =
                open.is_empty() && ANSWER_WORDS.contains(&here) && ANSWER_FOLLOWERS.contains(&next);
            for t in &tokens[k] {
                open.push(&t.norm);
            }
            let ends_with_comma = tokens[k].last().is_some_and(|t| t.comma_after);
            let comma_cut = ends_with_comma
                && (STARTERS.contains(&next) || ALWAYS_CUT_BEFORE.contains(&next) || !open.negated);
            if !last && (leading_answer || comma_cut) {
                spans.push(from..words[k + 1].start);
                from = words[k + 1].start;
                open = OpenClause::default();
            }
        }
        spans.push(from..sentence.end);
    }
    spans
        .into_iter()
        .map(|r| {
            let s = &text[r.clone()];
            let lead = s.len() - s.trim_start().len();
            r.start + lead..r.start + s.trim_end().len()
        })
        .filter(|r| !r.is_empty())
        .collect()
}

/// What the clause splitter needs to know of the clause it is growing.
#[derive(Default)]
struct OpenClause {
    tokens: usize,
    /// It has a negation word.
    negated: bool,
    /// It has "not only", "not just" or "not merely".
    not_only: bool,
    /// Its last token is "nothing" (so a `but` now means "only").
    after_nothing: bool,
    after_not: bool,
}

impl OpenClause {
    fn is_empty(&self) -> bool {
        self.tokens == 0
    }

    fn push(&mut self, token: &str) {
        self.tokens += 1;
        self.negated |= is_negator(token);
        self.not_only |= self.after_not && ["only", "just", "merely"].contains(&token);
        self.after_not = token == "not";
        self.after_nothing = token == "nothing";
    }

    /// "not only ... but" and "nothing but": the `but` belongs to the clause.
    fn keeps_but(&self) -> bool {
        self.not_only || self.after_nothing
    }
}

/// A cue of a negation rule: a sequence of tokens, each one of the `|`-separated words.
struct Cue {
    rule: Rule,
    words: &'static [&'static str],
    /// Where the negated phrase starts: after the cue, or (when true) at the cue's last
    /// token, a determiner that belongs to the phrase ("not *the* bathroom").
    phrase_includes_last: bool,
    /// The token after the cue must not be one of these ("no longer", "no more").
    not_before: &'static [&'static str],
}

const DETERMINERS: &str = "a|an|the|any|my|this|these|those|some|our|your|his|her|their";

/// The negation rules that name an object, in the order they are tried.
const NEGATION_CUES: &[Cue] = &[
    cue(Rule::ThereIsNo, &["there", "is|are|was|were|be", "no"]),
    cue(Rule::ThereIsNo, &["there", "is|are|was|were", "not"]),
    cue(
        Rule::CannotSee,
        &[
            "can|could|do|did|does|will|would",
            "not",
            "see|find|spot|notice|view",
        ],
    ),
    cue(Rule::CannotSee, &["see|saw|find|spot|notice", "no"]),
    cue(Rule::HasNo, &["has|have|had|got", "no"]),
    cue(Rule::HasNo, &["does|do|did", "not", "have|contain|include"]),
    cue(Rule::HasNo, &["has|have|had", "not", "got"]),
    cue(Rule::NotIn, &["not", "in|inside|at|on"]),
    Cue {
        rule: Rule::NotA,
        words: &["not", DETERMINERS],
        phrase_includes_last: true,
        not_before: &[],
    },
    cue(Rule::NeitherNor, &["neither"]),
    cue(Rule::Without, &["without"]),
    Cue {
        rule: Rule::NoNoun,
        words: &["no"],
        phrase_includes_last: false,
        not_before: &[
            "longer", "more", "less", "further", "than", "bigger", "smaller",
        ],
    },
];

const fn cue(rule: Rule, words: &'static [&'static str]) -> Cue {
    Cue {
        rule,
        words,
        phrase_includes_last: false,
        not_before: &[],
    }
}

/// Where a cue first matches in `tokens`: (first token, first token of the phrase).
fn find_cue(cue: &Cue, tokens: &[Token]) -> Option<(usize, usize)> {
    let n = cue.words.len();
    (0..tokens.len().saturating_sub(n - 1)).find_map(|i| {
        let matches = cue
            .words
            .iter()
            .zip(&tokens[i..i + n])
            .all(|(alts, t)| alts.split('|').any(|a| a == t.norm));
        let after = tokens.get(i + n).map(|t| t.norm.as_str());
        let refused = after.is_some_and(|a| cue.not_before.contains(&a));
        (matches && !refused).then_some((
            i,
            if cue.phrase_includes_last {
                i + n - 1
            } else {
                i + n
            },
        ))
    })
}

/// Token sequences that keep a clause as written: (rule, cue).
const KEPT_AS_WRITTEN: &[(Rule, &[&str])] = &[
    (Rule::NotOnlyBut, &["not", "only|just|merely"]),
    (
        Rule::Idiom,
        &["no", "doubt|problem|worries|wonder|matter|way|kidding"],
    ),
    (Rule::Idiom, &["nothing", "but"]),
    (Rule::Hedge, &["not", "sure|certain|positive"]),
    (Rule::Hedge, &["do|did", "not", "know"]),
    (Rule::Hedge, &["do|did|can|could", "not", "remember|recall"]),
    (Rule::Hedge, &["can|could", "not", "tell|say"]),
    (Rule::Hedge, &["no", "idea|clue"]),
    (Rule::Nobody, &["nobody|noone"]),
    (Rule::Nobody, &["no", "one"]),
];

fn contains_sequence(tokens: &[Token], words: &[&str]) -> bool {
    tokens.windows(words.len()).any(|w| {
        words
            .iter()
            .zip(w)
            .all(|(alts, t)| alts.split('|').any(|a| a == t.norm))
    })
}

fn read_clause(text: &str, range: Range<usize>) -> Clause {
    let tokens = tokenize(text, range.clone());
    let clause_text = &text[range.clone()];
    let clause = |rule: Rule, positive: Option<String>, negated: Vec<String>| Clause {
        text: clause_text.to_string(),
        rule,
        positive,
        negated,
    };
    let as_written = |rule: Rule| clause(rule, Some(clause_text.to_string()), Vec::new());
    let norms: Vec<&str> = tokens.iter().map(|t| t.norm.as_str()).collect();
    if !norms
        .iter()
        .any(|w| is_negator(w) || ANSWER_WORDS.contains(w))
    {
        return as_written(Rule::NoNegation);
    }
    let answer_only = norms.iter().all(|w| ANSWER_WORDS.contains(w))
        || norms == ["not", "really"]
        || norms == ["not", "at", "all"];
    if answer_only {
        return clause(Rule::AnswerNo, None, Vec::new());
    }
    if let Some((rule, _)) = KEPT_AS_WRITTEN
        .iter()
        .find(|(_, words)| contains_sequence(&tokens, words))
    {
        return as_written(*rule);
    }
    // "neither ... nor" is one negation, not two.
    let negations = norms
        .iter()
        .filter(|w| is_negator(w) && **w != "nor")
        .count();
    if negations >= 2 {
        return as_written(Rule::DoubleNegation);
    }
    for cue in NEGATION_CUES {
        let Some((cue_start, phrase_start)) = find_cue(cue, &tokens) else {
            continue;
        };
        let phrases = object_phrases(&tokens[phrase_start..]);
        if phrases.is_empty() {
            return clause(Rule::ElidedNegation, None, Vec::new());
        }
        let positive = if matches!(cue.rule, Rule::Without | Rule::NoNoun | Rule::HasNo) {
            // Only whole words before the cue: "hasn't" gives the cue's "has" and its "not".
            let cue_word = tokens[cue_start].word.start;
            let before: Vec<Token> = tokens[..cue_start]
                .iter()
                .filter(|t| t.word.end <= cue_word)
                .cloned()
                .collect();
            positive_before(text, range.start, &before)
        } else {
            None
        };
        return clause(cue.rule, positive, phrases);
    }
    // "I don't", "it's not": the object is left to the question.
    if norms.last() == Some(&"not") {
        return clause(Rule::ElidedNegation, None, Vec::new());
    }
    if norms
        .iter()
        .any(|w| ["nothing", "none", "nowhere"].contains(w))
    {
        return clause(Rule::Nothing, None, Vec::new());
    }
    clause(Rule::Unread, None, Vec::new())
}

/// Words that say nothing about a place on their own: the words before a negation are kept
/// as positive text only if one of them is not in this list.
const FUNCTION_WORDS: &[&str] = &[
    "i",
    "am",
    "is",
    "are",
    "was",
    "were",
    "be",
    "been",
    "it",
    "this",
    "that",
    "there",
    "here",
    "we",
    "you",
    "they",
    "he",
    "she",
    "a",
    "an",
    "the",
    "and",
    "but",
    "with",
    "so",
    "also",
    "just",
    "really",
    "well",
    "um",
    "uh",
    "oh",
    "ok",
    "okay",
    "yes",
    "yeah",
    "room",
    "place",
    "area",
    "spot",
    "one",
    "me",
    "my",
    "actually",
    "definitely",
    "though",
    "then",
    "now",
    "still",
    "see",
    "can",
    "could",
    "do",
    "does",
    "did",
    "have",
    "has",
    "had",
    "got",
    "but",
    "or",
];

/// Connectors dropped from the ends of a positive piece.
const EDGE_CONNECTORS: &[&str] = &["and", "but", "with", "or", "so", "plus", "though", "while"];

/// The clause's text before its negation, when it says something ("a room" of "a room
/// without windows"), without a trailing connector.
fn positive_before(text: &str, clause_start: usize, before: &[Token]) -> Option<String> {
    let mut end = before.len();
    while end > 0 && EDGE_CONNECTORS.contains(&before[end - 1].norm.as_str()) {
        end -= 1;
    }
    let kept = &before[..end];
    if !kept
        .iter()
        .any(|t| !FUNCTION_WORDS.contains(&t.norm.as_str()))
    {
        return None;
    }
    let slice = text[clause_start..kept[end - 1].word.end].trim();
    Some(slice.to_string())
}

/// Phrase ends that add nothing ("no windows *here*"), longest first.
const FILLER_ENDS: &[&[&str]] = &[
    &["in", "this", "room"],
    &["in", "the", "room"],
    &["that", "i", "can", "see"],
    &["i", "can", "see"],
    &["from", "here"],
    &["around", "here"],
    &["in", "here"],
    &["at", "all"],
    &["to", "be", "seen"],
    &["here"],
    &["there"],
    &["around"],
    &["anywhere"],
    &["nearby"],
    &["either"],
    &["though"],
    &["anymore"],
    &["visible"],
    &["please"],
    &["really"],
];

/// Words after which a phrase has ended ("no window *that* opens", "no tv *because* ...").
const PHRASE_ENDS: &[&str] = &[
    "that", "which", "who", "because", "since", "so", "if", "when", "as", "but", "though",
    "although", "while", "whereas", "i",
];

/// Words that name no object: a phrase of only these is elided ("I don't see it").
const PRONOUNS: &[&str] = &[
    "it", "one", "them", "that", "this", "those", "these", "any", "anything", "much", "many",
    "such", "thing",
];

/// Leading words dropped from a phrase: "any chairs" → "chairs".
const LEADING_DROPS: &[&[&str]] = &[
    &["signs", "of"],
    &["sign", "of"],
    &["trace", "of"],
    &["any"],
    &["some"],
    &["single"],
];

/// Determiners that a phrase keeps ("the bathroom", "my bed").
const KEPT_DETERMINERS: &[&str] = &[
    "a", "an", "the", "my", "this", "these", "those", "our", "your", "his", "her", "their",
];

/// Nouns without a plural that take no article ("no furniture" → "furniture").
const MASS_NOUNS: &[&str] = &[
    "furniture",
    "artwork",
    "art",
    "wallpaper",
    "carpeting",
    "flooring",
    "clutter",
    "stuff",
    "decor",
    "decoration",
    "water",
    "grass",
    "glass",
    "wood",
    "paint",
    "tile",
    "tiling",
    "greenery",
    "sunlight",
    "light",
    "lighting",
    "equipment",
    "luggage",
    "laundry",
    "storage",
    "space",
];

/// Prepositions that end a phrase's head noun ("no picture *on* the wall": head "picture").
const PREPOSITIONS: &[&str] = &[
    "on", "in", "at", "near", "by", "next", "above", "below", "under", "behind", "beside", "of",
    "with", "to", "from", "over", "against", "between", "around", "inside", "outside", "for",
];

/// The negated phrases of a negation's object tokens (rules in the module docs).
fn object_phrases(tokens: &[Token]) -> Vec<String> {
    let end = tokens
        .iter()
        .position(|t| PHRASE_ENDS.contains(&t.norm.as_str()))
        .unwrap_or(tokens.len());
    let tokens = &tokens[..end];
    // Split at coordinators and commas: "windows, doors or rugs".
    let mut pieces: Vec<Vec<&str>> = vec![Vec::new()];
    for t in tokens {
        if ["or", "nor", "and"].contains(&t.norm.as_str()) {
            pieces.push(Vec::new());
            continue;
        }
        pieces
            .last_mut()
            .expect("never empty")
            .push(t.norm.as_str());
        if t.comma_after {
            pieces.push(Vec::new());
        }
    }
    pieces
        .into_iter()
        .filter_map(|piece| normalise_phrase(&piece))
        .collect()
}

fn normalise_phrase(words: &[&str]) -> Option<String> {
    let mut words = words;
    loop {
        let before = words.len();
        for filler in FILLER_ENDS {
            if words.ends_with(filler) {
                words = &words[..words.len() - filler.len()];
            }
        }
        for lead in LEADING_DROPS {
            if words.starts_with(lead) {
                words = &words[lead.len()..];
            }
        }
        if words.len() == before {
            break;
        }
    }
    if words.is_empty() || words.iter().all(|w| PRONOUNS.contains(w)) {
        return None;
    }
    let phrase = words.join(" ");
    let first = words[0];
    if KEPT_DETERMINERS.contains(&first) || first.chars().all(|c| c.is_ascii_digit()) {
        return Some(phrase);
    }
    let head_end = words
        .iter()
        .position(|w| PREPOSITIONS.contains(w))
        .filter(|&p| p > 0)
        .unwrap_or(words.len());
    let head = words[head_end - 1];
    if is_plural(head) || MASS_NOUNS.contains(&head) {
        return Some(phrase);
    }
    let article = if first.starts_with(['a', 'e', 'i', 'o', 'u']) {
        "an"
    } else {
        "a"
    };
    Some(format!("{article} {phrase}"))
}

/// An English plural by its ending: "chairs", "boxes", not "glass", "cactus", "tennis".
fn is_plural(word: &str) -> bool {
    word.len() > 3
        && word.ends_with('s')
        && !word.ends_with("ss")
        && !word.ends_with("us")
        && !word.ends_with("is")
}

/// Joins positive pieces: a trailing `,;:` and leading connectors dropped; a piece follows a
/// sentence end after a space and anything else after ", ".
fn join_positive<'a>(pieces: impl Iterator<Item = &'a str>) -> String {
    let mut out = String::new();
    for piece in pieces {
        let mut piece = piece.trim().trim_end_matches([',', ';', ':']).trim_end();
        loop {
            let first = piece.split_whitespace().next().unwrap_or("");
            if !EDGE_CONNECTORS.contains(&first.to_lowercase().as_str()) || first == piece {
                break;
            }
            piece = piece[first.len()..].trim_start();
        }
        if piece.is_empty() {
            continue;
        }
        if !out.is_empty() {
            out.push_str(if out.ends_with(['.', '!', '?']) {
                " "
            } else {
                ", "
            });
        }
        out.push_str(piece);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The utterance's negated phrases and positive text.
    fn read_of(utterance: &str) -> (Vec<String>, String) {
        let r = read(utterance);
        (r.negated, r.positive)
    }

    /// The rules of the utterance's clauses.
    fn rules(utterance: &str) -> Vec<Rule> {
        read(utterance).clauses.iter().map(|c| c.rule).collect()
    }

    fn against(utterance: &str) -> Vec<String> {
        read(utterance).negated
    }

    #[test]
    fn no_negation_goes_through_unchanged() {
        for text in [
            "I'm in a bedroom, there's a window on my left.",
            "  a Kitchen with   two sinks ",
            "",
            "knots on the notice board",
            "note: a piano",
        ] {
            let r = read(text);
            assert_eq!(r.positive, text);
            assert!(r.negated.is_empty() && !r.negated_answer);
            assert_eq!(r.clauses.len(), 1);
            assert_eq!(r.clauses[0].rule, Rule::NoNegation);
        }
    }

    #[test]
    fn not_only_but_is_positive_as_written() {
        let text = "not only a bed but also a desk";
        assert_eq!(rules(text), [Rule::NotOnlyBut]);
        assert_eq!(read_of(text), (vec![], text.to_string()));
        assert_eq!(
            rules("not just a sofa, but a piano too"),
            [Rule::NotOnlyBut, Rule::NoNegation]
        );
    }

    #[test]
    fn idioms_are_positive_as_written() {
        let text = "no doubt there's a piano";
        assert_eq!(rules(text), [Rule::Idiom]);
        assert_eq!(read_of(text), (vec![], text.to_string()));
        assert_eq!(rules("there's nothing but a bed"), [Rule::Idiom]);
        // A comma after a negation word does not cut before a word that starts no clause.
        assert_eq!(rules("no problem, a sofa"), [Rule::Idiom]);
    }

    #[test]
    fn hedges_are_positive_as_written() {
        for text in [
            "I'm not sure it's a kitchen",
            "not certain",
            "I don't know, a bedroom maybe",
            "I can't tell",
            "no idea",
            "I don't remember",
        ] {
            let r = read(text);
            assert_eq!(r.clauses[0].rule, Rule::Hedge, "{text}");
            assert_eq!(r.positive, text);
            assert!(r.negated.is_empty() && !r.negated_answer);
        }
    }

    #[test]
    fn nobody_is_positive_as_written() {
        assert_eq!(rules("nobody is here"), [Rule::Nobody]);
        assert_eq!(rules("there's no one in the kitchen"), [Rule::Nobody]);
        assert_eq!(read("nobody is here").positive, "nobody is here");
    }

    #[test]
    fn double_negation_is_positive_as_written() {
        for text in [
            "it's not that there's no window",
            "not without a view",
            "I can't not see the piano",
        ] {
            assert_eq!(rules(text), [Rule::DoubleNegation], "{text}");
            assert_eq!(read_of(text), (vec![], text.to_string()));
        }
    }

    #[test]
    fn a_bare_no_is_a_negated_answer() {
        for text in [
            "no",
            "No.",
            "nope",
            "nah!",
            "no no",
            "not really",
            "Not at all.",
        ] {
            let r = read(text);
            assert_eq!(rules(text), [Rule::AnswerNo], "{text}");
            assert!(r.negated_answer && r.negated.is_empty(), "{text}");
            assert_eq!(r.positive, "");
        }
        let r = read("no, I'm in the hallway");
        assert_eq!(
            rules("no, I'm in the hallway"),
            [Rule::AnswerNo, Rule::NoNegation]
        );
        assert!(r.negated_answer);
        assert_eq!(r.positive, "I'm in the hallway");
        // Without the comma, a pronoun after the "no" still makes it an answer.
        let r = read("no I'm in the hallway");
        assert!(r.negated_answer);
        assert_eq!(r.positive, "I'm in the hallway");
    }

    #[test]
    fn an_elided_negation_is_a_negated_answer() {
        for text in [
            "no, there isn't",
            "there aren't",
            "I don't see it",
            "it's not",
            "I can't see any",
        ] {
            let r = read(text);
            assert!(r.negated_answer && r.negated.is_empty(), "{text}: {r:?}");
            assert_eq!(
                r.clauses.last().unwrap().rule,
                Rule::ElidedNegation,
                "{text}"
            );
        }
        assert_eq!(
            rules("no, there isn't"),
            [Rule::AnswerNo, Rule::ElidedNegation]
        );
    }

    #[test]
    fn an_answer_that_names_its_object_is_not_a_bare_answer() {
        let r = read("no, it's not the bathroom");
        assert_eq!(r.negated, ["the bathroom"]);
        assert!(!r.negated_answer);
        assert_eq!(r.positive, "");
        assert_eq!(
            rules("no, it's not the bathroom"),
            [Rule::AnswerNo, Rule::NotA]
        );
    }

    #[test]
    fn there_is_no() {
        assert_eq!(against("there is no window"), ["a window"]);
        assert_eq!(against("There's no TV."), ["a tv"]);
        assert_eq!(against("there isn't a tv"), ["a tv"]);
        assert_eq!(against("there aren't any chairs"), ["chairs"]);
        assert_eq!(against("there are no chairs"), ["chairs"]);
        assert_eq!(against("there was no old piano"), ["an old piano"]);
        assert_eq!(against("theres no rug"), ["a rug"]);
        assert_eq!(against("there’s no sign of a fireplace"), ["a fireplace"]);
        assert_eq!(rules("there is no window"), [Rule::ThereIsNo]);
    }

    #[test]
    fn cannot_see() {
        assert_eq!(against("I can't see a bed"), ["a bed"]);
        assert_eq!(against("I don't see a mirror"), ["a mirror"]);
        assert_eq!(against("i cant see any plants"), ["plants"]);
        assert_eq!(against("I cannot find the stairs"), ["the stairs"]);
        assert_eq!(
            against("I see no pictures on the wall"),
            ["pictures on the wall"]
        );
        assert_eq!(rules("I don't see a mirror"), [Rule::CannotSee]);
    }

    #[test]
    fn has_no() {
        let r = read("the bathroom has no window");
        assert_eq!(r.negated, ["a window"]);
        assert_eq!(r.positive, "the bathroom");
        assert_eq!(rules("the bathroom has no window"), [Rule::HasNo]);
        // A subject that says nothing is not kept.
        assert_eq!(
            read_of("it doesn't have a tv"),
            (vec!["a tv".into()], String::new())
        );
        assert_eq!(against("the room hasn't got any curtains"), ["curtains"]);
    }

    #[test]
    fn not_in() {
        assert_eq!(against("not in the kitchen"), ["the kitchen"]);
        assert_eq!(against("I'm not in a bedroom"), ["a bedroom"]);
        assert_eq!(against("I am not inside the garage"), ["the garage"]);
        assert_eq!(rules("not in the kitchen"), [Rule::NotIn]);
    }

    #[test]
    fn not_a() {
        assert_eq!(against("not a kitchen"), ["a kitchen"]);
        assert_eq!(against("it's not the bathroom"), ["the bathroom"]);
        assert_eq!(against("this isn't a bedroom"), ["a bedroom"]);
        assert_eq!(against("not any chairs"), ["chairs"]);
        assert_eq!(rules("not a kitchen"), [Rule::NotA]);
    }

    #[test]
    fn neither_nor() {
        assert_eq!(against("neither a bed nor a desk"), ["a bed", "a desk"]);
        assert_eq!(
            against("there's neither sofa nor chairs"),
            ["a sofa", "chairs"]
        );
        assert_eq!(rules("neither a bed nor a desk"), [Rule::NeitherNor]);
    }

    #[test]
    fn without() {
        assert_eq!(
            read_of("without a rug"),
            (vec!["a rug".into()], String::new())
        );
        let r = read("a small room without windows");
        assert_eq!(r.negated, ["windows"]);
        assert_eq!(r.positive, "a small room");
        assert_eq!(rules("without a rug"), [Rule::Without]);
    }

    #[test]
    fn no_noun() {
        assert_eq!(against("no windows here"), ["windows"]);
        assert_eq!(against("no window in this room"), ["a window"]);
        assert_eq!(against("no furniture at all"), ["furniture"]);
        let r = read("a bathroom with no rug");
        assert_eq!(r.negated, ["a rug"]);
        assert_eq!(r.positive, "a bathroom");
        // "a room" says nothing on its own.
        assert_eq!(
            read_of("a room with no rug"),
            (vec!["a rug".into()], String::new())
        );
        assert_eq!(rules("no windows here"), [Rule::NoNoun]);
    }

    #[test]
    fn nothing_is_no_evidence() {
        for text in [
            "nothing on the walls",
            "there's nothing here",
            "none of the lights are on",
        ] {
            let r = read(text);
            assert_eq!(rules(text), [Rule::Nothing], "{text}");
            assert_eq!(r.positive, "");
            assert!(r.negated.is_empty() && !r.negated_answer);
        }
    }

    #[test]
    fn other_negations_are_unread_and_no_evidence() {
        for text in [
            "the room is not big",
            "I've never been here",
            "the tv is no longer there",
            "I don't think there is a tv",
        ] {
            let r = read(text);
            assert_eq!(rules(text), [Rule::Unread], "{text}");
            assert_eq!(r.positive, "");
            assert!(r.negated.is_empty() && !r.negated_answer);
        }
    }

    #[test]
    fn clauses_are_cut_at_punctuation_and_connectors() {
        let r = read("I'm in a bedroom, there is no window, and the walls are blue.");
        assert_eq!(r.negated, ["a window"]);
        assert_eq!(r.positive, "I'm in a bedroom, the walls are blue.");
        let r = read("there is a sofa but no tv. A lamp is on.");
        assert_eq!(r.negated, ["a tv"]);
        assert_eq!(r.positive, "there is a sofa, A lamp is on.");
        let r = read("a bed and no window or there's a lamp");
        assert_eq!(r.negated, ["a window"]);
        assert_eq!(r.positive, "a bed, there's a lamp");
    }

    #[test]
    fn a_list_stays_under_its_negation() {
        assert_eq!(
            against("no windows, doors or rugs"),
            ["windows", "doors", "rugs"]
        );
        assert_eq!(against("there's no tv and no sofa"), ["a tv", "a sofa"]);
        assert_eq!(against("no tables and chairs"), ["tables", "chairs"]);
        // A clause starter after the comma ends the list.
        let r = read("no windows, the walls are bare");
        assert_eq!(r.negated, ["windows"]);
        assert_eq!(r.positive, "the walls are bare");
    }

    #[test]
    fn phrases_are_normalised() {
        assert_eq!(against("there is no window that I can see"), ["a window"]);
        assert_eq!(against("no umbrella stand either"), ["an umbrella stand"]);
        assert_eq!(against("no picture on the wall"), ["a picture on the wall"]);
        assert_eq!(against("no glass"), ["glass"]);
        assert_eq!(against("no cactus"), ["a cactus"]);
        assert_eq!(against("there are no 2 beds"), ["2 beds"]);
        assert_eq!(against("I DON’T SEE A MIRROR!"), ["a mirror"]);
    }

    /// The examples of the module docs' table, each read by its rule.
    #[test]
    fn the_table_examples_are_read_by_their_rules() {
        let table: [(Rule, &str, &[&str]); 18] = [
            (Rule::NoNegation, "a bed and a lamp", &[]),
            (Rule::NotOnlyBut, "not only a bed but also a desk", &[]),
            (Rule::Idiom, "no doubt there's a piano", &[]),
            (Rule::Hedge, "I'm not sure it's a kitchen", &[]),
            (Rule::Nobody, "nobody is here", &[]),
            (Rule::DoubleNegation, "it's not that there's no window", &[]),
            (Rule::AnswerNo, "no", &[]),
            (Rule::ElidedNegation, "there isn't", &[]),
            (Rule::ThereIsNo, "there aren't any chairs", &["chairs"]),
            (Rule::CannotSee, "I can't see a bed", &["a bed"]),
            (Rule::HasNo, "the bathroom has no window", &["a window"]),
            (Rule::NotIn, "I'm not in the kitchen", &["the kitchen"]),
            (Rule::NotA, "it's not the bathroom", &["the bathroom"]),
            (
                Rule::NeitherNor,
                "neither a bed nor a desk",
                &["a bed", "a desk"],
            ),
            (Rule::Without, "a bathroom without windows", &["windows"]),
            (Rule::NoNoun, "no windows here", &["windows"]),
            (Rule::Nothing, "nothing on the walls", &[]),
            (Rule::Unread, "the room is not big", &[]),
        ];
        assert_eq!(table.map(|(r, _, _)| r), Rule::ALL);
        for (rule, example, negated) in table {
            let r = read(example);
            assert_eq!(r.clauses.len(), 1, "{example}: {r:?}");
            assert_eq!(r.clauses[0].rule, rule, "{example}");
            assert_eq!(r.negated, negated, "{example}");
            assert_eq!(r.negated_answer, rule.is_answer(), "{example}");
        }
        let names: std::collections::HashSet<&str> = Rule::ALL.iter().map(|r| r.name()).collect();
        assert_eq!(names.len(), Rule::ALL.len());
    }

    #[test]
    fn clauses_cover_every_word_in_order_on_generated_utterances() {
        use rand::{Rng, SeedableRng};
        const PIECES: &[&str] = &[
            "no", "not", "there's", "isn't", "a", "window", "bed,", "and", "but", "without",
            "nothing", "I", "can't", "see", "the", "kitchen.", "nope", "neither", "nor", "only",
            "chairs", "here", "in", "with", "doubt", "sure", "“no”", "1.5", "e.g.", "?",
        ];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for _ in 0..2000 {
            let n = rng.random_range(0..30);
            let text: Vec<&str> = (0..n)
                .map(|_| PIECES[rng.random_range(0..PIECES.len())])
                .collect();
            let text = text.join(if rng.random_bool(0.2) { "  " } else { " " });
            let r = read(&text);
            let got: Vec<&str> = r
                .clauses
                .iter()
                .flat_map(|c| c.text.split_whitespace())
                .collect();
            assert_eq!(got, text.split_whitespace().collect::<Vec<_>>(), "{text:?}");
            assert_eq!(read(&text), r, "{text:?}");
            assert!(r.negated.iter().all(|p| !p.is_empty()), "{text:?}: {r:?}");
            assert!(!r.negated_answer || r.negated.is_empty(), "{text:?}");
        }
    }

    #[test]
    fn long_utterances_take_linear_time() {
        let text = "there is no window. a bed and not a lamp, ".repeat(5_000);
        let started = std::time::Instant::now();
        let r = read(&text);
        assert_eq!(r.negated.len(), 10_000);
        // About 2 s in a debug build; quadratic work on 45,000 words would take many minutes.
        assert!(started.elapsed().as_secs() < 30, "{:?}", started.elapsed());
    }

    #[test]
    fn odd_input_never_panics() {
        for text in [
            "",
            " ",
            ",",
            "no,",
            ", no",
            "n't",
            "'",
            "no no no no",
            "not",
            "without",
            "neither",
            "nor",
            "there is no",
            "not the",
            "…no…",
            "NO!!!",
            "no, , ,",
            "без окон",
            "🙂 no 🙂",
            "there's",
            "can't",
            "\n\nno\n",
        ] {
            let r = read(text);
            for c in &r.clauses {
                assert!(text.contains(&c.text), "{text:?}: {c:?}");
            }
        }
        assert!(read("without").negated_answer);
        assert!(read("there is no").negated_answer);
    }
}
