//! Long descriptions split into parts that each fit the text encoder's context, instead of
//! being cut at it.
//!
//! [`split_to_fit`] takes a text, the context length (77 for CLIP:
//! [`crate::model::tokenize::ClipTokenizer::context_length`]) and a function that counts a
//! text's tokens the way the encoder will see them, bos and eos included (the tokenizer's
//! [`crate::model::tokenize::Tokens::untruncated_len`]). A text that fits is one part, the
//! text unchanged. A longer one is cut, coarsest first:
//!
//! 1. into **sentences** ([`sentence_spans`]): after `.`, `!`, `?`, `;` or `…` followed by
//!    whitespace, and at every line break. A full stop does not end a sentence inside a
//!    number (`2.5 m`: no whitespace follows it), after a title or a "for example"
//!    abbreviation (`Mr.`, `Dr.`, `St.`, `e.g.`, `i.e.`, `vs.`, `approx.`, ...: never), or after
//!    `etc.`, an abbreviation with inner dots (`a.m.`, `U.S.`) or an ellipsis (`...`, `…`)
//!    unless the next word starts with a capital letter. Consecutive sentences are packed
//!    greedily into parts that fit ([`PartKind::Sentences`]);
//! 2. a sentence that does not fit on its own is cut into **clauses**: after a comma or colon
//!    followed by whitespace, and before the words `and`, `but` and `with`; consecutive
//!    clauses are packed the same way ([`PartKind::Clauses`]);
//! 3. a clause that still does not fit is cut into windows of whole **words**
//!    ([`PartKind::Words`]); only these parts have [`Part::clause_exceeds_context`] set, and
//!    the caller warns only for them. A single word longer than the context stays one part
//!    with more tokens than the context; the encoder then truncates it.
//!
//! Every cut is at whitespace, so each whitespace-separated word of the input is in exactly
//! one part, in order; a part is the input's text from its first word to its last, with the
//! whitespace around it trimmed. The result is a function of the text, the context and the
//! counts alone. English punctuation only: other scripts' sentence marks (`。`, `।`) are not
//! boundaries.
//!
//! Why not Unicode's sentence boundaries (UAX #29, `unicode-segmentation`, already in the
//! tree through `tokenizers`)? People type descriptions in lower case ("i'm in a bathroom.
//! there's a sink"), and UAX #29 does not break before a lower-case word; nor does it break
//! at `;`, and it breaks after `Mr.` before a name.
use std::ops::Range;

/// How a part of a split text came about.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PartKind {
    /// The whole text: it fits the context.
    Whole,
    /// One or more whole sentences.
    Sentences,
    /// One or more whole clauses of a sentence that does not fit on its own.
    Clauses,
    /// A window of whole words of a clause that does not fit on its own.
    Words,
}

impl PartKind {
    /// The kind's name in lower case (`whole`, `sentences`, `clauses`, `words`), for JSON.
    pub fn as_str(self) -> &'static str {
        match self {
            PartKind::Whole => "whole",
            PartKind::Sentences => "sentences",
            PartKind::Clauses => "clauses",
            PartKind::Words => "words",
        }
    }
}

/// One part of a split text.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Part {
    /// The part's text: the input unchanged for [`PartKind::Whole`], else a slice of it
    /// from its first word to its last.
    pub text: String,
    /// How it came about.
    pub kind: PartKind,
    /// Its token count, as the counting function gave it.
    pub tokens: usize,
    /// The clause it comes from is longer than the context on its own, so it had to be cut
    /// between words (or it is one word longer than the context): the one case to warn about.
    pub clause_exceeds_context: bool,
}

/// Splits `text` into parts of at most `context` tokens each, as counted by `count_tokens`
/// (bos and eos included); see the module docs for where it cuts.
pub fn split_to_fit(text: &str, context: usize, count_tokens: impl Fn(&str) -> usize) -> Vec<Part> {
    let tokens = count_tokens(text);
    let sentences = sentence_spans(text);
    if tokens <= context || sentences.is_empty() {
        return vec![Part {
            text: text.to_string(),
            kind: PartKind::Whole,
            tokens,
            clause_exceeds_context: false,
        }];
    }
    let mut splitter = Splitter {
        text,
        context,
        count: &count_tokens,
        parts: Vec::new(),
    };
    splitter.pack(&sentences, PartKind::Sentences);
    splitter.parts
}

