//! The text clean-up that CLIP's reference tokenizer applies before BPE.
//!
//! OpenAI's CLIP and transformers' slow `CLIPTokenizer` run `ftfy.fix_text` on a description,
//! collapse whitespace, strip it and lower-case it; the tokenizers-format `tokenizer.json` only
//! does NFC, whitespace collapsing and lower-casing. This module reproduces the ftfy fixes that
//! change real descriptions — curly quotes (`don’t` tokenises as `don't`), Latin ligatures,
//! half/full-width forms (`，` is `,`), HTML entities (`&amp;`), C1 controls read as
//! Windows-1252, terminal escapes, control characters, line breaks — in ftfy's order, repeated
//! until nothing changes, then NFC, so [`super::tokenize::ClipTokenizer`] gives the reference ids.
//!
//! Not reproduced: ftfy's mojibake repair (`fix_encoding`: re-decoding text such as `CafÃ©`
//! that was decoded with the wrong codec). Such text is tokenised as it is. Two more known
//! differences from the Python reference, both outside real descriptions: characters assigned
//! in recent Unicode versions can be letters to Python's `regex` module and not to the
//! oniguruma tables of `tokenizers`, and the reference's case-insensitive `'s` also matches
//! `'ſ` (long s). On 3000 adversarial random texts (tools/tokenizer_cases.py) 7 differ, all
//! of these kinds.
//!
//! Tables are generated from ftfy and Python's `html` module by `tools/gen_ftfy_tables.py`.

use unicode_normalization::UnicodeNormalization;

use super::ftfy_tables::{
    C1_AS_WINDOWS_1252, CONTROL_CHARS, HTML_ENTITIES, INVALID_CHARREFS, INVALID_CODEPOINTS,
    LIGATURES, WIDTH_MAP,
};

/// `whitespace_clean(ftfy.fix_text(text)).lower()`, as in the reference CLIP tokenizer.
pub fn clean(text: &str) -> String {
    let fixed = fix_text(text);
    whitespace_clean(&fixed).to_lowercase()
}

/// ftfy's `fix_text` with its default configuration, less mojibake repair.
///
/// Like ftfy, the text is fixed line by line (each segment ends after a `\n`), and HTML
/// entities are decoded only until a line containing `<` is met (`unescape_html="auto"`: from
/// there on the text may be markup).
pub fn fix_text(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut unescape = true;
    for segment in text.split_inclusive('\n') {
        if unescape && segment.contains('<') {
            unescape = false;
        }
        out.push_str(&fix_segment(segment, unescape));
    }
    out
}

fn fix_segment(segment: &str, unescape: bool) -> String {
    let mut text = segment.to_owned();
    // ftfy repeats its fixes until they change nothing; a few rounds always suffice.
    for _ in 0..16 {
        let mut t = if unescape {
            unescape_html(&text)
        } else {
            text.clone()
        };
        t = t.chars().map(fix_c1).collect();
        t = map_chars(&t, LIGATURES);
        t = map_chars(&t, WIDTH_MAP);
        t = t.chars().map(uncurl_quote).collect();
        t = fix_line_breaks(&t);
        t = remove_terminal_escapes(&t);
        t.retain(|c| !in_ranges(c as u32, CONTROL_CHARS));
        t = t.nfc().collect();
        if t == text {
            break;
        }
        text = t;
    }
    text
}

/// Python's `re.sub(r"\s+", " ", text).strip()` (str patterns: `str.isspace` characters).
pub fn whitespace_clean(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut pending_space = false;
    for c in text.chars() {
        if is_py_space(c) {
            pending_space = true;
        } else {
            if pending_space && !out.is_empty() {
                out.push(' ');
            }
            pending_space = false;
            out.push(c);
        }
    }
    out
}

/// `str.isspace()`: Unicode White_Space plus the information separators U+001C..=U+001F.
fn is_py_space(c: char) -> bool {
    c.is_whitespace() || ('\u{1c}'..='\u{1f}').contains(&c)
}

fn in_ranges(v: u32, ranges: &[(u32, u32)]) -> bool {
    ranges
        .binary_search_by(|&(lo, hi)| {
            if hi < v {
                std::cmp::Ordering::Less
            } else if lo > v {
                std::cmp::Ordering::Greater
            } else {
                std::cmp::Ordering::Equal
            }
        })
        .is_ok()
}

fn map_chars(text: &str, table: &[(char, &str)]) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match table.binary_search_by_key(&c, |&(k, _)| k) {
            Ok(i) => out.push_str(table[i].1),
            Err(_) => out.push(c),
        }
    }
    out
}

fn fix_c1(c: char) -> char {
    match c as u32 {
        v @ 0x80..=0x9f => C1_AS_WINDOWS_1252[(v - 0x80) as usize],
        _ => c,
    }
}

/// ftfy.fixes.uncurl_quotes: `[\u02bc\u2018-\u201b]` -> `'`, `[\u201c-\u201f]` -> `"`.
fn uncurl_quote(c: char) -> char {
    match c {
        '\u{2bc}' | '\u{2018}'..='\u{201b}' => '\'',
        '\u{201c}'..='\u{201f}' => '"',
        _ => c,
    }
}

fn fix_line_breaks(text: &str) -> String {
    text.replace("\r\n", "\n")
        .replace(['\r', '\u{2028}', '\u{2029}', '\u{85}'], "\n")
}

