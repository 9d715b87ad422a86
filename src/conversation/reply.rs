//! A turn read as the reply to the yes/no question vlloc asked before it ("Do you see a
//! mirror?"), so that a person can answer in their own words.
//!
//! A "no" is already read by [`super::negation`]: a bare "no", "nope", "I don't see one" or
//! "no, there isn't" is its negated answer, which names no object; the asked thing is the
//! object. A "yes" is read here: the utterance starts with an affirmation (`yes`, `yeah`,
//! `yep`, `sure`, `I do`, `I see one`, `there is one`, ...). What follows it is more
//! description unless it only says the asked thing again ("yes, there is a mirror"): then it
//! is left out, so that the answer is not counted twice. Anything else ("there's a sink")
//! is not a reply and is read as any turn is.
//!
//! English only, like the negation rules.

/// Affirmations a reply may start with, longest first so that "i can see one" wins over "i".
const AFFIRMATIONS: &[&[&str]] = &[
    &["i", "can", "see", "one"],
    &["i", "can", "see", "it"],
    &["i", "can", "see", "them"],
    &["there", "is", "one"],
    &["there", "are", "some"],
    &["of", "course"],
    &["i", "see", "one"],
    &["i", "see", "it"],
    &["i", "see", "them"],
    &["there's", "one"],
    &["theres", "one"],
    &["i", "do"],
    &["i", "am"],
    &["i'm", "in", "one"],
    &["yes"],
    &["yeah"],
    &["yep"],
    &["yup"],
    &["yea"],
    &["ya"],
    &["sure"],
    &["correct"],
    &["indeed"],
    &["definitely"],
    &["absolutely"],
    &["affirmative"],
];

/// Words that say nothing beyond the asked thing: a rest of only these (and the asked
/// thing's own words) restates the question's answer.
const RESTATING: &[&str] = &[
    "there",
    "is",
    "are",
    "there's",
    "theres",
    "i",
    "i'm",
    "im",
    "am",
    "see",
    "can",
    "do",
    "a",
    "an",
    "the",
    "one",
    "it",
    "it's",
    "its",
    "some",
    "in",
    "this",
    "that",
    "here",
    "room",
    "yes",
    "yeah",
    "yep",
    "indeed",
    "so",
    "and",
    "have",
    "has",
    "got",
    "we",
    "they",
    "them",
    "definitely",
    "really",
    "actually",
    "of",
    "course",
    "visible",
    "right",
    "now",
    "my",
    "me",
    "front",
    "seen",
];

/// The lowercase words of `text` (letters, digits and apostrophes), with their byte spans.
fn words(text: &str) -> Vec<(String, std::ops::Range<usize>)> {
    let mut out = Vec::new();
    let mut start = None;
    for (i, c) in text.char_indices().chain([(text.len(), ' ')]) {
        let in_word = c.is_alphanumeric() || c == '\'' || c == '\u{2019}';
        match (start, in_word) {
            (None, true) => start = Some(i),
            (Some(s), false) => {
                out.push((text[s..i].to_lowercase().replace('\u{2019}', "'"), s..i));
                start = None;
            }
            _ => {}
        }
    }
    out
}

/// When `utterance` starts with an affirmation, the text after it (trimmed of punctuation;
/// possibly empty); else None.
pub fn affirmation(utterance: &str) -> Option<&str> {
    let words = words(utterance);
    let lead = AFFIRMATIONS.iter().find(|a| {
        a.len() <= words.len() && a.iter().zip(&words).all(|(want, (got, _))| want == got)
    })?;
    let end = words[lead.len() - 1].1.end;
    let rest = utterance[end..].trim_start_matches(|c: char| !c.is_alphanumeric());
    Some(rest.trim_end())
}

/// Whether `rest` (what follows an affirmation) only says again that `category` is there:
/// it has no word beyond the restating ones and the category's own (and their plurals).
pub fn restates(rest: &str, category: &str) -> bool {
    let named: Vec<String> = words(category).into_iter().map(|(w, _)| w).collect();
    words(rest).iter().all(|(w, _)| {
        RESTATING.contains(&w.as_str())
            || named.iter().any(|n| {
                w == n || w.strip_suffix('s') == Some(n) || w.strip_suffix("es") == Some(n)
            })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_affirmation_is_found_at_the_start_with_what_follows_it() {
        assert_eq!(affirmation("yes"), Some(""));
        assert_eq!(affirmation("Yes!"), Some(""));
        assert_eq!(
            affirmation("yeah, there is a mirror"),
            Some("there is a mirror")
        );
        assert_eq!(
            affirmation("I can see one, above the sink"),
            Some("above the sink")
        );
        assert_eq!(affirmation("I do."), Some(""));
        assert_eq!(affirmation("I'm in one"), Some(""));
        assert_eq!(affirmation("there is one by the door"), Some("by the door"));
    }

    #[test]
    fn a_description_is_not_an_affirmation() {
        assert_eq!(affirmation("there's a sink"), None);
        assert_eq!(affirmation("I see a red sofa"), None);
        assert_eq!(affirmation("yesterday's paper is on the table"), None);
        assert_eq!(affirmation("no"), None);
        assert_eq!(affirmation(""), None);
        assert_eq!(affirmation("rightmost wall is blue"), None);
    }

    #[test]
    fn a_rest_that_only_names_the_asked_thing_restates_it() {
        assert!(restates("", "mirror"));
        assert!(restates("there is a mirror", "mirror"));
        assert!(restates("I can see the mirrors", "mirror"));
        assert!(restates("I'm in a living room", "living room"));
        assert!(restates("there are some boxes", "box"));
        assert!(!restates("a big one above the sink", "mirror"));
        assert!(!restates("there is a mirror and a sink", "mirror"));
        assert!(!restates("the walls are green", "kitchen"));
    }
}
