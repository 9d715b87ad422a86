//! Reading `tokenizer.json` in one pass.
//!
//! `tokenizers`' own reader takes the `model` field through an untagged enum and then a
//! flattened `serde_json::Value` before it builds the BPE: the 1.7 MB of CLIP's vocabulary and
//! merges are copied into two generic trees first, which was most of the 130-200 ms a one-shot
//! `locate` spent loading its tokenizer. A CLIP tokenizer's model is always BPE, so here its
//! vocabulary and merges are read straight into [`BPE`]'s own types, and every other field into the same types, in the same order of
//! assembly, as [`tokenizers::Tokenizer`]'s deserialiser uses (builder, then the added tokens
//! looked up in the model). Anything else (another model type, another version) goes to the
//! library's reader, which gives its own error or its general result.
use serde::Deserialize;
use tokenizers::decoders::DecoderWrapper;
use tokenizers::models::bpe::{BPE, BpeBuilder, Merges, Vocab};
use tokenizers::normalizers::NormalizerWrapper;
use tokenizers::pre_tokenizers::PreTokenizerWrapper;
use tokenizers::processors::PostProcessorWrapper;
use tokenizers::{AddedToken, Tokenizer, TokenizerBuilder, TokenizerImpl};

/// The fields of `tokenizer.json` a CLIP tokenizer has (truncation and padding are left out:
/// vlloc turns both off).
#[derive(Deserialize)]
struct BpeTokenizerFile {
    #[serde(default)]
    version: Option<String>,
    #[serde(default)]
    added_tokens: Vec<AddedTokenWithId>,
    #[serde(default)]
    normalizer: Option<NormalizerWrapper>,
    #[serde(default)]
    pre_tokenizer: Option<PreTokenizerWrapper>,
    model: BpeModelFile,
    #[serde(default)]
    post_processor: Option<PostProcessorWrapper>,
    #[serde(default)]
    decoder: Option<DecoderWrapper>,
}

/// The BPE model as the file lists it, read into its final types (the library's reader takes
/// the merges through an untagged enum, one more generic copy). Merges in the older
/// "a b" string form go to the library's reader.
#[derive(Deserialize)]
struct BpeModelFile {
    #[serde(rename = "type", default)]
    kind: Option<String>,
    #[serde(default)]
    dropout: Option<f32>,
    #[serde(default)]
    unk_token: Option<String>,
    #[serde(default)]
    continuing_subword_prefix: Option<String>,
    #[serde(default)]
    end_of_word_suffix: Option<String>,
    #[serde(default)]
    fuse_unk: Option<bool>,
    #[serde(default)]
    byte_fallback: Option<bool>,
    #[serde(default)]
    ignore_merges: Option<bool>,
    vocab: Vocab,
    merges: Merges,
}

impl BpeModelFile {
    /// The model, built as the library's reader builds it (each option set only when given).
    fn build(self) -> Option<BPE> {
        if self.kind.as_deref().is_some_and(|k| k != "BPE") {
            return None;
        }
        let mut b = BpeBuilder::new().vocab_and_merges(self.vocab, self.merges);
        if let Some(x) = self.dropout {
            b = b.dropout(x);
        }
        if let Some(x) = self.unk_token {
            b = b.unk_token(x);
        }
        if let Some(x) = self.continuing_subword_prefix {
            b = b.continuing_subword_prefix(x);
        }
        if let Some(x) = self.end_of_word_suffix {
            b = b.end_of_word_suffix(x);
        }
        if let Some(x) = self.fuse_unk {
            b = b.fuse_unk(x);
        }
        if let Some(x) = self.byte_fallback {
            b = b.byte_fallback(x);
        }
        if let Some(x) = self.ignore_merges {
            b = b.ignore_merges(x);
        }
        b.build().ok()
    }
}

/// An added token as the file lists it; its id is the model's (the library only warns when
/// they differ, and takes the model's).
#[derive(Deserialize)]
struct AddedTokenWithId {
    #[serde(flatten)]
    token: AddedToken,
}

type BpeTokenizer = TokenizerImpl<
    BPE,
    NormalizerWrapper,
    PreTokenizerWrapper,
    PostProcessorWrapper,
    DecoderWrapper,
>;

