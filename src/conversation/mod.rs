//! Conversation: what a person says about where they are, as several utterances rather than
//! one description, read into what the text encoder can use.
//!
//! A query is a list of **turns** (utterances: "I'm in a bedroom", "there's a window on my
//! left", "no, not the kitchen"). Each turn is evidence about the same place, so the
//! engine's later fusion treats turns as independent observations of one view v (naive
//! Bayes over a uniform prior): log p(v | t₁..t_k) = Σ_k λ s_k(v) − log Z, where s_k is the
//! CLIP score of turn k and λ the model's logit scale over a fitted temperature
//! (../shared/docs/conversation.md). The building blocks here are pure text functions that
//! come before that fusion; nothing here encodes, scores or prints:
//!
//! - [`split`]: a turn longer than the encoder's context (77 CLIP tokens) is split into
//!   parts that each fit, by sentences, then clauses, then word windows, and every part is
//!   fused as a turn of its own instead of the text being truncated. Each part says how it
//!   came about; only a clause that is longer than the context on its own is worth a warning.
pub mod split;
