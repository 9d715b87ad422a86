//! The frames of the warm socket: a 4-byte big-endian length, then that many bytes of JSON
//! ([`vlloc::wire::WarmRequest`] one way, [`vlloc::wire::WarmReply`] the other). A frame over
//! the reader's bound is refused before it is read.
use std::io::{Read, Write};

/// The largest request: 32 turns of 4096 characters, 4 bytes each, are 512 KiB.
pub const MAX_REQUEST: usize = 1 << 20;
/// The largest reply: `--top 0` over a large index lists every view.
pub const MAX_REPLY: usize = 64 << 20;

/// Writes `value` as one frame.
pub fn write(out: &mut impl Write, value: &impl serde::Serialize) -> std::io::Result<()> {
    let bytes = serde_json::to_vec(value)?;
    let len = u32::try_from(bytes.len())
        .map_err(|_| std::io::Error::new(std::io::ErrorKind::InvalidInput, "frame too large"))?;
    let mut frame = Vec::with_capacity(4 + bytes.len());
    frame.extend_from_slice(&len.to_be_bytes());
    frame.extend_from_slice(&bytes);
    out.write_all(&frame)?;
    out.flush()
}

/// Reads one frame of at most `max` bytes as `T`; `Ok(None)` at a clean end of stream.
pub fn read<T: serde::de::DeserializeOwned>(
    input: &mut impl Read,
    max: usize,
) -> std::io::Result<Option<T>> {
    let mut len = [0u8; 4];
    match input.read_exact(&mut len) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Ok(None),
        Err(e) => return Err(e),
    }
    let len = u32::from_be_bytes(len) as usize;
    if len > max {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("a frame of {len} bytes, over the bound of {max}"),
        ));
    }
    let mut bytes = vec![0u8; len];
    input.read_exact(&mut bytes)?;
    serde_json::from_slice(&bytes)
        .map(Some)
        .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_reads_back_and_an_oversized_one_is_refused_unread() {
        let mut buf = Vec::new();
        write(&mut buf, &vec!["a", "b"]).unwrap();
        let back: Vec<String> = read(&mut buf.as_slice(), 100).unwrap().unwrap();
        assert_eq!(back, ["a", "b"]);
        assert!(read::<Vec<String>>(&mut buf.as_slice(), 4).is_err());
        assert!(
            read::<Vec<String>>(&mut [].as_slice(), 4)
                .unwrap()
                .is_none()
        );
        let huge = u32::MAX.to_be_bytes();
        assert!(read::<Vec<String>>(&mut huge.as_slice(), MAX_REPLY).is_err());
    }
}
