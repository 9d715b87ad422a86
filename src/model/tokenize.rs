//! CLIP BPE tokenization with the reference clean-up, bos/eos and truncation to 77.
//!
//! The BPE itself is the `tokenizers` crate reading the model's `tokenizer.json`. Before it, a
//! description gets what OpenAI's CLIP and transformers' slow `CLIPTokenizer` do to it and
//! `tokenizer.json` does not: `ftfy.fix_text`, whitespace clean-up and Python's full lower-casing
//! (see [`super::ftfy`]). Then `<|startoftext|>` + the BPE ids + `<|endoftext|>`; a description
//! longer than the context (77 for CLIP) keeps its first 75 BPE ids and still ends with EOS, as
//! transformers' `truncation=True` does, and [`Tokens::truncated`] says so (the CLI warns).
//!
//! Ids are not padded: the text tower pools at the first EOS under a causal mask, so a
//! description is encoded at its real length ([`super::TextEncoder`]).

use std::path::Path;

use tokenizers::Tokenizer;

use super::{ModelDir, ModelError, Result, TOKENIZER, ftfy};

/// The longest description accepted, in characters: far past anything a person says about
/// a room (CLIP reads 77 tokens, some 300 characters), and small enough that the clean-up and
/// BPE of a hostile text stay in the milliseconds.
pub const MAX_TEXT_CHARS: usize = 4096;

/// A tokenized description.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tokens {
    /// `bos`, BPE ids, `eos`: at most the context length.
    pub ids: Vec<i64>,
    /// Whether the description was cut to fit the context.
    pub truncated: bool,
    /// The number of ids it would have had without truncation.
    pub untruncated_len: usize,
}

/// CLIP's tokenizer: `tokenizer.json` plus the reference clean-up.
#[derive(Debug, Clone)]
pub struct ClipTokenizer {
    tokenizer: Tokenizer,
    /// The `tokenizer.json` it was read from, for errors.
    path: std::path::PathBuf,
    bos: u32,
    eos: u32,
    context: usize,
}

impl ClipTokenizer {
    /// Load `tokenizer.json`; `bos`/`eos` must be tokens of it and `context` is the maximum
    /// number of ids (77 for CLIP).
    pub fn from_file(path: &Path, bos: u32, eos: u32, context: usize) -> Result<Self> {
        let bad = |reason: String| ModelError::BadConfig {
            path: path.to_path_buf(),
            reason,
        };
        let bytes = super::read_model_json_bytes(path)?;
        let mut tokenizer = super::tokenizer_file::read(&bytes)
            .map_err(|e| bad(format!("not a tokenizers file: {e}")))?;
        tokenizer.with_padding(None);
        tokenizer
            .with_truncation(None)
            .map_err(|e| bad(e.to_string()))?;
        for (what, id) in [("bos", bos), ("eos", eos)] {
            if tokenizer.id_to_token(id).is_none() {
                return Err(bad(format!(
                    "has no token with the {what} id {id} of config.json"
                )));
            }
        }
        if context < 2 {
            return Err(bad(format!(
                "context length {context} leaves no room for bos and eos"
            )));
        }
        Ok(Self {
            tokenizer,
            path: path.to_path_buf(),
            bos,
            eos,
            context,
        })
    }

    /// The tokenizer of a model directory (`tokenizer.json` with config.json's ids and length).
    pub fn from_model_dir(model: &ModelDir) -> Result<Self> {
        let c = model.config();
        Self::from_file(
            &model.file(TOKENIZER),
            c.bos_token_id,
            c.eos_token_id,
            c.max_position_embeddings,
        )
    }

    /// The start-of-text id.
    pub fn bos(&self) -> u32 {
        self.bos
    }

    /// The end-of-text id (where the text tower pools).
    pub fn eos(&self) -> u32 {
        self.eos
    }

    /// The maximum number of ids of an encoding.
    pub fn context_length(&self) -> usize {
        self.context
    }

    /// The text the BPE sees: ftfy fixes, whitespace collapsed and stripped, lower-cased.
    pub fn clean(text: &str) -> String {
        ftfy::clean(text)
    }

    /// Tokenize one description.
    pub fn encode(&self, text: &str) -> Result<Tokens> {
        let chars = text.chars().count();
        if chars > MAX_TEXT_CHARS {
            return Err(ModelError::BadInput(format!(
                "a description of {chars} characters is over the limit of {MAX_TEXT_CHARS}"
            )));
        }
        let cleaned = Self::clean(text);
        // A pathological pattern in tokenizer.json makes the regex engine panic (its
        // backtracking limit) rather than return an error: that is the file's fault.
        let enc = crate::contained::catch(|| self.tokenizer.encode(cleaned.as_str(), false))
            .map_err(|panic| ModelError::BadConfig {
                path: self.path.clone(),
                reason: format!("its patterns failed on the text {text:?}: {panic}"),
            })?
            .map_err(|e| ModelError::BadInput(format!("cannot tokenize {text:?}: {e}")))?;
        let body = enc.get_ids();
        let room = self.context - 2;
        let truncated = body.len() > room;
        let mut ids = Vec::with_capacity(body.len().min(room) + 2);
        ids.push(i64::from(self.bos));
        ids.extend(body.iter().take(room).map(|&i| i64::from(i)));
        ids.push(i64::from(self.eos));
        Ok(Tokens {
            ids,
            truncated,
            untruncated_len: body.len() + 2,
        })
    }

    /// Tokenize several descriptions.
    pub fn encode_batch<S: AsRef<str>>(&self, texts: &[S]) -> Result<Vec<Tokens>> {
        texts.iter().map(|t| self.encode(t.as_ref())).collect()
    }
}
