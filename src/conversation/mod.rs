//! Conversation: what a person says about where they are, as several utterances rather than
//! one description, read into what the text encoder can use.
//!
//! A query is a list of **turns** (utterances: "I'm in a bedroom", "there's a window on my
//! left", "no, not the kitchen"). Each turn is evidence about the same place, so [`fusion`]
//! treats turns as independent observations of one view v (naive Bayes over a uniform
//! prior): log p(v | t₁..t_k) = Σ_k λ s_k(v) − log Z, where s_k is the CLIP score of turn k
//! and λ the model's logit scale over a temperature (../shared/docs/conversation.md). The
//! building blocks here are pure functions (text, then arithmetic on scores); nothing here
//! encodes, reads the index or prints:
//!
//! - [`split`]: a turn longer than the encoder's context (77 CLIP tokens) is split into
//!   parts that each fit, by sentences, then clauses, then word windows, and every part is
//!   fused as a turn of its own instead of the text being truncated. Each part says how it
//!   came about; only a clause that is longer than the context on its own is worth a warning.
//! - [`negation`]: an utterance is read into what it says is there (positive text, to embed
//!   as evidence for) and what it says is not ("there is no window" → the phrase "a window",
//!   evidence against: p(v) ∝ 1 − q(phrase | v), with q a calibrated probability that the
//!   phrase is visible from v), and whether it is a bare "no" to the question asked. CLIP
//!   does not read negation, so a negated clause embedded as written would count for what it
//!   denies. An utterance without negation goes through unchanged.
//!
//! - [`evidence`]: a query's turns read into the pieces that are encoded (negation first,
//!   then splitting), each evidence for or against, and what each says about a view.
//! - [`reply`]: a turn read as the reply to the question vlloc asked ("yes", "I don't see
//!   one"), evidence about the asked thing.
//! - [`annotation`]: what a building's `.house` objects and room types say is in each room,
//!   for a phrase: the second source of the visibility curves.
//! - [`asking`]: the expected information gain of a yes/no question over the posterior, for
//!   the questions vlloc suggests.
//! - [`calibration`]: the model's fitted turn temperature and visibility curves q(c | v)
//!   (`calibration.json`), and the estimators that fit them.
//! - [`fusion`]: the turns' scores fused into one posterior over a scan's views (the
//!   product of per-turn likelihoods, in log space), and that posterior summed per room.
//!
//! How they compose for one turn ([`evidence::read_turns`]): [`negation::read`] first (its
//! clauses need the whole utterance), then [`split::split_to_fit`] on the positive text; each
//! part and each negated phrase is encoded and fused as a piece of its own.
pub mod annotation;
pub mod asking;
pub mod calibration;
pub mod evidence;
pub mod fusion;
pub mod negation;
pub mod reply;
pub mod split;
