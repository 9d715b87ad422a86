//! Vector files: fixed-size L2-normalised rows behind a small checksummed header, mmapped.
//!
//! Layout (little-endian), [`HEADER_LEN`] bytes of header then `rows * dim` values:
//!
//! | bytes  | field                                                      |
//! |--------|------------------------------------------------------------|
//! | 0..8   | magic `VLLOCVEC`                                           |
//! | 8..12  | format version ([`FORMAT_VERSION`])                        |
//! | 12..16 | dtype: 0 = f32, 1 = f16                                    |
//! | 16..20 | dim                                                        |
//! | 20..24 | reserved, 0                                                |
//! | 24..32 | rows                                                       |
//! | 32..64 | model fingerprint (sha256 of the model files)              |
//! | 64..68 | CRC-32 of the body                                         |
//! | 68..128| reserved, 0                                                |
//!
//! A file is written once under a temporary name, fsynced, and renamed into place; it is
//! never modified afterwards. That is what makes mmapping it safe and a crash harmless: a
//! reader sees either no file or a complete one.
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use half::f16;
use memmap2::Mmap;

use super::error::StoreError;
use super::fs;
use super::kernels::{dot_many, dot_many_f16};

/// Magic bytes at the start of every vector file.
pub const MAGIC: [u8; 8] = *b"VLLOCVEC";
/// Version of the layout this module writes and reads.
pub const FORMAT_VERSION: u32 = 1;
/// Header size; rows start here (a multiple of 64, so rows stay aligned for SIMD loads).
pub const HEADER_LEN: usize = 128;

/// How row values are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Dtype {
    /// 32-bit floats: exact.
    #[default]
    F32,
    /// 16-bit floats: half the size and memory bandwidth, ~1e-3 relative error.
    F16,
}

impl Dtype {
    /// Bytes per value.
    pub fn size(self) -> usize {
        match self {
            Dtype::F32 => 4,
            Dtype::F16 => 2,
        }
    }

    fn code(self) -> u32 {
        match self {
            Dtype::F32 => 0,
            Dtype::F16 => 1,
        }
    }

    fn from_code(code: u32) -> Option<Dtype> {
        match code {
            0 => Some(Dtype::F32),
            1 => Some(Dtype::F16),
            _ => None,
        }
    }

    /// The name used in the catalog and in `--dtype`.
    pub fn name(self) -> &'static str {
        match self {
            Dtype::F32 => "f32",
            Dtype::F16 => "f16",
        }
    }
}

impl std::fmt::Display for Dtype {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Dtype {
    type Err = String;

    fn from_str(s: &str) -> Result<Dtype, String> {
        match s {
            "f32" => Ok(Dtype::F32),
            "f16" => Ok(Dtype::F16),
            _ => Err(format!("unknown dtype {s:?}: expected f32 or f16")),
        }
    }
}

/// The header of a vector file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    /// Storage type of the values.
    pub dtype: Dtype,
    /// Values per row.
    pub dim: usize,
    /// Number of rows.
    pub rows: usize,
    /// Fingerprint of the model that produced the rows.
    pub fingerprint: [u8; 32],
    /// CRC-32 of the body.
    pub checksum: u32,
}

impl Header {
    fn encode(&self) -> [u8; HEADER_LEN] {
        let mut b = [0u8; HEADER_LEN];
        b[0..8].copy_from_slice(&MAGIC);
        b[8..12].copy_from_slice(&FORMAT_VERSION.to_le_bytes());
        b[12..16].copy_from_slice(&self.dtype.code().to_le_bytes());
        b[16..20].copy_from_slice(&(self.dim as u32).to_le_bytes());
        b[24..32].copy_from_slice(&(self.rows as u64).to_le_bytes());
        b[32..64].copy_from_slice(&self.fingerprint);
        b[64..68].copy_from_slice(&self.checksum.to_le_bytes());
        b
    }