/// ftfy.fixes.remove_terminal_escapes: `\x1b\[((?:\d|;)*)([a-zA-Z])` removed.
fn remove_terminal_escapes(text: &str) -> String {
    if !text.contains('\u{1b}') {
        return text.to_owned();
    }
    let chars: Vec<char> = text.chars().collect();
    let mut out = String::with_capacity(text.len());
    let mut i = 0;
    while i < chars.len() {
        if chars[i] == '\u{1b}' && chars.get(i + 1) == Some(&'[') {
            let mut j = i + 2;
            while j < chars.len() && (chars[j].is_ascii_digit() || chars[j] == ';') {
                j += 1;
            }
            if j < chars.len() && chars[j].is_ascii_alphabetic() {
                i = j + 1;
                continue;
            }
        }
        out.push(chars[i]);
        i += 1;
    }
    out
}

/// ftfy.fixes.unescape_html: `&#?[0-9A-Za-z]{1,24};` replaced when it is one of ftfy's
/// entities or a complete numeric reference (decoded as Python's html.unescape does).
fn unescape_html(text: &str) -> String {
    if !text.contains('&') {
        return text.to_owned();
    }
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(amp) = rest.find('&') {
        out.push_str(&rest[..amp]);
        let tail = &rest[amp..];
        match entity_at(tail) {
            Some((len, replacement)) => {
                out.push_str(&replacement);
                rest = &tail[len..];
            }
            None => {
                out.push('&');
                rest = &tail[1..];
            }
        }
    }
    out.push_str(rest);
    out
}

/// `tail` starts with '&': the length of a matching entity and its replacement.
fn entity_at(tail: &str) -> Option<(usize, String)> {
    let bytes = tail.as_bytes();
    let mut i = 1;
    if bytes.get(i) == Some(&b'#') {
        i += 1;
    }
    let start = i;
    while i < bytes.len() && i - start < 24 && bytes[i].is_ascii_alphanumeric() {
        i += 1;
    }
    if i == start || bytes.get(i) != Some(&b';') {
        return None;
    }
    let entity = &tail[..=i];
    if let Ok(k) = HTML_ENTITIES.binary_search_by_key(&entity, |&(name, _)| name) {
        return Some((entity.len(), HTML_ENTITIES[k].1.to_owned()));
    }
    let body = entity.strip_prefix("&#")?.strip_suffix(';')?;
    let num = if let Some(hex) = body.strip_prefix(['x', 'X']) {
        if hex.is_empty() || !hex.bytes().all(|b| b.is_ascii_hexdigit()) {
            return None;
        }
        u64::from_str_radix(hex, 16).unwrap_or(u64::MAX)
    } else {
        if !body.bytes().all(|b| b.is_ascii_digit()) {
            return None;
        }
        body.parse::<u64>().unwrap_or(u64::MAX)
    };
    Some((entity.len(), charref(num)))
}

/// Python's `html._replace_charref` for a numeric reference.
fn charref(num: u64) -> String {
    if let Ok(v) = u32::try_from(num) {
        if let Ok(k) = INVALID_CHARREFS.binary_search_by_key(&v, |&(n, _)| n) {
            return INVALID_CHARREFS[k].1.to_string();
        }
        if (0xd800..=0xdfff).contains(&v) || v > 0x10ffff {
            return '\u{fffd}'.to_string();
        }
        if in_ranges(v, INVALID_CODEPOINTS) {
            return String::new();
        }
        return char::from_u32(v).map_or_else(|| '\u{fffd}'.to_string(), |c| c.to_string());
    }
    '\u{fffd}'.to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tables_are_sorted_for_binary_search() {
        assert!(HTML_ENTITIES.windows(2).all(|w| w[0].0 < w[1].0));
        assert!(LIGATURES.windows(2).all(|w| w[0].0 < w[1].0));
        assert!(WIDTH_MAP.windows(2).all(|w| w[0].0 < w[1].0));
        assert!(INVALID_CHARREFS.windows(2).all(|w| w[0].0 < w[1].0));
        assert!(CONTROL_CHARS.windows(2).all(|w| w[0].1 < w[1].0));
        assert!(INVALID_CODEPOINTS.windows(2).all(|w| w[0].1 < w[1].0));
    }

    #[test]
    fn fixes_like_ftfy() {
        assert_eq!(fix_text("don’t “quote”"), "don't \"quote\"");
        assert_eq!(fix_text("the ﬁreplace"), "the fireplace");
        assert_eq!(fix_text("ＦＵＬＬ，ｶ"), "FULL,カ");
        assert_eq!(
            fix_text("Tom &amp; Jerry&#39;s &#x263A; &bogus; &#12a;"),
            "Tom & Jerry's ☺ &bogus; &#12a;"
        );
        assert_eq!(fix_text("<b>&amp;</b>"), "<b>&amp;</b>");
        assert_eq!(fix_text("&amp;\n<b>&amp;\n&amp;"), "&\n<b>&amp;\n&amp;");
        assert_eq!(
            fix_text("&#0; &#128; &#x110000; &#1;"),
            "\u{fffd} € \u{fffd} "
        );
        assert_eq!(fix_text("\u{1b}[31mred\u{1b}[0m"), "red");
        assert_eq!(fix_text("a\u{0}b\u{feff}c\u{85}d"), "abc…d");
        assert_eq!(fix_text("e\u{301}"), "\u{e9}");
    }

    #[test]
    fn cleans_like_the_reference_tokenizer() {
        assert_eq!(clean("  ΟΔΟΣ \t\n ΣΤΟ  "), "οδος στο");
        assert_eq!(clean("İ"), "i\u{307}");
        assert_eq!(clean("   "), "");
        assert_eq!(whitespace_clean("a\u{1c}b\u{3000}c"), "a b c");
    }
}