/// The tokenizer of `bytes` (a `tokenizer.json`): in one pass when its model is BPE, else by
/// the library's reader. Err: the library's message.
pub fn read(bytes: &[u8]) -> Result<Tokenizer, String> {
    match read_bpe(bytes) {
        Some(tokenizer) => Ok(tokenizer),
        None => Tokenizer::from_bytes(bytes).map_err(|e| e.to_string()),
    }
}

/// `bytes` read as a BPE tokenizer of version 1.0, or None.
fn read_bpe(bytes: &[u8]) -> Option<Tokenizer> {
    let file: BpeTokenizerFile = serde_json::from_slice(bytes).ok()?;
    if file.version.as_deref().is_some_and(|v| v != "1.0") {
        return None;
    }
    let mut tokenizer: BpeTokenizer = TokenizerBuilder::new()
        .with_model(file.model.build()?)
        .with_normalizer(file.normalizer)
        .with_pre_tokenizer(file.pre_tokenizer)
        .with_post_processor(file.post_processor)
        .with_decoder(file.decoder)
        .build()
        .ok()?;
    let added: Vec<AddedToken> = file.added_tokens.into_iter().map(|t| t.token).collect();
    tokenizer.add_tokens(&added);
    Some(Tokenizer::from(tokenizer))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture(model: &str) -> Vec<u8> {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(model);
        std::fs::read(path.join("tokenizer.json")).unwrap()
    }

    /// Texts that exercise every part: the normaliser (NFC, whitespace, case), the split
    /// pattern, byte-level bytes, the added tokens inside a text, and the post-processor.
    const TEXTS: [&str; 9] = [
        "a kitchen with a red kettle",
        "I'm in a   BATHROOM,\tthe wallpaper's ugly; there's a framed photo!!",
        "Café naïve — ½ 3.14 42nd floor",
        "<|startoftext|>a bed<|endoftext|> and more",
        "日本語のテキスト と emoji 🏠🛋️",
        "",
        "   ",
        "don't won't they'll we've you're he'd",
        "zzzzqqqq xylophone antidisestablishmentarianism",
    ];

    #[test]
    fn reads_clip_tokenizers_exactly_as_the_library_does() {
        for model in ["tests/fixtures/tiny-clip", "models/demo"] {
            let bytes = fixture(model);
            let ours = read_bpe(&bytes).expect("a CLIP tokenizer.json is read in one pass");
            let theirs = Tokenizer::from_bytes(&bytes).unwrap();
            assert_eq!(
                ours.get_vocab_size(true),
                theirs.get_vocab_size(true),
                "{model}"
            );
            assert_eq!(
                ours.get_added_tokens_decoder(),
                theirs.get_added_tokens_decoder()
            );
            for text in TEXTS {
                for special in [false, true] {
                    let a = ours.encode(text, special).unwrap();
                    let b = theirs.encode(text, special).unwrap();
                    assert_eq!(a.get_ids(), b.get_ids(), "{model}: {text:?}");
                    assert_eq!(a.get_offsets(), b.get_offsets(), "{model}: {text:?}");
                    assert_eq!(
                        ours.decode(a.get_ids(), true).unwrap(),
                        theirs.decode(b.get_ids(), true).unwrap()
                    );
                }
            }
        }
    }

    #[test]
    fn other_files_go_to_the_librarys_reader() {
        let bytes = fixture("tests/fixtures/tiny-clip");
        let text = String::from_utf8(bytes).unwrap();
        // Another version: refused by the library, with its message.
        let other = text.replacen("\"version\":\"1.0\"", "\"version\":\"2.0\"", 1);
        assert_ne!(other, text);
        assert!(read_bpe(other.as_bytes()).is_none());
        let err = read(other.as_bytes()).unwrap_err();
        assert!(err.contains("Unknown tokenizer version"), "{err}");
        // Not JSON at all.
        assert!(read(b"{ not json").is_err());
        // A WordLevel model is no BPE, and the library reads it.
        let word_level = r#"{"version": "1.0", "added_tokens": [], "normalizer": null,
            "pre_tokenizer": {"type": "Whitespace"}, "post_processor": null, "decoder": null,
            "model": {"type": "WordLevel", "vocab": {"a": 0, "room": 1, "[UNK]": 2},
                      "unk_token": "[UNK]"}}"#;
        assert!(read_bpe(word_level.as_bytes()).is_none());
        let t = read(word_level.as_bytes()).unwrap();
        assert_eq!(t.encode("a room", false).unwrap().get_ids(), &[0, 1]);
    }
}
