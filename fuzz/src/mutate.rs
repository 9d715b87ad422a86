//! Mutations of one input: the byte-level ones of AFL and libFuzzer (bit flips, random and
//! boundary bytes, inserts, deletes, copies, splices with another input, boundary integers),
//! and structure-aware ones for text formats (a format's tokens, boundary numbers written out
//! in decimal, whole lines deleted, repeated or swapped).
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Integers at the edges of the types parsers read: counts, lengths, offsets.
const INTERESTING: &[u64] = &[
    0,
    1,
    2,
    16,
    127,
    128,
    255,
    256,
    0x7fff,
    0xffff,
    0x7fff_ffff,
    0x8000_0000,
    0xffff_ffff,
    0x1_0000_0000,
    0x7fff_ffff_ffff_ffff,
    0x8000_0000_0000_0000,
    u64::MAX,
    u64::MAX - 127,
];

/// The same edges as text, plus the numbers JSON and Rust's float parser treat specially.
const NUMBERS: &[&str] = &[
    "0",
    "-0",
    "-1",
    "1",
    "65",
    "255",
    "256",
    "2147483647",
    "4294967295",
    "4294967296",
    "9223372036854775807",
    "9223372036854775808",
    "18446744073709551615",
    "18446744073709551616",
    "-9223372036854775809",
    "1e999",
    "-1e999",
    "1e-999",
    "1.7976931348623157e308",
    "3.4028236e38",
    "0.5",
    "nan",
    "inf",
    "NaN",
    "Infinity",
    "00",
    "1.",
    ".5",
    "+1",
];

/// Applies 1 to 8 mutations (fewer more often) to `data`, keeping it within `max_len`.
/// `pool` holds other inputs to splice with; `tokens` the format's keywords.
pub(crate) fn mutate(
    rng: &mut ChaCha8Rng,
    data: &mut Vec<u8>,
    pool: &[Vec<u8>],
    tokens: &[&[u8]],
    max_len: usize,
) {
    let count = 1 << rng.random_range(0..4);
    for _ in 0..rng.random_range(1..=count) {
        mutate_once(rng, data, pool, tokens);
    }
    data.truncate(max_len);
}

