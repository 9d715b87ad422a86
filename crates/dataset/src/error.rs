//! The one error type of the dataset readers: every variant names the file it is about.
use std::path::{Path, PathBuf};

use crate::bounded::{BoundedReadError, read_bounded};

/// A dataset file could not be read or is not what its format says it must be.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DatasetError {
    /// The file could not be opened or read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What the operating system said.
        source: std::io::Error,
    },
    /// The file was read but its content breaks the format.
    #[error("{}: {problem}", path.display())]
    Malformed {
        /// The file.
        path: PathBuf,
        /// What is wrong and where (record, line, field).
        problem: String,
    },
    /// Something the command needs is not in the dataset.
    #[error("{}: {problem}", path.display())]
    Missing {
        /// Where it was looked for.
        path: PathBuf,
        /// What is missing.
        problem: String,
    },
}

impl DatasetError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        DatasetError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    pub(crate) fn malformed(path: &Path, problem: impl Into<String>) -> Self {
        DatasetError::Malformed {
            path: path.to_path_buf(),
            problem: problem.into(),
        }
    }
}

/// Reads a whole text file of at most `max_bytes`, naming it in the error. Only regular files:
/// a FIFO or a device (`/dev/zero`) would block or never end.
pub(crate) fn read_text(path: &Path, max_bytes: u64) -> Result<String, DatasetError> {
    let bytes = read_bounded(path, max_bytes).map_err(|e| match e {
        BoundedReadError::NotRegular => DatasetError::malformed(path, "not a regular file"),
        BoundedReadError::TooLarge { .. } => DatasetError::malformed(
            path,
            format!(
                "larger than {} MiB, more than this kind of file holds",
                max_bytes >> 20
            ),
        ),
        BoundedReadError::Io(e) => DatasetError::io(path, e),
    })?;
    String::from_utf8(bytes).map_err(|e| {
        DatasetError::malformed(
            path,
            format!(
                "not UTF-8 text (invalid byte at offset {})",
                e.utf8_error().valid_up_to()
            ),
        )
    })
}

/// Turns a serde_json error into a readable problem, pointing at non-finite numbers
/// (`NaN`, `Infinity`, `1e999`), which Python's json module writes but JSON forbids.
pub(crate) fn describe_json_error(text: &str, err: &serde_json::Error) -> String {
    let (line, column) = (err.line(), err.column());
    let offset = byte_offset(text, line, column);
    let rest = offset.and_then(|o| text.get(o..)).unwrap_or("");
    let trimmed = rest.trim_start_matches([',', ':', '[', ' ']);
    let mut token: String = trimmed
        .chars()
        .take_while(|c| !matches!(c, ',' | ']' | '}' | ' ' | '\n'))
        .take(24)
        .collect();
    // serde_json may point just past a leading minus sign.
    let start = offset.map_or(0, |o| o + rest.len() - trimmed.len());
    if start > 0 && text.as_bytes().get(start - 1) == Some(&b'-') && !token.starts_with('-') {
        token.insert(0, '-');
    }
    if err.to_string().contains("number out of range") {
        // serde_json points at the number's last character: show the whole number.
        let number = offset.map_or(token.clone(), |o| number_around(text, o));
        return format!(
            "non-finite number `{number}` at line {line} column {column} (JSON numbers must be finite)"
        );
    }
    let non_finite = ["NaN", "Infinity", "-Infinity", "inf", "-inf", "nan"]
        .iter()
        .any(|t| token.starts_with(t));
    if non_finite {
        format!(
            "non-finite number `{token}` at line {line} column {column} (JSON numbers must be finite)"
        )
    } else if err.classify() == serde_json::error::Category::Data {
        // Valid JSON of the wrong shape: a missing field, a string for a number...
        format!("unexpected content: {err}")
    } else {
        format!("invalid JSON: {err}")
    }
}

/// The number (digits, sign, point, exponent) that the byte at `offset` belongs to.
fn number_around(text: &str, offset: usize) -> String {
    let is_number = |c: char| c.is_ascii_digit() || matches!(c, '+' | '-' | '.' | 'e' | 'E');
    let offset = offset.min(text.len());
    let start = text[..offset]
        .rfind(|c: char| !is_number(c))
        .map_or(0, |i| i + 1);
    let end = text[offset..]
        .find(|c: char| !is_number(c))
        .map_or(text.len(), |i| offset + i);
    text[start..end].chars().take(40).collect()
}

fn byte_offset(text: &str, line: usize, column: usize) -> Option<usize> {
    let mut start = 0;
    for (i, l) in text.split_inclusive('\n').enumerate() {
        if i + 1 == line {
            // serde_json columns are 1-based and point at (or just past) the bad token.
            let col = column.saturating_sub(1);
            return Some(start + col.min(l.len()));
        }
        start += l.len();
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_regular_files_within_the_bound_are_read() {
        let dir = tempfile::tempdir().unwrap();
        let small = dir.path().join("small.json");
        std::fs::write(&small, "0123456789").unwrap();
        assert_eq!(read_text(&small, 10).unwrap(), "0123456789");
        let e = read_text(&small, 9).unwrap_err().to_string();
        assert!(e.contains("small.json") && e.contains("larger than"), "{e}");
        let e = read_text(Path::new("/dev/zero"), 1 << 20)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("/dev/zero") && e.contains("not a regular file"),
            "{e}"
        );
        let fifo = dir.path().join("fifo.json");
        let made = std::process::Command::new("mkfifo").arg(&fifo).status();
        if made.is_ok_and(|s| s.success()) {
            let e = read_text(&fifo, 1 << 20).unwrap_err().to_string();
            assert!(e.contains("not a regular file"), "{e}");
        }
    }
}
