#!/usr/bin/env python3
"""Random adversarial descriptions with the slow CLIPTokenizer's ids, for a large tokenizer check.

    .venv/bin/python tools/tokenizer_cases.py target/tokenizer_cases.json [--n 3000] [--seed 1]
    VLLOC_TOKENIZER_CASES=target/tokenizer_cases.json cargo test --test it tokenizer_cases_from_env

The texts mix words, contractions, curly quotes, ligatures, half/full-width forms, HTML entities
(named, numeric, malformed), control and C1 characters, terminal escapes, line breaks, accents
(precomposed and combining), Greek, Turkish dotted I, CJK, emoji and random code points. Known,
accepted differences (see src/model/ftfy.rs): ftfy's mojibake repair is not ported; characters
assigned in recent Unicode versions may be letters to Python's `regex` module and not to the
tokenizers crate's oniguruma; the reference's case-insensitive `'s` also matches `'ſ`.
"""

from __future__ import annotations

import argparse
import html.entities
import json
import random
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

PIECES = [
    "the", "kitchen", "Bathroom", "WALL", "don't", "it's", "I'm", "we'll", "they've", "you'd", "a", "of", "2nd",
    "3.14", "100%", "“", "”", "‘", "’", "ʼ", "‛", "„", "ﬁ", "ﬂ", "ﬀ", "ﬃ", "ǅ", "Ǉ", "ĳ", "ＡＢＣ", "１２３", "，", "！",
    "ｶﾀｶﾅ", "　", "\u00a0", "\u2028", "\u2029", "\x85", "\t", "\n", "\r\n", "\r", "\x0b", "\x0c", "\x00", "\x07",
    "\x1b[1;31m", "\x1b[0m", "\x1c", "\x1f", "\x7f", "\x80", "\x91", "\x92", "\x93", "\x9d", "\ufeff", "\u200b",
    "\u200d", "\u206a", "\ufff9", "\ufffc", "é", "e\u0301", "ñ", "n\u0303", "ΟΔΟΣ", "σοφός", "İ", "ı", "ß", "ẞ", "Æ",
    "Ω", "Å", "我", "厨房", "の", "한국어", "😀", "👍🏽", "🏳️‍🌈", "🖼️", "<b>", "</b>", "<", ">", "&", "&amp;", "&AMP;",
    "&lt;", "&eacute;", "&EACUTE;", "&nbsp;", "&#39;", "&#x263A;", "&#X263a;", "&#0;", "&#128;", "&#150;",
    "&#x110000;", "&#55296;", "&#12a;", "&bogus;", "&;", "&#;", "&#x;", "&amp", "...", "--", "—", "–", "!?", "(",
    ")", "[", "]", "{", "}", "'", '"', "'s", "'S", "'T", "O'Neil", "\u0130stanbul", "ǲ", "Ǳ", "ﬅ", "ﬆ", "ŉ", "ａｂｃ",
    "\uff5f", "\uffe0", "\uffe8", "\uffee", "\uff61", "\uffa0",
]


def make_texts(n: int, seed: int) -> list[str]:
    rng = random.Random(seed)
    ents = [k for k in html.entities.html5 if k.endswith(";")]
    texts = []
    for _ in range(n):
        parts = []
        for _ in range(rng.randint(1, 14)):
            r = rng.random()
            if r < 0.1:
                parts.append("&" + rng.choice(ents))
            elif r < 0.15:
                parts.append("&#%d;" % rng.randint(0, 200000))
            elif r < 0.18:
                parts.append("&#x%X;" % rng.randint(0, 0x110100))
            elif r < 0.22:
                parts.append(chr(rng.randint(0x20, 0x2FFF)))
            else:
                parts.append(rng.choice(PIECES))
        texts.append(rng.choice(["", " ", " ", "  ", "\t"]).join(parts))
    return texts


def main() -> int:
    import export_clip
    import make_tiny_clip

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--n", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    texts = make_texts(args.n, args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        export_clip.write_vocab_files(Path(tmp))
        slow = make_tiny_clip.slow_ids_subprocess(Path(tmp), texts)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"texts": texts, "ids": slow["ids"]}, ensure_ascii=False))
    print(f"tokenizer_cases: {len(texts)} cases -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
