//! A conversation located turn by turn: each turn is read and encoded once, when it is said,
//! and kept; every answer fuses all the turns so far, as [`Locator::locate`] would with all
//! of them in one request (`vlloc serve`'s sessions keep one of these each).
//!
//! A [`Conversation`] holds the settings of its answers (one scan, top, rerank, temperature,
//! suggestions) and, per turn, its text and its pieces of evidence with their text vectors.
//! A turn costs one encode of its own text; the views are scored against the locator given
//! for each answer, so a conversation continues over a newer snapshot of the index.
//!
//! A reply to a question: when the last answer suggested questions, the next turn is read
//! as the reply to the first of them (`LocateRequest::asked`, [`crate::conversation::reply`]),
//! or to the one the caller names (the person answered the second suggestion):
//! "no" or "I don't see one" is evidence against the asked thing, "yes" evidence that it is
//! in view, and a turn that is no reply is read as any turn is.
use std::time::Instant;

use crate::locate::{
    EncodedQuery, LocateError, LocateRequest, LocateResult, Locator, MAX_PARTS, MAX_TURNS,
    check_turns,
};

/// A conversation about where one person is, in one scan.
#[derive(Debug, Clone)]
pub struct Conversation {
    /// The settings of every answer; its `turns` are the turns said so far and its `asked`
    /// the question each replied to.
    request: LocateRequest,
    /// Each turn's pieces, encoded.
    encoded: Vec<EncodedQuery>,
    /// The category of the first question the last answer suggested.
    asked_next: Option<String>,
}

impl Conversation {
    /// A conversation with no turns yet, answered with `settings` (its turns and structured
    /// answers are ignored; a scan is needed, since questions and rooms are per building).
    pub fn new(settings: LocateRequest) -> Result<Conversation, LocateError> {
        if settings.scan.is_none() {
            return Err(LocateError::Invalid(
                "a conversation is about one building: give its scan".into(),
            ));
        }
        Ok(Conversation {
            request: LocateRequest {
                turns: Vec::new(),
                answers: Vec::new(),
                asked: Vec::new(),
                ..settings
            },
            encoded: Vec::new(),
            asked_next: None,
        })
    }

    /// The request the last answer answered: the settings, with every turn said so far.
    pub fn request(&self) -> &LocateRequest {
        &self.request
    }

    /// The scan the conversation is about.
    pub fn scan(&self) -> &str {
        self.request.scan.as_deref().unwrap_or_default()
    }

    /// The turns said so far, in order.
    pub fn turns(&self) -> impl ExactSizeIterator<Item = &str> {
        self.request.turns.iter().map(String::as_str)
    }

    /// For each turn, the category asked about before it (None: nothing was); the turn was
    /// read as the reply where it is one.
    pub fn asked(&self) -> impl ExactSizeIterator<Item = Option<&str>> {
        self.request.asked.iter().map(Option::as_deref)
    }

    /// The category the next turn replies to: the first question the last answer
    /// suggested.
    pub fn asked_next(&self) -> Option<&str> {
        self.asked_next.as_deref()
    }

    /// Says `text` as the next turn, encoding only it, and answers the whole conversation
    /// with `locator`. The turn replies to the question about `asked` where given, else to
    /// [`Conversation::asked_next`]. On an error the conversation is left as it was.
    pub fn say(
        &mut self,
        locator: &Locator,
        text: &str,
        asked: Option<&str>,
    ) -> Result<LocateResult, LocateError> {
        if self.encoded.len() >= MAX_TURNS {
            return Err(LocateError::Invalid(format!(
                "the conversation has {MAX_TURNS} turns, the limit: start a new one"
            )));
        }
        let said = [text.to_string()];
        check_turns(&said)
            .map_err(|_| LocateError::Invalid("the turn is empty: say what you see".into()))?;
        let t0 = Instant::now();
        let k = self.encoded.len();
        let asked = [asked
            .map(|category| category.trim().to_string())
            .or_else(|| self.asked_next.clone())];
        let mut read = locator.read_query(&said, &asked, self.request.negation, &[])?;
        for (evidence, _) in &mut read.parts {
            evidence.turn = k;
        }
        for turn in &mut read.unasked_answers {
            *turn = k;
        }
        let encoded = locator.encode_read(read)?;
        let encode_ms = t0.elapsed().as_secs_f64() * 1e3;
        let mut query = EncodedQuery::default();
        for turn in &self.encoded {
            query.append(turn);
        }
        query.append(&encoded);
        if query.parts.len() > MAX_PARTS {
            return Err(LocateError::Invalid(format!(
                "the conversation splits into more than {MAX_PARTS} parts: say it in fewer \
                 words, or start a new one"
            )));
        }
        let mut request = self.request.clone();
        request.turns.push(text.to_string());
        let [asked] = asked;
        request.asked.push(asked);
        let mut result = locator.locate_encoded(&request, &query)?;
        result.timings.encode_ms = encode_ms;
        self.request = request;
        self.encoded.push(encoded);
        self.asked_next = result.suggestions.first().map(|s| s.category.clone());
        Ok(result)
    }
}
