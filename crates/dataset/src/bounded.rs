//! Reading a whole file from outside without letting it decide what that costs: only regular
//! files (a FIFO blocks, `/dev/zero` never ends), and at most a given number of bytes.
use std::io::Read;
use std::path::Path;

/// Why [`read_bounded`] read nothing.
#[derive(Debug)]
pub enum BoundedReadError {
    /// A directory, FIFO, device or socket.
    NotRegular,
    /// More than the bound: the file's size, or (if it grew while being read) the bytes read.
    TooLarge {
        /// How many bytes the file had at least.
        bytes: u64,
    },
    /// Opening or reading failed.
    Io(std::io::Error),
}

/// The bytes of the regular file `path`, at most `max_bytes` of them.
pub fn read_bounded(path: &Path, max_bytes: u64) -> Result<Vec<u8>, BoundedReadError> {
    // Checked before opening: opening a FIFO blocks until someone writes to it.
    let meta = std::fs::metadata(path).map_err(BoundedReadError::Io)?;
    if !meta.is_file() {
        return Err(BoundedReadError::NotRegular);
    }
    if meta.len() > max_bytes {
        return Err(BoundedReadError::TooLarge { bytes: meta.len() });
    }
    let file = std::fs::File::open(path).map_err(BoundedReadError::Io)?;
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    file.take(max_bytes + 1)
        .read_to_end(&mut bytes)
        .map_err(BoundedReadError::Io)?;
    if bytes.len() as u64 > max_bytes {
        return Err(BoundedReadError::TooLarge {
            bytes: bytes.len() as u64,
        });
    }
    Ok(bytes)
}