fn mutate_once(rng: &mut ChaCha8Rng, data: &mut Vec<u8>, pool: &[Vec<u8>], tokens: &[&[u8]]) {
    let len = data.len();
    let pos = |rng: &mut ChaCha8Rng| rng.random_range(0..len.max(1));
    match rng.random_range(0..16) {
        // Bit flip.
        0 if len > 0 => {
            let i = pos(rng);
            data[i] ^= 1 << rng.random_range(0..8);
        }
        // A random byte.
        1 if len > 0 => {
            let i = pos(rng);
            data[i] = rng.random();
        }
        // A small step up or down.
        2 if len > 0 => {
            let i = pos(rng);
            let step = rng.random_range(1..=16);
            data[i] = if rng.random_bool(0.5) {
                data[i].wrapping_add(step)
            } else {
                data[i].wrapping_sub(step)
            };
        }
        // Boundary bytes, ASCII punctuation and controls.
        3 if len > 0 => {
            let i = pos(rng);
            let bytes = [
                0u8, 0xff, 0x7f, 0x80, b'\n', b'\r', b' ', b'"', b'\\', b'-', b'0',
            ];
            data[i] = bytes[rng.random_range(0..bytes.len())];
        }
        // Insert random bytes.
        4 => {
            let i = rng.random_range(0..=len);
            let n = rng.random_range(1..=8);
            let bytes: Vec<u8> = (0..n).map(|_| rng.random()).collect();
            data.splice(i..i, bytes);
        }
        // Delete a range.
        5 if len > 0 => {
            let i = pos(rng);
            let n = rng.random_range(1..=(len - i).min(32));
            data.drain(i..i + n);
        }
        // Copy a range somewhere else (insert).
        6 if len > 0 => {
            let i = pos(rng);
            let n = rng.random_range(1..=(len - i).min(256));
            let chunk = data[i..i + n].to_vec();
            let at = rng.random_range(0..=len);
            data.splice(at..at, chunk);
        }
        // Splice: our head, another input's tail.
        7 if !pool.is_empty() => {
            let other = &pool[rng.random_range(0..pool.len())];
            let cut = rng.random_range(0..=len);
            let from = rng.random_range(0..=other.len());
            data.truncate(cut);
            data.extend_from_slice(&other[from..]);
        }
        // Insert a token of the format.
        8 | 9 if !tokens.is_empty() => {
            let t = tokens[rng.random_range(0..tokens.len())];
            let i = rng.random_range(0..=len);
            data.splice(i..i, t.iter().copied());
        }
        // Overwrite with a token of the format.
        10 if !tokens.is_empty() && len > 0 => {
            let t = tokens[rng.random_range(0..tokens.len())];
            let i = pos(rng);
            let end = (i + t.len()).min(len);
            data.splice(i..end, t.iter().copied());
        }
        // A boundary integer in binary, little- or big-endian, 1 to 8 bytes; at an offset
        // aligned to its width half of the time (header fields are aligned).
        11 if len > 0 => {
            let value = INTERESTING[rng.random_range(0..INTERESTING.len())];
            let width = [1usize, 2, 4, 8][rng.random_range(0..4)];
            let mut i = pos(rng);
            if rng.random_bool(0.5) {
                i -= i % width;
            }
            let bytes = if rng.random_bool(0.8) {
                value.to_le_bytes()
            } else {
                (value << (64 - 8 * width as u32)).to_be_bytes()
            };
            let end = (i + width).min(len);
            data[i..end].copy_from_slice(&bytes[..end - i]);
        }
        // A decimal number in the text replaced by a boundary one.
        12 | 13 => replace_number(rng, data),
        // Whole lines: delete, repeat or swap.
        14 => line_op(rng, data),
        // Repeat a range many times (counts and lengths that grow with the input).
        15 if len > 0 => {
            let i = pos(rng);
            let n = rng.random_range(1..=(len - i).min(64));
            let chunk = data[i..i + n].to_vec();
            let times = rng.random_range(2..=64);
            let at = i + n;
            data.splice(at..at, chunk.iter().copied().cycle().take(n * times));
        }
        // Truncate (also the fallback when an operation does not apply).
        _ => {
            if len > 0 {
                data.truncate(pos(rng));
            } else {
                data.push(rng.random());
            }
        }
    }
}

/// Replaces one run of digits (with its sign, point and exponent) by a boundary number.
fn replace_number(rng: &mut ChaCha8Rng, data: &mut Vec<u8>) {
    let starts: Vec<usize> = (0..data.len())
        .filter(|&i| data[i].is_ascii_digit() && (i == 0 || !is_number_byte(data[i - 1])))
        .collect();
    let number = NUMBERS[rng.random_range(0..NUMBERS.len())].as_bytes();
    let Some(&start) = starts.get(rng.random_range(0..starts.len().max(1))) else {
        let i = rng.random_range(0..=data.len());
        data.splice(i..i, number.iter().copied());
        return;
    };
    let start = if start > 0 && data[start - 1] == b'-' {
        start - 1
    } else {
        start
    };
    let end = (start + 1..data.len())
        .find(|&i| !is_number_byte(data[i]))
        .unwrap_or(data.len());
    data.splice(start..end, number.iter().copied());
}

fn is_number_byte(b: u8) -> bool {
    b.is_ascii_digit() || matches!(b, b'.' | b'e' | b'E' | b'+' | b'-')
}

/// Deletes, repeats or swaps whole lines (records of line formats, members of pretty JSON).
fn line_op(rng: &mut ChaCha8Rng, data: &mut Vec<u8>) {
    let mut lines: Vec<Vec<u8>> = data
        .split_inclusive(|&b| b == b'\n')
        .map(<[u8]>::to_vec)
        .collect();
    if lines.is_empty() {
        return;
    }
    let i = rng.random_range(0..lines.len());
    match rng.random_range(0..3) {
        0 => {
            lines.remove(i);
        }
        1 => {
            let copies = rng.random_range(1..=16);
            let line = lines[i].clone();
            for _ in 0..copies {
                lines.insert(i, line.clone());
            }
        }
        _ => {
            let j = rng.random_range(0..lines.len());
            lines.swap(i, j);
        }
    }
    *data = lines.concat();
}