    fn decode(b: &[u8], path: &Path) -> Result<Header, StoreError> {
        if b.len() < HEADER_LEN {
            return Err(StoreError::corrupt(
                path,
                format!(
                    "{} bytes, shorter than the {HEADER_LEN}-byte header",
                    b.len()
                ),
            ));
        }
        if b[0..8] != MAGIC {
            return Err(StoreError::corrupt(
                path,
                "not a vlloc vector file (bad magic)",
            ));
        }
        let u32_at = |o: usize| u32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
        let version = u32_at(8);
        if version != FORMAT_VERSION {
            return Err(StoreError::FormatVersion {
                path: path.to_path_buf(),
                found: version,
                supported: FORMAT_VERSION,
            });
        }
        let dtype = Dtype::from_code(u32_at(12)).ok_or_else(|| {
            StoreError::corrupt(path, format!("unknown dtype code {}", u32_at(12)))
        })?;
        let mut rows = [0u8; 8];
        rows.copy_from_slice(&b[24..32]);
        let mut fingerprint = [0u8; 32];
        fingerprint.copy_from_slice(&b[32..64]);
        Ok(Header {
            dtype,
            dim: u32_at(16) as usize,
            rows: u64::from_le_bytes(rows) as usize,
            fingerprint,
            checksum: u32_at(64),
        })
    }

    /// The header of the vector file whose whole content is `file`, checked against the
    /// file's length (not the body checksum); `path` only names the file in errors.
    pub fn parse(file: &[u8], path: &Path) -> Result<Header, StoreError> {
        let header = Header::decode(file, path)?;
        // Checked to the end: rows and dim come from the file, and 2^63 - 1 rows of one f16
        // value overflow only when the header is added.
        let len = header
            .body_len()
            .and_then(|body| body.checked_add(HEADER_LEN))
            .ok_or_else(|| StoreError::corrupt(path, "row count times dim overflows"))?;
        if file.len() != len {
            return Err(StoreError::corrupt(
                path,
                format!(
                    "{} bytes, but the header promises {} rows of {} {} values ({} bytes): truncated or padded",
                    file.len(),
                    header.rows,
                    header.dim,
                    header.dtype.name(),
                    len
                ),
            ));
        }
        Ok(header)
    }

    fn body_len(&self) -> Option<usize> {
        self.rows
            .checked_mul(self.dim)?
            .checked_mul(self.dtype.size())
    }
}

/// Streams rows into a new vector file; nothing is visible at `path` until [`finish`].
///
/// [`finish`]: VectorWriter::finish
pub struct VectorWriter {
    out: BufWriter<File>,
    tmp: PathBuf,
    path: PathBuf,
    header: Header,
    crc: crc32fast::Hasher,
    scratch: Vec<u8>,
}

impl VectorWriter {
    /// Starts a file that will appear at `path`.
    pub fn create(
        path: &Path,
        dim: usize,
        dtype: Dtype,
        fingerprint: [u8; 32],
    ) -> Result<VectorWriter, StoreError> {
        let tmp = fs::temp_name(path);
        let file = File::create(&tmp).map_err(|e| StoreError::io(&tmp, e))?;
        let mut out = BufWriter::with_capacity(1 << 20, file);
        out.write_all(&[0u8; HEADER_LEN])
            .map_err(|e| StoreError::io(&tmp, e))?;
        Ok(VectorWriter {
            out,
            tmp,
            path: path.to_path_buf(),
            header: Header {
                dtype,
                dim,
                rows: 0,
                fingerprint,
                checksum: 0,
            },
            crc: crc32fast::Hasher::new(),
            scratch: Vec::new(),
        })
    }

    /// Appends one row.
    pub fn push(&mut self, row: &[f32]) -> Result<(), StoreError> {
        if row.len() != self.header.dim {
            return Err(StoreError::Invalid(format!(
                "row of {} values pushed into a file of dim {}",
                row.len(),
                self.header.dim
            )));
        }
        self.scratch.clear();
        match self.header.dtype {
            Dtype::F32 => row
                .iter()
                .for_each(|x| self.scratch.extend_from_slice(&x.to_le_bytes())),
            Dtype::F16 => row.iter().for_each(|x| {
                self.scratch
                    .extend_from_slice(&f16::from_f32(*x).to_le_bytes())
            }),
        }
        self.push_encoded(&self.scratch.clone())
    }

    /// Appends a row already in this file's dtype and byte order (copying from another file).
    pub fn push_encoded(&mut self, bytes: &[u8]) -> Result<(), StoreError> {
        if bytes.len() != self.header.dim * self.header.dtype.size() {
            return Err(StoreError::Invalid(format!(
                "encoded row of {} bytes does not fit dim {}",
                bytes.len(),
                self.header.dim
            )));
        }
        self.crc.update(bytes);
        self.out
            .write_all(bytes)
            .map_err(|e| StoreError::io(&self.tmp, e))?;
        self.header.rows += 1;
        Ok(())
    }

    /// Rows written so far.
    pub fn rows(&self) -> usize {
        self.header.rows
    }

