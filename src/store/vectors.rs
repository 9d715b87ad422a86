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

// moved to store::fs; re-exported for search::hnsw until it uses store::fs.
pub use super::fs::sync_dir;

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
        let header = Header::decode(&map, path)?;
        let body = header
            .body_len()
            .ok_or_else(|| StoreError::corrupt(path, "row count times dim overflows"))?;
        if map.len() != HEADER_LEN + body {
            return Err(StoreError::corrupt(
                path,
                format!(
                    "{} bytes, but the header promises {} rows of {} {} values ({} bytes): truncated or padded",
                    map.len(),
                    header.rows,
                    header.dim,
                    header.dtype.name(),
                    HEADER_LEN + body
                ),
            ));
        }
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

    /// Dot products of rows `start..end` with `query`, written to `out` (one per row).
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

/// A dot-product kernel: the portable one, or one for an x86-64 vector extension.
///
/// [`Kernel::best`] is chosen once per process from what the CPU reports; every kernel
/// computes the same dot products up to f32 rounding (they sum in different orders), and
/// the unit tests compare each one with the portable kernel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// Portable Rust in 16 independent lanes (SSE2 on x86-64); f16 widened one value at a time.
    Portable,
    /// AVX2 + FMA, 8-wide, four rows at a time; f16 widened by F16C.
    Avx2,
    /// AVX-512 (F, BW, VL), 16-wide, four rows at a time, masked tails; f16 widened by
    /// `vcvtph2ps`.
    Avx512,
}

/// Rows scored together: the query is loaded once per block and each row has its own
/// accumulator, so four independent FMA chains hide the FMA latency.
const BLOCK: usize = 4;

/// How far ahead (in bytes past the current block) the vector kernels prefetch, so that
/// the next 4 KiB page is already on its way when the hardware prefetcher, which stops at
/// page boundaries, would have to start again.
const PREFETCH_BYTES: usize = 2048;

impl Kernel {
    /// Every kernel, slowest first.
    pub const ALL: [Kernel; 3] = [Kernel::Portable, Kernel::Avx2, Kernel::Avx512];