struct Splitter<'a, F: Fn(&str) -> usize> {
    text: &'a str,
    context: usize,
    count: &'a F,
    parts: Vec<Part>,
}

impl<F: Fn(&str) -> usize> Splitter<'_, F> {
    /// Packs consecutive units greedily into parts of `kind`; a unit that does not fit alone
    /// goes down a level (sentence -> clauses -> words).
    fn pack(&mut self, units: &[Range<usize>], kind: PartKind) {
        // The open part: its byte range and token count.
        let mut open: Option<(Range<usize>, usize)> = None;
        for unit in units {
            if let Some((range, _)) = &open {
                let joined = range.start..unit.end;
                let tokens = (self.count)(&self.text[joined.clone()]);
                if tokens <= self.context {
                    open = Some((joined, tokens));
                    continue;
                }
            }
            if let Some((range, tokens)) = open.take() {
                self.push(range, kind, tokens);
            }
            let tokens = (self.count)(&self.text[unit.clone()]);
            if tokens <= self.context {
                open = Some((unit.clone(), tokens));
                continue;
            }
            match kind {
                PartKind::Sentences => {
                    let clauses = clause_spans(self.text, unit.clone());
                    if clauses.len() > 1 {
                        self.pack(&clauses, PartKind::Clauses);
                    } else {
                        self.pack(&word_spans(self.text, unit.clone()), PartKind::Words);
                    }
                }
                PartKind::Clauses => {
                    self.pack(&word_spans(self.text, unit.clone()), PartKind::Words)
                }
                // One word longer than the context: nothing smaller to cut it into.
                PartKind::Words | PartKind::Whole => self.push(unit.clone(), kind, tokens),
            }
        }
        if let Some((range, tokens)) = open {
            self.push(range, kind, tokens);
        }
    }

    fn push(&mut self, range: Range<usize>, kind: PartKind, tokens: usize) {
        self.parts.push(Part {
            text: self.text[range].to_string(),
            kind,
            tokens,
            clause_exceeds_context: kind == PartKind::Words,
        });
    }
}

/// Titles and "for example" abbreviations: a full stop after them never ends a sentence.
/// Lower case, without the final dot.
const NEVER_ENDS: &[&str] = &[
    "mr", "mrs", "ms", "dr", "prof", "st", "sr", "jr", "vs", "cf", "approx", "fig", "e.g", "i.e",
    "eg", "ie",
];

/// Abbreviations that may also end a sentence: they do when the next word is capitalised.
const MAY_END: &[&str] = &["etc", "a.m", "p.m"];

/// Closing marks that belong to the sentence before them (`he said "stop." then`).
fn is_closing(c: char) -> bool {
    matches!(c, '"' | '\'' | ')' | ']' | '}' | '”' | '’' | '»')
}

fn is_terminator(c: char) -> bool {
    matches!(c, '.' | '!' | '?' | ';' | '…')
}

fn is_line_break(c: char) -> bool {
    matches!(c, '\n' | '\r' | '\u{2028}' | '\u{2029}' | '\u{0085}')
}

/// The sentences of `text` as byte ranges, trimmed of surrounding whitespace, in order
/// (rules in the module docs). Whitespace-only text has none.
pub fn sentence_spans(text: &str) -> Vec<Range<usize>> {
    let mut spans = Vec::new();
    let mut start = 0;
    let mut chars = text.char_indices().peekable();
    while let Some((i, c)) = chars.next() {
        let end = if is_line_break(c) {
            Some(i)
        } else if is_terminator(c) {
            // The whole run of terminators and closing marks ("?!", "...", `."`).
            let mut run_end = i + c.len_utf8();
            while let Some(&(j, d)) = chars.peek() {
                if !(is_terminator(d) || is_closing(d)) {
                    break;
                }
                run_end = j + d.len_utf8();
                chars.next();
            }
            let next_is_space = chars.peek().is_none_or(|&(_, d)| d.is_whitespace());
            (next_is_space && ends_sentence(text, start, i, run_end)).then_some(run_end)
        } else {
            None
        };
        if let Some(end) = end {
            push_trimmed(&mut spans, text, start..end);
            start = end;
        }
    }
    push_trimmed(&mut spans, text, start..text.len());
    spans
}