    /// Writes the header, fsyncs, and renames the file into place. Returns the header.
    pub fn finish(self) -> Result<Header, StoreError> {
        let VectorWriter {
            out,
            tmp,
            path,
            mut header,
            crc,
            ..
        } = self;
        header.checksum = crc.finalize();
        let mut file = out
            .into_inner()
            .map_err(|e| StoreError::io(&tmp, e.into_error()))?;
        let io = |e| StoreError::io(&tmp, e);
        file.seek(SeekFrom::Start(0)).map_err(io)?;
        file.write_all(&header.encode()).map_err(io)?;
        file.sync_all().map_err(io)?;
        drop(file);
        fs::rename_durably(&tmp, &path)?;
        Ok(header)
    }
}

/// An open, memory-mapped vector file.
pub struct VectorFile {
    map: Mmap,
    header: Header,
    path: PathBuf,
}

impl VectorFile {
    /// Opens and maps a file, checking its header and length (not the body checksum: see
    /// [`VectorFile::verify`]).
    pub fn open(path: &Path) -> Result<VectorFile, StoreError> {
        let file = File::open(path).map_err(|e| StoreError::io(path, e))?;
        // SAFETY: vector files are written once under a temporary name and renamed into
        // place, and vlloc never modifies or truncates them afterwards. Another program
        // truncating the file while it is mapped could still raise SIGBUS; that is outside
        // what an index directory supports.
        let map = unsafe { Mmap::map(&file) }.map_err(|e| StoreError::io(path, e))?;
        let header = Header::parse(&map, path)?;
        Ok(VectorFile {
            map,
            header,
            path: path.to_path_buf(),
        })
    }

    /// Recomputes the body checksum.
    pub fn verify(&self) -> Result<(), StoreError> {
        let crc = crc32fast::hash(self.body());
        if crc != self.header.checksum {
            return Err(StoreError::corrupt(
                &self.path,
                format!(
                    "body checksum {crc:08x} does not match the header's {:08x}",
                    self.header.checksum
                ),
            ));
        }
        Ok(())
    }

    /// The header.
    pub fn header(&self) -> &Header {
        &self.header
    }