    /// Its name (`portable`, `avx2`, `avx512`).
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Portable => "portable",
            Kernel::Avx2 => "avx2",
            Kernel::Avx512 => "avx512",
        }
    }

    /// Whether this CPU can run it.
    pub fn is_available(self) -> bool {
        match self {
            Kernel::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                    && std::arch::is_x86_feature_detected!("f16c")
            }
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 => {
                std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512bw")
                    && std::arch::is_x86_feature_detected!("avx512vl")
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// The kernels this CPU can run, slowest first.
    pub fn available() -> Vec<Kernel> {
        Kernel::ALL
            .into_iter()
            .filter(|k| k.is_available())
            .collect()
    }

    /// The fastest kernel this CPU can run (detected once).
    pub fn best() -> Kernel {
        use std::sync::atomic::{AtomicU8, Ordering};
        static BEST: AtomicU8 = AtomicU8::new(u8::MAX);
        match BEST.load(Ordering::Relaxed) {
            0 => Kernel::Portable,
            1 => Kernel::Avx2,
            2 => Kernel::Avx512,
            _ => {
                let best = Kernel::available().pop().unwrap_or(Kernel::Portable);
                BEST.store(best as u8, Ordering::Relaxed);
                best
            }
        }
    }

    /// `out[i] = rows[i] · query` (f32 rows) with this kernel; the portable one if the CPU
    /// cannot run it. Rows are consecutive runs of `query.len()` values; `out` gets one value
    /// per complete row, up to its length.
    pub fn dot_many(self, rows: &[f32], query: &[f32], out: &mut [f32]) {
        self.dot_rows(rows, query, out);
    }

    /// `out[i] = rows[i] · query` for f16 rows (widened to f32, products summed in f32).
    pub fn dot_many_f16(self, rows: &[f16], query: &[f32], out: &mut [f32]) {
        self.dot_rows(rows, query, out);
    }

    /// [`Kernel::dot_many`] for either stored value type.
    fn dot_rows<T: RowValue>(self, rows: &[T], query: &[f32], out: &mut [f32]) {
        let n = out
            .len()
            .min(rows.len().checked_div(query.len()).unwrap_or(0));
        let (rows, out) = (&rows[..n * query.len()], &mut out[..n]);
        if query.is_empty() {
            out.fill(0.0);
            return;
        }
        #[cfg(target_arch = "x86_64")]
        match self {
            // SAFETY: the CPU has the features each function is compiled for.
            Kernel::Avx512 if self.is_available() => {
                return unsafe { x86::many_avx512(rows, query, out) };
            }
            Kernel::Avx2 if self.is_available() => {
                return unsafe { x86::many_avx2(rows, query, out) };
            }
            _ => {}
        }
        for (o, row) in out.iter_mut().zip(rows.chunks_exact(query.len())) {
            *o = dot_lanes(row, query);
        }
    }
}

/// A value type rows are stored in (f32 or f16): what the kernels read and widen to f32.
trait RowValue: Copy + Into<f32> {
    /// Bytes per value.
    const SIZE: usize;
}
impl RowValue for f32 {
    const SIZE: usize = 4;
}
impl RowValue for f16 {
    const SIZE: usize = 2;
}

/// `out[i] = rows[i] · query` for consecutive rows of `query.len()` values, with the best
/// kernel this CPU runs ([`Kernel::best`]: AVX-512, else AVX2+FMA, else portable).
pub fn dot_many(rows: &[f32], query: &[f32], out: &mut [f32]) {
    Kernel::best().dot_many(rows, query, out);
}

/// [`dot_many`] for f16 rows, widened inside the kernel (no intermediate buffer).
pub fn dot_many_f16(rows: &[f16], query: &[f32], out: &mut [f32]) {
    Kernel::best().dot_many_f16(rows, query, out);
}

/// Dot product of two slices of equal length.
pub fn dot_f32(a: &[f32], b: &[f32]) -> f32 {
    let mut out = [0.0f32];
    dot_many(a, b, &mut out);
    out[0]
}

/// Dot product in 16 independent lanes so the compiler vectorises it (the portable kernel);
/// f16 values are widened one at a time.
#[inline(always)]
fn dot_lanes<T: RowValue>(a: &[T], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 16];
    let (ca, cb) = (a.chunks_exact(16), b.chunks_exact(16));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| (*x).into() * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..16 {
            acc[k] += x[k].into() * y[k];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// The x86-64 kernels. Each takes `rows.len() == out.len() * query.len()`, `query` not empty.
///
/// A row's dot product is summed in the same order whether it is scored in a block of
/// [`BLOCK`] rows or alone (one generic routine does both), so its score never depends on
/// which rows it was scored with: chunk `c` of the row (16 values for AVX-512, 8 for AVX2,
/// the masked or scalar tail last) goes into accumulator `c % 2`, and the result is the
/// horizontal sum of the two accumulators added (plus the scalar tail, AVX2).
#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::{BLOCK, PREFETCH_BYTES, RowValue as Source};

    /// Prefetches the cache line `offset + PREFETCH_BYTES` past `base` (a hint: an address
    /// past the end of the mapping is harmless, and no reference to it is formed).
    #[inline(always)]
    fn prefetch_ahead(base: *const u8, offset: usize) {
        let p = base.wrapping_add(offset + PREFETCH_BYTES) as *const i8;
        // SAFETY: prefetching is a hint that never faults.
        unsafe { _mm_prefetch::<_MM_HINT_T0>(p) };
    }

    #[inline]
    #[target_feature(enable = "avx")]
    fn hsum256(v: __m256) -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_movehdup_ps(s));
        _mm_cvtss_f32(s)
    }

    /// 16 values of row data at `p` as f32.
    #[inline(always)]
    unsafe fn load16<T: Source>(p: *const T) -> __m512 {
        // SAFETY: the caller guarantees 16 readable values at `p`; the kernels using this
        // are compiled with AVX-512F.
        unsafe {
            if T::SIZE == 4 {
                _mm512_loadu_ps(p as *const f32)
            } else {
                _mm512_cvtph_ps(_mm256_loadu_si256(p as *const __m256i))
            }
        }
    }

    /// The lanes of `mask` of row data at `p` as f32 (the others 0; nothing else is read).
    #[inline(always)]
    unsafe fn load16_masked<T: Source>(mask: __mmask16, p: *const T) -> __m512 {
        // SAFETY: masked-off lanes are not accessed; the kernels are compiled with
        // AVX-512F/BW/VL.
        unsafe {
            if T::SIZE == 4 {
                _mm512_maskz_loadu_ps(mask, p as *const f32)
            } else {
                _mm512_cvtph_ps(_mm256_maskz_loadu_epi16(mask, p as *const i16))
            }
        }
    }

    /// 8 values of row data at `p` as f32.
    #[inline(always)]
    unsafe fn load8<T: Source>(p: *const T) -> __m256 {
        // SAFETY: the caller guarantees 8 readable values at `p`; the kernels using this
        // are compiled with AVX2, FMA and F16C.
        unsafe {
            if T::SIZE == 4 {
                _mm256_loadu_ps(p as *const f32)
            } else {
                _mm256_cvtph_ps(_mm_loadu_si128(p as *const __m128i))
            }
        }
    }

    /// Dot products of `R` consecutive rows at `base` with `query` (AVX-512).
    #[inline(always)]
    unsafe fn rows_avx512<T: Source, const R: usize>(base: *const T, query: &[f32]) -> [f32; R] {
        let dim = query.len();
        let full = dim / 16 * 16;
        let mask: __mmask16 = ((1u32 << (dim - full)) - 1) as u16;
        let q = query.as_ptr();
        // SAFETY (all loads): row r spans base + r*dim .. + dim values, which the caller
        // guarantees readable; masked loads touch only the lanes below `dim`.
        unsafe {
            let mut acc = [[_mm512_setzero_ps(); 2]; R];
            let mut j = 0;
            while j + 32 <= full {
                let (q0, q1) = (_mm512_loadu_ps(q.add(j)), _mm512_loadu_ps(q.add(j + 16)));
                for (r, a) in acc.iter_mut().enumerate() {
                    let p = base.add(r * dim + j);
                    if R > 1 {
                        // The same place in the next block, and PREFETCH_BYTES beyond.
                        prefetch_ahead(p as *const u8, R * dim * T::SIZE);
                        if T::SIZE == 4 {
                            prefetch_ahead(p.add(16) as *const u8, R * dim * T::SIZE);
                        }
                    }
                    a[0] = _mm512_fmadd_ps(load16(p), q0, a[0]);
                    a[1] = _mm512_fmadd_ps(load16(p.add(16)), q1, a[1]);
                }
                j += 32;
            }
            if j < full {
                let q0 = _mm512_loadu_ps(q.add(j));
                for (r, a) in acc.iter_mut().enumerate() {
                    a[0] = _mm512_fmadd_ps(load16(base.add(r * dim + j)), q0, a[0]);
                }
            }
            if mask != 0 {
                let slot = (full / 16) % 2;
                let qt = _mm512_maskz_loadu_ps(mask, q.add(full));
                for (r, a) in acc.iter_mut().enumerate() {
                    let v = load16_masked(mask, base.add(r * dim + full));
                    a[slot] = _mm512_fmadd_ps(v, qt, a[slot]);
                }
            }
            acc.map(|[a0, a1]| _mm512_reduce_add_ps(_mm512_add_ps(a0, a1)))
        }
    }

    /// Dot products of `R` consecutive rows at `base` with `query` (AVX2 + FMA).
    #[inline(always)]
    unsafe fn rows_avx2<T: Source, const R: usize>(base: *const T, query: &[f32]) -> [f32; R] {
        let dim = query.len();
        let full = dim / 8 * 8;
        let q = query.as_ptr();
        // SAFETY (all loads): row r spans base + r*dim .. + dim values, which the caller
        // guarantees readable.
        unsafe {
            let mut acc = [[_mm256_setzero_ps(); 2]; R];
            let mut j = 0;
            while j + 16 <= full {
                let (q0, q1) = (_mm256_loadu_ps(q.add(j)), _mm256_loadu_ps(q.add(j + 8)));
                for (r, a) in acc.iter_mut().enumerate() {
                    let p = base.add(r * dim + j);
                    if R > 1 && (T::SIZE == 4 || j % 32 == 0) {
                        prefetch_ahead(p as *const u8, R * dim * T::SIZE);
                    }
                    a[0] = _mm256_fmadd_ps(load8(p), q0, a[0]);
                    a[1] = _mm256_fmadd_ps(load8(p.add(8)), q1, a[1]);
                }
                j += 16;
            }
            if j < full {
                let q0 = _mm256_loadu_ps(q.add(j));
                for (r, a) in acc.iter_mut().enumerate() {
                    a[0] = _mm256_fmadd_ps(load8(base.add(r * dim + j)), q0, a[0]);
                }
            }
            let mut out = [0f32; R];
            for (r, (o, [a0, a1])) in out.iter_mut().zip(acc).enumerate() {
                let row = std::slice::from_raw_parts(base.add(r * dim + full), dim - full);
                let tail: f32 = row
                    .iter()
                    .zip(&query[full..])
                    .map(|(x, y)| (*x).into() * y)
                    .sum();
                *o = hsum256(_mm256_add_ps(a0, a1)) + tail;
            }
            out
        }
    }

    /// Rows of f32 or f16 values, AVX-512. Safety: the CPU has AVX-512F/BW/VL.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub(super) unsafe fn many_avx512<T: Source>(rows: &[T], query: &[f32], out: &mut [f32]) {
        let dim = query.len();
        let mut base = rows.as_ptr();
        let mut blocks = out.chunks_exact_mut(BLOCK);
        // SAFETY: `rows` holds out.len() rows of `dim` values, visited in order.
        unsafe {
            for o in &mut blocks {
                o.copy_from_slice(&rows_avx512::<T, BLOCK>(base, query));
                base = base.add(BLOCK * dim);
            }
            for o in blocks.into_remainder() {
                *o = rows_avx512::<T, 1>(base, query)[0];
                base = base.add(dim);
            }
        }
    }

    /// Rows of f32 or f16 values, AVX2 + FMA (+ F16C). Safety: the CPU has AVX2, FMA, F16C.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub(super) unsafe fn many_avx2<T: Source>(rows: &[T], query: &[f32], out: &mut [f32]) {
        let dim = query.len();
        let mut base = rows.as_ptr();
        let mut blocks = out.chunks_exact_mut(BLOCK);
        // SAFETY: `rows` holds out.len() rows of `dim` values, visited in order.
        unsafe {
            for o in &mut blocks {
                o.copy_from_slice(&rows_avx2::<T, BLOCK>(base, query));
                base = base.add(BLOCK * dim);
            }
            for o in blocks.into_remainder() {
                *o = rows_avx2::<T, 1>(base, query)[0];
                base = base.add(dim);
            }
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

    /// Deterministic values in [-1, 1) (xorshift), some exactly representable in f16.
    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut state = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        (0..n)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state >> 40) as f32 / (1u64 << 23) as f32 - 1.0
            })
            .collect()
    }

    fn naive(row: &[f32], q: &[f32]) -> f64 {
        row.iter().zip(q).map(|(a, b)| *a as f64 * *b as f64).sum()
    }

    #[test]
    fn every_kernel_matches_the_portable_one_f32_and_f16_with_tails() {
        let kernels = Kernel::available();
        assert_eq!(kernels[0], Kernel::Portable);
        assert_eq!(Kernel::best(), *kernels.last().unwrap());
        eprintln!("kernels on this CPU: {:?}", kernels);
        for dim in [
            1usize, 2, 7, 8, 9, 15, 16, 17, 31, 32, 33, 48, 63, 64, 65, 100, 512, 515, 768,
        ] {
            for n in [0usize, 1, 2, 3, 4, 5, 7, 8, 9, 13] {
                let rows = values(n * dim, (dim * 1000 + n) as u64);
                let q = values(dim, dim as u64 + 7);
                let halves: Vec<f16> = rows.iter().map(|&x| f16::from_f32(x)).collect();
                let widened: Vec<f32> = halves.iter().map(|x| x.to_f32()).collect();
                let mut reference = vec![0f32; n];
                let mut reference16 = vec![0f32; n];
                Kernel::Portable.dot_many(&rows, &q, &mut reference);
                Kernel::Portable.dot_many_f16(&halves, &q, &mut reference16);
                for i in 0..n {
                    let row = &rows[i * dim..(i + 1) * dim];
                    let exact = naive(row, &q);
                    let scale: f64 = row
                        .iter()
                        .zip(&q)
                        .map(|(a, b)| (*a as f64 * *b as f64).abs())
                        .sum();
                    let tol = 1e-6 * scale.max(1.0);
                    assert!(
                        (reference[i] as f64 - exact).abs() <= tol,
                        "portable dim {dim} row {i}"
                    );
                    let exact16 = naive(&widened[i * dim..(i + 1) * dim], &q);
                    assert!(
                        (reference16[i] as f64 - exact16).abs() <= tol,
                        "portable f16 dim {dim} row {i}"
                    );
                }
                for &k in &kernels {
                    // An `out` longer than the rows: only complete rows are written.
                    let mut got = vec![f32::NAN; n + 1];
                    let mut got16 = vec![f32::NAN; n + 1];
                    k.dot_many(&rows, &q, &mut got);
                    k.dot_many_f16(&halves, &q, &mut got16);
                    assert!(
                        got[n].is_nan() && got16[n].is_nan(),
                        "{k:?} wrote past the rows"
                    );
                    for i in 0..n {
                        let row = &rows[i * dim..(i + 1) * dim];
                        let scale: f64 = row
                            .iter()
                            .zip(&q)
                            .map(|(a, b)| (*a as f64 * *b as f64).abs())
                            .sum();
                        let tol = 2e-6 * scale.max(1.0);
                        assert!(
                            (got[i] - reference[i]).abs() as f64 <= tol,
                            "{k:?} f32 dim {dim} n {n} row {i}: {} vs {}",
                            got[i],
                            reference[i]
                        );
                        assert!(
                            (got16[i] - reference16[i]).abs() as f64 <= tol,
                            "{k:?} f16 dim {dim} n {n} row {i}: {} vs {}",
                            got16[i],
                            reference16[i]
                        );
                    }
                }
            }
        }
        // Unaligned slices (an odd offset into the buffer) give the same results.
        let dim = 37;
        let buf = values(11 * dim + 1, 99);
        let q = values(dim, 5);
        for &k in &kernels {
            let (mut a, mut b) = (vec![0f32; 11], vec![0f32; 11]);
            k.dot_many(&buf[1..], &q, &mut a);
            Kernel::Portable.dot_many(&buf[1..], &q, &mut b);
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() < 1e-5, "{k:?} unaligned");
            }
        }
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