/// Whether the terminator run `text[run_start..run_end]`, followed by whitespace, ends the
/// sentence that began at `sentence_start`.
fn ends_sentence(text: &str, sentence_start: usize, run_start: usize, run_end: usize) -> bool {
    let run: String = text[run_start..run_end]
        .chars()
        .filter(|&c| !is_closing(c))
        .collect();
    let next_word_capitalised = || {
        text[run_end..]
            .trim_start()
            .chars()
            .next()
            .is_some_and(char::is_uppercase)
    };
    if run.contains(['!', '?', ';']) {
        return true;
    }
    if run != "." {
        // An ellipsis: a pause, unless a new sentence visibly starts.
        return next_word_capitalised();
    }
    let before = &text[sentence_start..run_start];
    let word = before
        .rsplit(char::is_whitespace)
        .next()
        .unwrap_or("")
        .trim_start_matches(|c: char| !c.is_alphanumeric())
        .to_lowercase();
    if NEVER_ENDS.contains(&word.as_str()) {
        return false;
    }
    if MAY_END.contains(&word.as_str()) || is_dotted_abbreviation(&word) {
        return next_word_capitalised();
    }
    true
}

/// `u.s`, `d.c`, `u.k` (the final dot already cut off): letters in groups of one or two,
/// joined by dots. Not `2.5` (a number) nor `example.com` (a name).
fn is_dotted_abbreviation(word: &str) -> bool {
    word.contains('.')
        && word
            .split('.')
            .all(|g| (1..=2).contains(&g.chars().count()) && g.chars().all(char::is_alphabetic))
}

/// Pushes `range` trimmed of whitespace, if anything is left.
fn push_trimmed(spans: &mut Vec<Range<usize>>, text: &str, range: Range<usize>) {
    let slice = &text[range.clone()];
    let lead = slice.len() - slice.trim_start().len();
    let trail = slice.len() - slice.trim_end().len();
    if lead + trail < slice.len() {
        spans.push(range.start + lead..range.end - trail);
    }
}

/// Words that begin a new clause when a sentence is cut into clauses.
const CLAUSE_CONNECTORS: &[&str] = &["and", "but", "with"];

/// The clauses of the sentence `text[sentence]`: cut after `,` or `:` followed by whitespace
/// and before [`CLAUSE_CONNECTORS`]; trimmed byte ranges of `text`, in order.
pub(crate) fn clause_spans(text: &str, sentence: Range<usize>) -> Vec<Range<usize>> {
    let mut spans = Vec::new();
    let mut start = sentence.start;
    for word in word_spans(text, sentence.clone()) {
        let w = &text[word.clone()];
        // Cut before a connector (not when it is the clause's first word).
        let bare = w
            .trim_matches(|c: char| !c.is_alphanumeric())
            .to_lowercase();
        if word.start > start && CLAUSE_CONNECTORS.contains(&bare.as_str()) {
            push_trimmed(&mut spans, text, start..word.start);
            start = word.start;
        }
        // Cut after a word ending in a comma or colon (a closing quote may follow it).
        let mark = w.trim_end_matches(is_closing);
        if mark.ends_with([',', ':']) {
            push_trimmed(&mut spans, text, start..word.end);
            start = word.end;
        }
    }
    push_trimmed(&mut spans, text, start..sentence.end);
    spans
}