    /// The file path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.header.rows
    }

    /// Values per row.
    pub fn dim(&self) -> usize {
        self.header.dim
    }

    fn body(&self) -> &[u8] {
        &self.map[HEADER_LEN..]
    }

    /// Raw bytes of rows `start..end` in the file's dtype.
    pub fn encoded_rows(&self, start: usize, end: usize) -> &[u8] {
        let w = self.header.dim * self.header.dtype.size();
        &self.body()[start * w..end * w]
    }

    /// Rows `start..end` as f32 without copying, when the file stores f32.
    pub fn f32_rows(&self, start: usize, end: usize) -> Option<&[f32]> {
        match self.header.dtype {
            Dtype::F32 => bytemuck::try_cast_slice(self.encoded_rows(start, end)).ok(),
            Dtype::F16 => None,
        }
    }

    /// Rows `start..end` as f16 without copying, when the file stores f16.
    pub fn f16_rows(&self, start: usize, end: usize) -> Option<&[f16]> {
        match self.header.dtype {
            Dtype::F16 => bytemuck::try_cast_slice(self.encoded_rows(start, end)).ok(),
            Dtype::F32 => None,
        }
    }

    /// One row decoded to f32 (a copy; the search path uses the slices instead).
    pub fn row(&self, i: usize) -> Vec<f32> {
        match self.header.dtype {
            Dtype::F32 => self
                .f32_rows(i, i + 1)
                .map(<[f32]>::to_vec)
                .unwrap_or_default(),
            Dtype::F16 => self
                .f16_rows(i, i + 1)
                .map(|r| r.iter().map(|x| x.to_f32()).collect())
                .unwrap_or_default(),
        }
    }

    /// Dot products of rows `start..end` with `query`, written to `out` (one per row), with
    /// the best kernel of [`super::kernels`] for the file's dtype.
    pub fn dot_rows(&self, start: usize, end: usize, query: &[f32], out: &mut [f32]) {
        let dim = self.header.dim;
        debug_assert_eq!(query.len(), dim);
        debug_assert_eq!(out.len(), end - start);
        if let Some(rows) = self.f32_rows(start, end) {
            dot_many(rows, query, out);
        } else if let Some(rows) = self.f16_rows(start, end) {
            dot_many_f16(rows, query, out);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(n: usize, dim: usize) -> Vec<Vec<f32>> {
        (0..n)
            .map(|i| {
                (0..dim)
                    .map(|j| ((i * 31 + j * 7) % 13) as f32 / 13.0 - 0.4)
                    .collect()
            })
            .collect()
    }

    fn write(path: &Path, data: &[Vec<f32>], dtype: Dtype) -> Header {
        let mut w = VectorWriter::create(path, data[0].len(), dtype, [7; 32]).unwrap();
        for r in data {
            w.push(r).unwrap();
        }
        w.finish().unwrap()
    }

    #[test]
    fn f32_round_trip_is_exact_and_zero_copy() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v.bin");
        let data = rows(5, 19);
        let h = write(&path, &data, Dtype::F32);
        let f = VectorFile::open(&path).unwrap();
        assert_eq!(f.header(), &h);
        f.verify().unwrap();
        assert_eq!(f.rows(), 5);
        for (i, r) in data.iter().enumerate() {
            assert_eq!(&f.row(i), r);
        }
        let q = &data[2];
        let mut out = vec![0.0; 5];
        f.dot_rows(0, 5, q, &mut out);
        for (i, r) in data.iter().enumerate() {
            let naive: f32 = r.iter().zip(q).map(|(a, b)| a * b).sum();
            assert!((out[i] - naive).abs() < 1e-5);
        }
        assert!(f.f32_rows(1, 3).is_some());
        let leftovers: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(leftovers.len(), 1, "no temporary file left: {leftovers:?}");
    }

    #[test]
    fn f16_round_trip_is_close() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v.bin");
        let data = rows(4, 33);
        write(&path, &data, Dtype::F16);
        let f = VectorFile::open(&path).unwrap();
        assert_eq!(
            std::fs::metadata(&path).unwrap().len() as usize,
            HEADER_LEN + 4 * 33 * 2
        );
        for (i, r) in data.iter().enumerate() {
            for (a, b) in f.row(i).iter().zip(r) {
                assert!((a - b).abs() < 1e-3);
            }
        }
    }

    #[test]
    fn damaged_files_are_reported() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v.bin");
        write(&path, &rows(3, 8), Dtype::F32);
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[HEADER_LEN + 5] ^= 0xff;
        std::fs::write(&path, &bytes).unwrap();
        let e = VectorFile::open(&path)
            .unwrap()
            .verify()
            .unwrap_err()
            .to_string();
        assert!(e.contains("v.bin") && e.contains("checksum"), "{e}");
        std::fs::write(&path, &bytes[..bytes.len() - 4]).unwrap();
        let e = VectorFile::open(&path).err().unwrap().to_string();
        assert!(e.contains("truncated"), "{e}");
        bytes[8] = 9;
        std::fs::write(&path, &bytes).unwrap();
        let e = VectorFile::open(&path).err().unwrap().to_string();
        assert!(e.contains("format version 9"), "{e}");
        std::fs::write(&path, b"hello").unwrap();
        assert!(
            VectorFile::open(&path)
                .err()
                .unwrap()
                .to_string()
                .contains("header")
        );
        std::fs::write(&path, [0u8; 200]).unwrap();
        assert!(
            VectorFile::open(&path)
                .err()
                .unwrap()
                .to_string()
                .contains("bad magic")
        );
    }

    #[test]
    fn a_length_that_overflows_with_the_header_is_refused() {
        // Found by the vector_header fuzz target: the body fits in usize, body + 128 not.
        let header = Header {
            dtype: Dtype::F16,
            dim: 1,
            rows: (1 << 63) - 1,
            fingerprint: [0; 32],
            checksum: 0,
        };
        let e = Header::parse(&header.encode(), Path::new("v.bin"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("v.bin") && e.contains("overflows"), "{e}");
    }

    #[test]
    fn f16_file_rows_score_through_the_f16_kernel() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v.bin");
        let data = rows(9, 37);
        write(&path, &data, Dtype::F16);
        let f = VectorFile::open(&path).unwrap();
        let q = &data[4];
        let mut out = vec![0.0; 7];
        f.dot_rows(1, 8, q, &mut out);
        for (i, o) in out.iter().enumerate() {
            let expected: f32 = f.row(i + 1).iter().zip(q).map(|(a, b)| a * b).sum();
            assert!((o - expected).abs() < 1e-5, "{o} vs {expected}");
        }
    }

    #[test]
    fn wrong_dimension_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut w =
            VectorWriter::create(&dir.path().join("v.bin"), 4, Dtype::F32, [0; 32]).unwrap();
        assert!(w.push(&[1.0, 2.0]).is_err());
    }
}