/// The whitespace-separated words of `text[range]`, as byte ranges of `text`.
pub(crate) fn word_spans(text: &str, range: Range<usize>) -> Vec<Range<usize>> {
    let mut spans = Vec::new();
    let mut word_start = None;
    for (i, c) in text[range.clone()].char_indices() {
        let at = range.start + i;
        match (c.is_whitespace(), word_start) {
            (true, Some(s)) => {
                spans.push(s..at);
                word_start = None;
            }
            (false, None) => word_start = Some(at),
            _ => {}
        }
    }
    if let Some(s) = word_start {
        spans.push(s..range.end);
    }
    spans
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// A stand-in for CLIP's count: one token per word, plus bos and eos.
    fn words_plus_two(text: &str) -> usize {
        text.split_whitespace().count() + 2
    }

    fn sentences(text: &str) -> Vec<&str> {
        sentence_spans(text).into_iter().map(|r| &text[r]).collect()
    }

    fn texts(parts: &[Part]) -> Vec<&str> {
        parts.iter().map(|p| p.text.as_str()).collect()
    }

    #[test]
    fn a_text_that_fits_is_one_part_unchanged() {
        let text = "  I'm in a bathroom.  The wallpaper is ugly. ";
        let parts = split_to_fit(text, 77, words_plus_two);
        assert_eq!(
            parts,
            [Part {
                text: text.to_string(),
                kind: PartKind::Whole,
                tokens: 10,
                clause_exceeds_context: false,
            }]
        );
        // Exactly the context still fits.
        let parts = split_to_fit("a b c", 5, words_plus_two);
        assert_eq!(parts[0].kind, PartKind::Whole);
        let parts = split_to_fit("", 77, words_plus_two);
        assert_eq!(texts(&parts), [""]);
    }

    #[test]
    fn sentences_end_at_terminators_followed_by_whitespace_and_at_line_breaks() {
        assert_eq!(
            sentences("a bed. a lamp! a desk? a rug; a sofa\na chair\r\n\n  a tv"),
            [
                "a bed.", "a lamp!", "a desk?", "a rug;", "a sofa", "a chair", "a tv"
            ]
        );
        // Lower case after the stop still starts a sentence (how people type).
        assert_eq!(
            sentences("i'm in a bathroom. there's a sink"),
            ["i'm in a bathroom.", "there's a sink"]
        );
        // A run of marks and closing quotes belongs to the sentence it ends.
        assert_eq!(
            sentences("is that a piano?! yes. he said \"stop.\" then left"),
            [
                "is that a piano?!",
                "yes.",
                "he said \"stop.\"",
                "then left"
            ]
        );
        assert_eq!(sentences(" \n\t "), Vec::<&str>::new());
    }

    #[test]
    fn decimals_and_dots_inside_words_do_not_end_sentences() {
        assert_eq!(
            sentences("the room is 2.5 m wide. it has 3.5.1 things"),
            ["the room is 2.5 m wide.", "it has 3.5.1 things"]
        );
        assert_eq!(
            sentences("see www.example.com now"),
            ["see www.example.com now"]
        );
        assert_eq!(
            sentences("it is 2.5. the U.S. flag. a U.S. Flag"),
            ["it is 2.5.", "the U.S. flag.", "a U.S.", "Flag"]
        );
    }

    #[test]
    fn titles_and_for_example_abbreviations_never_end_sentences() {
        assert_eq!(
            sentences("a portrait of Mr. Smith, e.g. Dr. Who. Then a door"),
            ["a portrait of Mr. Smith, e.g. Dr. Who.", "Then a door"]
        );
        assert_eq!(
            sentences("some furniture (e.g. a sofa) near St. Mary's"),
            ["some furniture (e.g. a sofa) near St. Mary's"]
        );
    }

    #[test]
    fn etc_and_dotted_abbreviations_end_a_sentence_only_before_a_capital() {
        assert_eq!(
            sentences("chairs, tables etc. and a lamp. lamps etc. The end"),
            ["chairs, tables etc. and a lamp.", "lamps etc.", "The end"]
        );
        assert_eq!(
            sentences("it was 5 p.m. when i came. at 9 a.m. It was dark"),
            ["it was 5 p.m. when i came.", "at 9 a.m.", "It was dark"]
        );
    }

    #[test]
    fn an_ellipsis_ends_a_sentence_only_before_a_capital() {
        assert_eq!(
            sentences("a bed... and a lamp… maybe. a rug... The window"),
            ["a bed... and a lamp… maybe.", "a rug...", "The window"]
        );
    }

    #[test]
    fn sentences_are_packed_greedily() {
        // Each sentence is 3 words; 2 sentences + bos/eos = 8 tokens fit a context of 8.
        let text = "a red bed. a blue lamp. a green rug. a white desk. a tall door.";
        let parts = split_to_fit(text, 8, words_plus_two);
        assert_eq!(
            texts(&parts),
            [
                "a red bed. a blue lamp.",
                "a green rug. a white desk.",
                "a tall door."
            ]
        );
        assert!(parts.iter().all(|p| p.kind == PartKind::Sentences));
        assert!(parts.iter().all(|p| !p.clause_exceeds_context));
        assert_eq!(
            parts.iter().map(|p| p.tokens).collect::<Vec<_>>(),
            [8, 8, 5]
        );
    }

    #[test]
    fn a_sentence_too_long_is_cut_into_clauses() {
        let text =
            "short one. a big bed, a lamp on a table and a rug but no tv with a remote. end.";
        let parts = split_to_fit(text, 7, words_plus_two);
        assert_eq!(
            texts(&parts),
            [
                "short one.",
                "a big bed,",
                "a lamp on a table",
                "and a rug",
                "but no tv",
                "with a remote.",
                "end."
            ]
        );
        let kinds: Vec<PartKind> = parts.iter().map(|p| p.kind).collect();
        use PartKind::*;
        assert_eq!(
            kinds,
            [
                Sentences, Clauses, Clauses, Clauses, Clauses, Clauses, Sentences
            ]
        );
        assert!(parts.iter().all(|p| !p.clause_exceeds_context));
        // Clauses are packed too.
        let parts = split_to_fit("a bed, a lamp, a rug, a desk and a tv.", 7, words_plus_two);
        assert_eq!(
            texts(&parts),
            ["a bed, a lamp,", "a rug, a desk", "and a tv."]
        );
    }

    #[test]
    fn a_clause_too_long_is_cut_into_word_windows_and_flagged() {
        let text = "one two three four five six seven, eight.";
        let parts = split_to_fit(text, 5, words_plus_two);
        assert_eq!(
            texts(&parts),
            ["one two three", "four five six", "seven,", "eight."]
        );
        // Word windows stay within their clause: "seven," is not packed with "eight.".
        let flags: Vec<(PartKind, bool)> = parts
            .iter()
            .map(|p| (p.kind, p.clause_exceeds_context))
            .collect();
        assert_eq!(
            flags,
            [
                (PartKind::Words, true),
                (PartKind::Words, true),
                (PartKind::Words, true),
                (PartKind::Clauses, false)
            ]
        );
        // A sentence without clause boundaries goes straight to words.
        let parts = split_to_fit("a b c d e f", 4, words_plus_two);
        assert_eq!(texts(&parts), ["a b", "c d", "e f"]);
        assert!(parts.iter().all(|p| p.kind == PartKind::Words));
    }

    #[test]
    fn a_word_longer_than_the_context_is_one_part_over_the_context() {
        let count = |t: &str| t.len().div_ceil(4) + 2;
        let long = "x".repeat(400);
        let text = format!("a bed. {long} a lamp");
        let parts = split_to_fit(&text, 10, count);
        assert_eq!(texts(&parts), ["a bed.", long.as_str(), "a lamp"]);
        assert_eq!(parts[1].kind, PartKind::Words);
        assert!(parts[1].clause_exceeds_context && parts[1].tokens > 10);
    }

    type Counter = fn(&str) -> usize;

    /// Texts of words, numbers, abbreviations, punctuation and line breaks.
    fn random_text(rng: &mut impl Rng) -> String {
        const PIECES: &[&str] = &[
            "a",
            "bed",
            "lamp",
            "window",
            "and",
            "but",
            "with",
            "2.5",
            "m",
            "e.g.",
            "Mr.",
            "etc.",
            "...",
            "…",
            "The",
            "there",
            "is",
            "no",
            "sofa,",
            "rug.",
            "chair!",
            "table?",
            "desk;",
            "wall:",
            "\"door.\"",
            "U.S.",
            "p.m.",
            "3.",
            "x,y",
            "(see",
            "this)",
            "supercalifragilisticexpialidocious",
        ];
        let n = rng.random_range(0..120);
        let mut text = String::new();
        for _ in 0..n {
            text.push_str(PIECES[rng.random_range(0..PIECES.len())]);
            text.push_str(match rng.random_range(0..20) {
                0 => "\n",
                1 => "  ",
                2 => "\t",
                3 => ". ",
                _ => " ",
            });
        }
        text
    }

    #[test]
    fn every_word_is_in_exactly_one_part_in_order_on_generated_texts() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(15);
        let counters: [(&str, Counter); 2] = [
            ("words", words_plus_two),
            ("chars", |t: &str| t.chars().count().div_ceil(5) + 2),
        ];
        for round in 0..600 {
            let text = random_text(&mut rng);
            let context = rng.random_range(3..30);
            for (name, count) in counters {
                let parts = split_to_fit(&text, context, count);
                let case = format!("round {round}, counter {name}, context {context}: {text:?}");
                let words: Vec<&str> = text.split_whitespace().collect();
                let got: Vec<&str> = parts
                    .iter()
                    .flat_map(|p| p.text.split_whitespace())
                    .collect();
                assert_eq!(got, words, "{case}");
                assert_eq!(parts, split_to_fit(&text, context, count), "{case}");
                if count(&text) <= context {
                    assert_eq!(texts(&parts), [text.as_str()], "{case}");
                    continue;
                }
                for p in &parts {
                    assert!(!p.text.is_empty() && p.text.trim() == p.text, "{case}");
                    assert!(text.contains(&p.text), "{case}");
                    assert_eq!(p.tokens, count(&p.text), "{case}");
                    assert_eq!(
                        p.clause_exceeds_context,
                        p.kind == PartKind::Words,
                        "{case}"
                    );
                    assert_ne!(p.kind, PartKind::Whole, "{case}");
                    let one_word = p.text.split_whitespace().count() == 1;
                    assert!(p.tokens <= context || one_word, "{case}: {p:?}");
                }
            }
        }
    }

    #[test]
    fn every_part_fits_clips_77_tokens_with_the_real_tokenizer() {
        let model = crate::model::ModelDir::open(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny-clip"),
        )
        .unwrap();
        let tokenizer = crate::model::tokenize::ClipTokenizer::from_model_dir(&model).unwrap();
        let context = tokenizer.context_length();
        assert_eq!(context, 77);
        let count = |t: &str| tokenizer.encode(t).unwrap().untruncated_len;
        let run_on = "the hallway goes on past a bookshelf with old books and a green vase, \
            a framed map of the city, a radiator under the window and a coat rack with three \
            umbrellas and a hat, then a narrow table with keys, letters, a bowl of fruit, \
            a small lamp and a photo of a dog with a red ball, and beyond it a door to a \
            bathroom with a white sink, a mirror, a towel rail and a shower with glass walls";
        let no_breaks = "very ".repeat(90);
        let no_breaks = no_breaks.trim_end();
        let text = format!(
            "I'm in a bedroom, the wallpaper is ugly (e.g. brown stripes) and the room is \
             about 3.5 m wide. There is a double bed with white sheets. Mr. Smith's portrait \
             hangs above it... next to a window with blue curtains.\n{run_on}. {no_breaks}. \
             On my left there is a wardrobe; on my right a desk with a laptop."
        );
        assert!(count(&text) > 77);
        let parts = split_to_fit(&text, context, count);
        for p in &parts {
            assert!(p.tokens <= 77, "{p:?}");
            assert_eq!(count(&p.text), p.tokens);
            assert!(!tokenizer.encode(&p.text).unwrap().truncated);
        }
        let kinds: std::collections::BTreeSet<&str> =
            parts.iter().map(|p| p.kind.as_str()).collect();
        assert_eq!(
            kinds,
            ["clauses", "sentences", "words"].into_iter().collect(),
            "{parts:#?}"
        );
        // Only the clause of 90 words needed word windows.
        assert!(
            parts
                .iter()
                .filter(|p| p.clause_exceeds_context)
                .all(|p| p.text.split_whitespace().all(|w| w.starts_with("very")))
        );
        let words: Vec<&str> = text.split_whitespace().collect();
        let got: Vec<&str> = parts
            .iter()
            .flat_map(|p| p.text.split_whitespace())
            .collect();
        assert_eq!(got, words);
    }
}
