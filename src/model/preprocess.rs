//! Image preprocessing with CLIPImageProcessor's semantics, bit-exact with PIL where PIL is.
//!
//! The steps and their parameters come from the model's `preprocessor_config.json`:
//!
//! 1. **RGB**: grey is replicated; transparency (alpha, or a PNG's tRNS) is composited onto
//!    white with PIL's `alpha_composite` arithmetic, as transformers 5 does (4.x dropped alpha).
//!    16-bit samples keep their high byte (`v >> 8`, what PIL does for 16-bit RGB PNGs). PIL turns
//!    16-bit *grey* into white by clamping; vlloc scales it like RGB instead, on purpose.
//! 2. **Resize** the shortest side to `size.shortest_edge` (the other side
//!    `int(shortest * long / short)`, truncated, as transformers computes it) or to
//!    `size.height` x `size.width`, with PIL's convolution resampling in 8-bit fixed point
//!    (`resample` 3 = bicubic, a = -0.5, support scaled by the downscale factor: antialiased;
//!    bilinear, box, hamming and lanczos too): two separable passes rounded to u8, in the
//!    order Pillow 13 chooses.
//! 3. **Centre crop** to `crop_size` with offsets `(size - crop) // 2`; a side shorter than the
//!    crop is zero-padded by `ceil((crop - size) / 2)` before, as transformers does.
//! 4. **Rescale** (`u8 * rescale_factor`, in f64, then f32) and **normalise**
//!    (`(x - mean) / std` in f32), channel-first: `[3, H, W]`.
//!
//! The result is bit-identical to `CLIPImageProcessorPil` on PNGs and, since JPEGs are decoded
//! by libjpeg-turbo's code as in PIL, on JPEGs too (`tools/image_cases.py` checks both on
//! random sizes, modes and JPEG variants). Steps 2 and 3 are one: only the pixels that the crop
//! keeps are resized ([`super::resample::resize_region_rgb8`]).
//!
//! [`load_image`] decodes a file and applies its EXIF orientation, as
//! `transformers.image_utils.load_image` does (a photo taken sideways is encoded upright);
//! `CLIPImageProcessor` itself, given an already opened image, does not rotate.

use std::ops::Range;
use std::path::Path;

use image::{DynamicImage, ImageDecoder, ImageReader, RgbImage};
use serde::Deserialize;

use crate::dataset::bounded::{BoundedReadError, read_bounded};

pub use super::resample::{
    Filter, Region, crop_rgb8, resize_region_of_band, resize_region_rgb8, resize_rgb8,
    source_columns,
};
use super::{ModelError, Result};

/// `size` / `crop_size` of a preprocessor config: `{"shortest_edge": n}`, `{"height", "width"}`
/// or a bare number (older configs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(untagged)]
pub enum SizeSpec {
    /// Resize the shortest side to this.
    ShortestEdge {
        /// The shortest side after resizing.
        shortest_edge: u32,
    },
    /// An exact height and width.
    HeightWidth {
        /// Height in pixels.
        height: u32,
        /// Width in pixels.
        width: u32,
    },
    /// A bare number (shortest edge for `size`, a square for `crop_size`).
    Number(u32),
}

fn yes() -> bool {
    true
}
fn default_resample() -> u32 {
    3
}
fn default_rescale() -> f64 {
    1.0 / 255.0
}
fn default_size() -> SizeSpec {
    SizeSpec::ShortestEdge { shortest_edge: 224 }
}
fn default_crop() -> SizeSpec {
    SizeSpec::HeightWidth {
        height: 224,
        width: 224,
    }
}
fn default_mean() -> [f64; 3] {
    [0.48145466, 0.4578275, 0.40821073]
}
fn default_std() -> [f64; 3] {
    [0.26862954, 0.26130258, 0.27577711]
}

/// The fields of a `preprocessor_config.json` (CLIPImageProcessor) that vlloc uses; missing
/// fields take CLIPImageProcessor's defaults.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct PreprocessorConfig {
    /// Convert to RGB (always done; `false` is rejected).
    #[serde(default = "yes")]
    pub do_convert_rgb: bool,
    /// Resize before cropping.
    #[serde(default = "yes")]
    pub do_resize: bool,
    /// Target of the resize.
    #[serde(default = "default_size")]
    pub size: SizeSpec,
    /// PIL resampling filter: 1 lanczos, 2 bilinear, 3 bicubic, 4 box, 5 hamming.
    #[serde(default = "default_resample")]
    pub resample: u32,
    /// Centre-crop after resizing.
    #[serde(default = "yes")]
    pub do_center_crop: bool,
    /// Size of the crop.
    #[serde(default = "default_crop")]
    pub crop_size: SizeSpec,
    /// Multiply by `rescale_factor`.
    #[serde(default = "yes")]
    pub do_rescale: bool,
    /// Usually 1/255.
    #[serde(default = "default_rescale")]
    pub rescale_factor: f64,
    /// Subtract the mean and divide by the std, per channel.
    #[serde(default = "yes")]
    pub do_normalize: bool,
    /// Per-channel mean (RGB).
    #[serde(default = "default_mean")]
    pub image_mean: [f64; 3],
    /// Per-channel standard deviation (RGB).
    #[serde(default = "default_std")]
    pub image_std: [f64; 3],
}

impl Default for PreprocessorConfig {
    /// OpenAI CLIP's settings (224 shortest edge, 224 crop, bicubic, OpenAI mean/std).
    fn default() -> Self {
        serde_json::from_str("{}").expect("all fields have defaults")
    }
}

impl PreprocessorConfig {
    /// Read and validate a `preprocessor_config.json`.
    pub fn from_file(path: &Path) -> Result<Self> {
        let c: Self = super::read_json(path)?;
        c.validate().map_err(|reason| ModelError::BadConfig {
            path: path.to_path_buf(),
            reason,
        })?;
        Ok(c)
    }

    fn validate(&self) -> std::result::Result<(), String> {
        if !self.do_convert_rgb {
            return Err("do_convert_rgb = false is not supported (the towers take RGB)".into());
        }
        Filter::from_pil(self.resample)?;
        if !self.do_center_crop
            && !matches!(self.size, SizeSpec::HeightWidth { .. })
            && self.do_resize
        {
            return Err("without do_center_crop, size must be {height, width}: the vision tower takes a fixed size".into());
        }
        if !self.do_center_crop && !self.do_resize {
            return Err("without do_resize and do_center_crop the output size is not fixed".into());
        }
        let zero = match (self.size, self.crop_size) {
            (SizeSpec::ShortestEdge { shortest_edge: 0 } | SizeSpec::Number(0), _) => true,
            (SizeSpec::HeightWidth { height, width }, _) if height == 0 || width == 0 => true,
            (_, SizeSpec::HeightWidth { height, width }) if height == 0 || width == 0 => true,
            (_, SizeSpec::Number(0) | SizeSpec::ShortestEdge { shortest_edge: 0 }) => true,
            _ => false,
        };
        if zero {
            return Err("size and crop_size must be positive".into());
        }
        if self.image_std.iter().any(|s| !s.is_finite() || *s == 0.0)
            || self.image_mean.iter().any(|m| !m.is_finite())
        {
            return Err("image_mean must be finite and image_std finite and non-zero".into());
        }
        Ok(())
    }

    /// The (height, width) of the preprocessed image.
    pub fn output_size(&self) -> (u32, u32) {
        if self.do_center_crop {
            match self.crop_size {
                SizeSpec::HeightWidth { height, width } => (height, width),
                SizeSpec::ShortestEdge { shortest_edge: n } | SizeSpec::Number(n) => (n, n),
            }
        } else {
            match self.size {
                SizeSpec::HeightWidth { height, width } => (height, width),
                SizeSpec::ShortestEdge { shortest_edge: n } | SizeSpec::Number(n) => (n, n),
            }
        }
    }
}

/// PIL's `Image.alpha_composite(white, image).convert("RGB")` for one pixel.
#[inline]
fn over_white(r: u8, g: u8, b: u8, a: u8) -> [u8; 3] {
    if a == 0 {
        return [255, 255, 255];
    }
    const PREC: u32 = 7;
    let (sa, da) = (u32::from(a), 255u32);
    let blend = da * (255 - sa);
    let outa255 = sa * 255 + blend;
    let coef1 = sa * 255 * 255 * (1 << PREC) / outa255;
    let coef2 = 255 * (1 << PREC) - coef1;
    let div255 = |v: u32| ((v >> 8) + v) >> 8;
    let ch = |s: u8| {
        let tmp = u32::from(s) * coef1 + 255 * coef2;
        (div255(tmp + (0x80 << PREC)) >> PREC) as u8
    };
    [ch(r), ch(g), ch(b)]
}

/// [`to_rgb8`] of an owned image, without a copy when it is RGB already (a decoded JPEG).
pub fn into_rgb8(img: DynamicImage) -> RgbImage {
    match img {
        DynamicImage::ImageRgb8(rgb) => rgb,
        other => to_rgb8(&other),
    }
}

/// The RGB image the reference works on (see the module docs for alpha and 16-bit inputs).
pub fn to_rgb8(img: &DynamicImage) -> RgbImage {
    let (w, h) = (img.width(), img.height());
    let hi = |v: u16| (v >> 8) as u8;
    let mut out = Vec::with_capacity(w as usize * h as usize * 3);
    match img {
        DynamicImage::ImageRgb8(i) => return i.clone(),
        DynamicImage::ImageLuma8(i) => i.as_raw().iter().for_each(|&l| out.extend([l, l, l])),
        DynamicImage::ImageLumaA8(i) => i
            .as_raw()
            .chunks_exact(2)
            .for_each(|p| out.extend(over_white(p[0], p[0], p[0], p[1]))),
        DynamicImage::ImageRgba8(i) => i
            .as_raw()
            .chunks_exact(4)
            .for_each(|p| out.extend(over_white(p[0], p[1], p[2], p[3]))),
        DynamicImage::ImageRgb16(i) => out.extend(i.as_raw().iter().map(|&v| hi(v))),
        DynamicImage::ImageLuma16(i) => i.as_raw().iter().for_each(|&v| out.extend([hi(v); 3])),
        DynamicImage::ImageLumaA16(i) => i
            .as_raw()
            .chunks_exact(2)
            .for_each(|p| out.extend(over_white(hi(p[0]), hi(p[0]), hi(p[0]), hi(p[1])))),
        DynamicImage::ImageRgba16(i) => i
            .as_raw()
            .chunks_exact(4)
            .for_each(|p| out.extend(over_white(hi(p[0]), hi(p[1]), hi(p[2]), hi(p[3])))),
        other => {
            let rgba = other.to_rgba8();
            rgba.as_raw()
                .chunks_exact(4)
                .for_each(|p| out.extend(over_white(p[0], p[1], p[2], p[3])));
        }
    }
    RgbImage::from_raw(w, h, out).expect("buffer size")
}

/// The most pixels an image may have (8192 x 8192; Matterport panoramas are 4096 x 2048 and
/// their skybox faces 2048 x 2048): decoding costs 3 bytes a pixel and more.
pub const MAX_PIXELS: u64 = 8192 * 8192;

/// The largest image file read, bytes.
pub const MAX_IMAGE_FILE: u64 = 256 << 20;

/// Decode an image file and apply its EXIF orientation.
///
/// JPEGs are decoded by libjpeg-turbo's code (the `mozjpeg` crate, C, built from source), the
/// decoder PIL uses, so that pixels match the reference exactly; a truncated JPEG is an error
/// (PIL refuses it too) rather than a grey-filled image. JPEGs it cannot turn into RGB (CMYK)
/// and all other formats go through the `image` crate.
pub fn load_image(path: impl AsRef<Path>) -> Result<DynamicImage> {
    let path = path.as_ref();
    let bytes = read_image_file(path).map_err(|reason| ModelError::Image {
        path: path.to_path_buf(),
        reason,
    })?;
    decode_image(path, &bytes)
}

/// Refuses images of more than [`MAX_PIXELS`].
fn check_pixels(w: u32, h: u32) -> std::result::Result<(), String> {
    if u64::from(w) * u64::from(h) > MAX_PIXELS {
        return Err(format!(
            "image is {w}x{h}, over the {} megapixel limit",
            MAX_PIXELS / 1_000_000
        ));
    }
    Ok(())
}

/// Reads an image file: a regular file (a FIFO or a device would block or never end) of at
/// most [`MAX_IMAGE_FILE`] bytes. The error is the reason, for the caller to attach the path.
pub fn read_image_file(path: &Path) -> std::result::Result<Vec<u8>, String> {
    read_bounded(path, MAX_IMAGE_FILE).map_err(|e| match e {
        BoundedReadError::NotRegular => "not a regular file".into(),
        BoundedReadError::TooLarge { bytes } => format!(
            "{bytes} bytes, over the {} MiB limit of an image file",
            MAX_IMAGE_FILE >> 20
        ),
        BoundedReadError::Io(e) => format!("cannot read: {e}"),
    })
}

/// [`load_image`] on bytes already read (`path` names them in errors): the indexer reads
/// each file once, to hash and to decode it.
pub fn decode_image(path: &Path, bytes: &[u8]) -> Result<DynamicImage> {
    let err = |reason: String| ModelError::Image {
        path: path.to_path_buf(),
        reason,
    };
    if bytes.is_empty() {
        return Err(err("empty file (0 bytes)".into()));
    }
    let format = image::guess_format(bytes)
        .map_err(|_| err("not an image in a supported format (PNG or JPEG)".into()))?;
    // The header says how big the image is; a small file can declare a huge one (a
    // decompression bomb), so refuse before decoding what would not fit. A header this
    // reader cannot parse is left to the decoder, which says what is wrong (and libjpeg's
    // path checks the size again before allocating).
    if let Ok((w, h)) =
        ImageReader::with_format(std::io::Cursor::new(bytes), format).into_dimensions()
    {
        check_pixels(w, h).map_err(err)?;
    }
    let mut img = if format == image::ImageFormat::Jpeg {
        match decode_jpeg(bytes) {
            Ok(img) => img,
            Err(JpegError::Truncated) => return Err(err("truncated JPEG data".into())),
            Err(JpegError::Other(reason)) => {
                // e.g. CMYK, which libjpeg does not convert to RGB
                DynamicImage::from_decoder(
                    jpeg_decoder(bytes).map_err(|_| err(format!("cannot decode: {reason}")))?,
                )
                .map_err(|_| err(format!("cannot decode: {reason}")))?
            }
        }
    } else {
        let reader = ImageReader::with_format(std::io::Cursor::new(bytes), format);
        let decoder = reader
            .into_decoder()
            .map_err(|e| err(format!("cannot decode: {e}")))?;
        decode_oriented(decoder).map_err(|e| err(format!("cannot decode: {e}")))?
    };
    if format == image::ImageFormat::Jpeg {
        let orientation = jpeg_decoder(bytes)
            .ok()
            .and_then(|mut d| d.orientation().ok())
            .unwrap_or(image::metadata::Orientation::NoTransforms);
        img.apply_orientation(orientation);
    }
    if img.width() == 0 || img.height() == 0 {
        return Err(err("image has no pixels".into()));
    }
    Ok(img)
}

fn jpeg_decoder(
    bytes: &[u8],
) -> image::ImageResult<image::codecs::jpeg::JpegDecoder<std::io::Cursor<&[u8]>>> {
    image::codecs::jpeg::JpegDecoder::new(std::io::Cursor::new(bytes))
}

fn decode_oriented(mut decoder: impl ImageDecoder) -> image::ImageResult<DynamicImage> {
    let orientation = decoder
        .orientation()
        .unwrap_or(image::metadata::Orientation::NoTransforms);
    let mut img = DynamicImage::from_decoder(decoder)?;
    img.apply_orientation(orientation);
    Ok(img)
}

enum JpegError {
    Truncated,
    Other(String),
}

/// libjpeg's fatal errors unwind (through C compiled with -fexceptions) to `catch_unwind`.
unsafe extern "C-unwind" fn jpeg_error_exit(cinfo: &mut mozjpeg_sys::jpeg_common_struct) {
    // SAFETY: libjpeg calls this with its valid error manager installed.
    let code = unsafe { cinfo.err.as_ref() }.map_or(-1, |e| e.msg_code);
    std::panic::resume_unwind(Box::new(format!("libjpeg error {code}")));
}

/// Warnings are ignored, as PIL does, except running out of data.
unsafe extern "C-unwind" fn jpeg_emit_message(
    cinfo: &mut mozjpeg_sys::jpeg_common_struct,
    level: std::os::raw::c_int,
) {
    // SAFETY: as above.
    let code = unsafe { cinfo.err.as_ref() }.map_or(-1, |e| e.msg_code);
    if level < 0 && code == mozjpeg_sys::JWRN_JPEG_EOF as std::os::raw::c_int {
        std::panic::resume_unwind(Box::new(JPEG_TRUNCATED.to_string()));
    }
}

const JPEG_TRUNCATED: &str = "truncated";

fn decode_jpeg(bytes: &[u8]) -> std::result::Result<DynamicImage, JpegError> {
    let run = std::panic::catch_unwind(|| -> std::io::Result<RgbImage> {
        // SAFETY: a zeroed jpeg_error_mgr is what jpeg_std_error expects to fill in.
        let mut mgr: mozjpeg_sys::jpeg_error_mgr = unsafe { std::mem::zeroed() };
        unsafe { mozjpeg_sys::jpeg_std_error(&mut mgr) };
        mgr.error_exit = Some(jpeg_error_exit);
        mgr.emit_message = Some(jpeg_emit_message);
        let d = mozjpeg::Decompress::with_err(mgr).from_mem(bytes)?;
        check_pixels(d.width() as u32, d.height() as u32).map_err(std::io::Error::other)?;
        let mut started = d.rgb()?;
        let (w, h) = (started.width() as u32, started.height() as u32);
        let data = started.read_scanlines::<u8>()?;
        started.finish()?;
        RgbImage::from_raw(w, h, data).ok_or_else(|| std::io::Error::other("short pixel buffer"))
    });
    match run {
        Ok(Ok(img)) => Ok(DynamicImage::ImageRgb8(img)),
        Ok(Err(e)) => Err(JpegError::Other(e.to_string())),
        Err(panic) => {
            let msg = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "libjpeg failed".into());
            if msg == JPEG_TRUNCATED {
                Err(JpegError::Truncated)
            } else {
                Err(JpegError::Other(msg))
            }
        }
    }
}

/// A band of whole columns of a decoded JPEG: columns `x0..x0 + pixels.width()` of an image
/// `full_width` wide, every row.
pub struct Columns {
    /// The band's pixels.
    pub pixels: RgbImage,
    /// Its first column in the whole image.
    pub x0: u32,
    /// The whole image's width.
    pub full_width: u32,
}

/// The columns `want(width, height)` of a JPEG (clamped to the image), decoded by libjpeg-turbo with the
/// settings of [`decode_image`] and bit-identical to those columns of its output, or None
/// where only the whole decode will do: not a JPEG that libjpeg turns into RGB, an EXIF
/// orientation other than none, over [`MAX_PIXELS`], or any error or warning (the whole
/// decode then says what is wrong, as before).
///
/// Why: CLIP's centre crop of a 2:1 panorama reads about half of its columns, and inverse DCT,
/// chroma upsampling and colour conversion are most of a decode (the entropy decoding of the
/// other columns still runs). libjpeg-turbo's `jpeg_crop_scanline` starts a band on an iMCU
/// boundary and upsamples chroma at the band's edges as at the image's edges, and block
/// smoothing (progressive files) reads two blocks to each side; so the band is widened by three
/// iMCUs each side, whose pixels may differ from a whole decode's, and only `want` is used.
pub fn decode_jpeg_columns(
    bytes: &[u8],
    want: impl FnOnce(u32, u32) -> Range<u32>,
) -> Option<Columns> {
    if image::guess_format(bytes).ok()? != image::ImageFormat::Jpeg {
        return None;
    }
    let orientation = jpeg_decoder(bytes).ok()?.orientation().ok()?;
    if orientation != image::metadata::Orientation::NoTransforms {
        return None;
    }
    // `want` only computes a range: nothing of it is seen half-updated after an unwind.
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        decode_jpeg_band(bytes, want)
    }))
    .ok()
    .flatten()
}

/// libjpeg's decompressor and its error manager, destroyed on drop (also when libjpeg's error
/// unwinds through it). Boxed: `cinfo` points at `err`.
struct JpegReader {
    cinfo: mozjpeg_sys::jpeg_decompress_struct,
    err: mozjpeg_sys::jpeg_error_mgr,
}

impl Drop for JpegReader {
    fn drop(&mut self) {
        // SAFETY: created by jpeg_create_decompress in decode_jpeg_band.
        unsafe { mozjpeg_sys::jpeg_destroy_decompress(&mut self.cinfo) };
    }
}

fn decode_jpeg_band(bytes: &[u8], want: impl FnOnce(u32, u32) -> Range<u32>) -> Option<Columns> {
    use mozjpeg_sys as j;
    // SAFETY: zeroed structs are what jpeg_std_error and jpeg_create_decompress fill in; the
    // box keeps `err` where `cinfo.common.err` points; `bytes` outlives the reader.
    let mut r: Box<JpegReader> = Box::new(unsafe { std::mem::zeroed() });
    unsafe { j::jpeg_std_error(&mut r.err) };
    r.err.error_exit = Some(jpeg_error_exit);
    r.err.emit_message = Some(jpeg_emit_message);
    r.cinfo.common.err = &mut r.err;
    unsafe {
        j::jpeg_create_decompress(&mut r.cinfo);
        j::jpeg_mem_src(
            &mut r.cinfo,
            bytes.as_ptr(),
            bytes.len() as std::os::raw::c_ulong,
        );
        if j::jpeg_read_header(&mut r.cinfo, 1) != 1 {
            return None;
        }
    }
    let (width, height) = (r.cinfo.image_width, r.cinfo.image_height);
    check_pixels(width, height).ok()?;
    let want = want(width, height);
    let (start, end) = (want.start.min(width), want.end.min(width));
    if start >= end {
        return None;
    }
    r.cinfo.out_color_space = j::J_COLOR_SPACE::JCS_RGB;
    // SAFETY: a header was read; the error manager unwinds on failure.
    if unsafe { j::jpeg_start_decompress(&mut r.cinfo) } == 0 || r.cinfo.output_components != 3 {
        return None;
    }
    let imcu = 8 * r.cinfo.max_h_samp_factor.max(1) as u32;
    let first = start.saturating_sub(3 * imcu);
    let (mut x0, mut band) = (first, (end + 3 * imcu).min(width) - first);
    // SAFETY: decompression started and no scanline read; libjpeg moves x0 down to an iMCU
    // boundary and widens `band` to keep its right edge.
    unsafe { j::jpeg_crop_scanline(&mut r.cinfo, &mut x0, &mut band) };
    let stride = band as usize * 3;
    let mut pixels = vec![0u8; stride * height as usize];
    for row in pixels.chunks_exact_mut(stride) {
        let mut ptr = row.as_mut_ptr();
        // SAFETY: `row` holds one scanline of the cropped output width.
        if unsafe { j::jpeg_read_scanlines(&mut r.cinfo, &mut ptr, 1) } != 1 {
            return None;
        }
    }
    // SAFETY: every scanline was read; finishing checks the rest of the data, as decode_jpeg does.
    unsafe { j::jpeg_finish_decompress(&mut r.cinfo) };
    Some(Columns {
        pixels: RgbImage::from_raw(band, height, pixels)?,
        x0,
        full_width: width,
    })
}

/// CLIPImageProcessor as a function from an image to `pixel_values` (CHW, f32).
#[derive(Debug, Clone)]
pub struct Preprocessor {
    config: PreprocessorConfig,
    filter: Filter,
    mean: [f32; 3],
    std: [f32; 3],
}

impl Preprocessor {
    /// Build from a (validated) config.
    pub fn from_config(config: &PreprocessorConfig) -> Self {
        let filter = Filter::from_pil(config.resample).unwrap_or(Filter::Bicubic);
        Self {
            config: config.clone(),
            filter,
            mean: config.image_mean.map(|m| m as f32),
            std: config.image_std.map(|s| s as f32),
        }
    }

    /// The settings.
    pub fn config(&self) -> &PreprocessorConfig {
        &self.config
    }

    /// (height, width) of the output.
    pub fn output_size(&self) -> (u32, u32) {
        self.config.output_size()
    }

    /// Number of f32 values of one image's pixel_values (`3 * H * W`).
    pub fn output_len(&self) -> usize {
        let (h, w) = self.output_size();
        3 * h as usize * w as usize
    }

    /// The size transformers resizes an image of this size to: (width, height).
    pub fn resized_size(&self, width: u32, height: u32) -> (u32, u32) {
        match self.config.size {
            SizeSpec::HeightWidth {
                height: h,
                width: w,
            } => (w, h),
            SizeSpec::ShortestEdge { shortest_edge: s } | SizeSpec::Number(s) => {
                let (short, long) = if width <= height {
                    (width, height)
                } else {
                    (height, width)
                };
                // Python: int(size * long / short), true division in f64, truncated.
                let new_long = (f64::from(s) * f64::from(long) / f64::from(short)) as u32;
                if width <= height {
                    (s, new_long)
                } else {
                    (new_long, s)
                }
            }
        }
    }

    /// The resized and centre-cropped RGB image (before rescale and normalisation).
    pub fn resize_and_crop(&self, img: &DynamicImage) -> RgbImage {
        match img {
            DynamicImage::ImageRgb8(rgb) => self.resize_and_crop_rgb8(rgb),
            other => self.resize_and_crop_rgb8(&to_rgb8(other)),
        }
    }

    /// [`Self::resize_and_crop`] of an RGB image. Only the pixels that the crop keeps are
    /// resized: the same bytes as resizing all and cropping, at about half the work for a 2:1
    /// panorama.
    pub fn resize_and_crop_rgb8(&self, rgb: &RgbImage) -> RgbImage {
        let (size, window) = self.plan(rgb.width(), rgb.height());
        let inside = if self.config.do_resize {
            resize_region_rgb8(rgb, size.0, size.1, self.filter, window.inside)
        } else {
            crop_rgb8(rgb, window.inside)
        };
        window.pad(inside)
    }

    /// The columns of a `width` x `height` image that [`Self::resize_and_crop_rgb8`] reads:
    /// what [`decode_jpeg_columns`] needs to decode.
    pub fn source_columns(&self, width: u32, height: u32) -> Range<u32> {
        let ((w, _), window) = self.plan(width, height);
        let cols = window.inside.x..window.inside.x + window.inside.width;
        // Without `do_resize`, `w` is `width`: the columns read are the crop's own.
        source_columns(width, w, self.filter, cols)
    }

    /// [`Self::resize_and_crop_rgb8`] of the image that `band` is a band of: the same bytes,
    /// provided it holds the columns of [`Self::source_columns`] (panics otherwise).
    pub fn resize_and_crop_columns(&self, band: &Columns) -> RgbImage {
        let (size, window) = self.plan(band.full_width, band.pixels.height());
        let inside = resize_region_of_band(
            &band.pixels,
            band.x0,
            band.full_width,
            size,
            self.filter,
            window.inside,
        );
        window.pad(inside)
    }

    /// The resized size of a `width` x `height` image (its own size without `do_resize`) and
    /// where the centre crop falls on it.
    fn plan(&self, width: u32, height: u32) -> ((u32, u32), CropWindow) {
        let (w, h) = if self.config.do_resize {
            self.resized_size(width, height)
        } else {
            (width, height)
        };
        let (crop_w, crop_h) = if self.config.do_center_crop {
            let (ch, cw) = self.output_size();
            (cw, ch)
        } else {
            (w, h)
        };
        ((w, h), CropWindow::centred(w, h, crop_w, crop_h))
    }

    /// `pixel_values` of one image: `[3, H, W]` row-major.
    pub fn pixel_values(&self, img: &DynamicImage) -> Vec<f32> {
        let mut out = vec![0f32; self.output_len()];
        self.pixel_values_into(img, &mut out);
        out
    }

    /// Write `pixel_values` of one image into `out` (length [`Self::output_len`]), e.g. one
    /// slot of a batch buffer.
    pub fn pixel_values_into(&self, img: &DynamicImage, out: &mut [f32]) {
        let rgb = self.resize_and_crop(img);
        self.normalize_into(&rgb, out);
    }

    /// Rescale and normalise an RGB image of the output size into `out` (CHW).
    pub fn normalize_into(&self, rgb: &RgbImage, out: &mut [f32]) {
        let plane = rgb.width() as usize * rgb.height() as usize;
        assert_eq!(
            out.len(),
            3 * plane,
            "pixel_values buffer of the wrong size"
        );
        let mut lut = [[0f32; 256]; 3];
        for (c, table) in lut.iter_mut().enumerate() {
            for (v, slot) in table.iter_mut().enumerate() {
                let mut x = if self.config.do_rescale {
                    (v as f64 * self.config.rescale_factor) as f32
                } else {
                    v as f32
                };
                if self.config.do_normalize {
                    x = (x - self.mean[c]) / self.std[c];
                }
                *slot = x;
            }
        }
        let (r, rest) = out.split_at_mut(plane);
        let (g, b) = rest.split_at_mut(plane);
        for (i, p) in rgb.as_raw().chunks_exact(3).enumerate() {
            r[i] = lut[0][p[0] as usize];
            g[i] = lut[1][p[1] as usize];
            b[i] = lut[2][p[2] as usize];
        }
    }

    /// Load a file (EXIF orientation applied) and preprocess it.
    pub fn load(&self, path: impl AsRef<Path>) -> Result<Vec<f32>> {
        Ok(self.pixel_values(&load_image(path)?))
    }
}

/// transformers' `center_crop`: offsets `(size - crop) // 2`, zero padding (centred, the extra
/// pixel after) on a side shorter than the crop.
pub fn center_crop(src: &RgbImage, crop_w: u32, crop_h: u32) -> RgbImage {
    let window = CropWindow::centred(src.width(), src.height(), crop_w, crop_h);
    window.pad(crop_rgb8(src, window.inside))
}

/// Where a centre crop falls on an image.
struct CropWindow {
    /// The crop's top-left corner in the image (negative: that side is padded).
    offset: (i64, i64),
    /// The crop's size.
    size: (u32, u32),
    /// The part of the crop inside the image.
    inside: Region,
}

impl CropWindow {
    fn centred(w: u32, h: u32, crop_w: u32, crop_h: u32) -> Self {
        let offset = |size: u32, crop: u32| -> i64 {
            let (size, crop) = (i64::from(size), i64::from(crop));
            if size >= crop {
                (size - crop).div_euclid(2)
            } else {
                -(crop - size + 1) / 2 // -ceil((crop - size) / 2)
            }
        };
        let (ox, oy) = (offset(w, crop_w), offset(h, crop_h));
        // The crop's span [o, o + crop) clipped to the image's [0, size).
        let clip = |o: i64, crop: u32, size: u32| -> (u32, u32) {
            let start = o.max(0);
            let end = (o + i64::from(crop)).min(i64::from(size));
            (start as u32, (end - start).max(0) as u32)
        };
        let ((x, width), (y, height)) = (clip(ox, crop_w, w), clip(oy, crop_h, h));
        Self {
            offset: (ox, oy),
            size: (crop_w, crop_h),
            inside: Region {
                x,
                y,
                width,
                height,
            },
        }
    }

    /// The crop, given the pixels of [`Self::inside`]: those pixels framed by zeros.
    fn pad(&self, inside: RgbImage) -> RgbImage {
        if inside.dimensions() == self.size {
            return inside;
        }
        let mut out = RgbImage::new(self.size.0, self.size.1);
        let dx = (i64::from(self.inside.x) - self.offset.0) as u32;
        let dy = (i64::from(self.inside.y) - self.offset.1) as u32;
        image::imageops::replace(&mut out, &inside, i64::from(dx), i64::from(dy));
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A real JPEG whose frame header is patched to declare `w x h` (JPEG headers carry no
    /// checksum): a decompression bomb of a few hundred bytes.
    fn jpeg_declaring(w: u16, h: u16) -> Vec<u8> {
        let mut out = std::io::Cursor::new(Vec::new());
        image::RgbImage::from_pixel(8, 8, image::Rgb([200, 30, 30]))
            .write_to(&mut out, image::ImageFormat::Jpeg)
            .unwrap();
        let mut bytes = out.into_inner();
        let sof = bytes
            .windows(2)
            .position(|m| m == [0xFF, 0xC0])
            .expect("a baseline frame header");
        bytes[sof + 5..sof + 7].copy_from_slice(&h.to_be_bytes());
        bytes[sof + 7..sof + 9].copy_from_slice(&w.to_be_bytes());
        bytes
    }

    /// A JPEG of `w x h` pixels of noise over gradients (chroma that changes from pixel to
    /// pixel, so that upsampling at a band's edge shows), `sampling` its chroma's pixel sizes
    /// (None: grey), baseline or progressive.
    fn test_jpeg(
        w: u32,
        h: u32,
        sampling: Option<(u8, u8)>,
        progressive: bool,
        seed: u32,
    ) -> Vec<u8> {
        let mut state = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
        let mut noise = move || {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (state >> 24) as i32 - 128
        };
        let space = match sampling {
            Some(_) => mozjpeg::ColorSpace::JCS_RGB,
            None => mozjpeg::ColorSpace::JCS_GRAYSCALE,
        };
        let mut pixels = Vec::new();
        for y in 0..h as i32 {
            for x in 0..w as i32 {
                let channels = if sampling.is_some() { 3 } else { 1 };
                for c in 0..channels {
                    let v = (x * (3 + c) + y * (5 - c)) % 256 + noise() / 2;
                    pixels.push(v.clamp(0, 255) as u8);
                }
            }
        }
        let mut c = mozjpeg::Compress::new(space);
        c.set_fastest_defaults();
        c.set_size(w as usize, h as usize);
        c.set_quality(85.0);
        if let Some(px) = sampling {
            c.set_chroma_sampling_pixel_sizes(px, px);
        }
        if progressive {
            c.set_progressive_mode();
        }
        let mut started = c.start_compress(Vec::new()).unwrap();
        started.write_scanlines(&pixels).unwrap();
        started.finish().unwrap()
    }

    #[test]
    fn band_decodes_are_the_columns_of_the_whole_decode() {
        let mut seed = 7u32;
        let mut next = move |n: u32| {
            seed = seed.wrapping_mul(1_103_515_245).wrapping_add(12_345);
            (seed >> 8) % n
        };
        let samplings = [None, Some((1, 1)), Some((2, 1)), Some((2, 2)), Some((1, 2))];
        let mut banded = 0;
        for case in 0..120u32 {
            let (w, h) = (1 + next(400), 1 + next(120));
            let sampling = samplings[case as usize % samplings.len()];
            let progressive = case % 3 == 0;
            let bytes = test_jpeg(w, h, sampling, progressive, case);
            let what = format!("case {case}: {w}x{h} {sampling:?} progressive {progressive}");
            let whole = into_rgb8(decode_image(Path::new("t.jpg"), &bytes).unwrap());
            let start = next(w);
            let end = start + 1 + next(w - start);
            let band = decode_jpeg_columns(&bytes, |bw, bh| {
                assert_eq!((bw, bh), (w, h), "{what}");
                start..end
            })
            .unwrap_or_else(|| panic!("{what}: no band"));
            assert_eq!((band.full_width, band.pixels.height()), (w, h), "{what}");
            assert!(
                band.x0 <= start && end <= band.x0 + band.pixels.width(),
                "{what}"
            );
            banded += usize::from(band.pixels.width() < w);
            for y in 0..h {
                for x in start..end {
                    assert_eq!(
                        band.pixels.get_pixel(x - band.x0, y),
                        whole.get_pixel(x, y),
                        "{what}: pixel ({x}, {y}) of columns {start}..{end}"
                    );
                }
            }
        }
        assert!(banded > 60, "only {banded} cases decoded fewer columns");
    }

    #[test]
    fn band_decodes_decline_what_the_whole_decode_must_report() {
        let good = test_jpeg(64, 32, Some((2, 2)), false, 1);
        let all = |w: u32, _: u32| 0..w;
        assert!(decode_jpeg_columns(&good, all).is_some());
        assert!(
            decode_jpeg_columns(&good[..good.len() / 2], all).is_none(),
            "truncated"
        );
        assert!(decode_jpeg_columns(b"not a jpeg", all).is_none());
        assert!(
            decode_jpeg_columns(&jpeg_declaring(65500, 65500), all).is_none(),
            "a bomb"
        );
        let rotated = std::fs::read(
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("tests/fixtures/tiny-clip-golden/images/exif_rotated.jpg"),
        )
        .unwrap();
        assert!(
            decode_jpeg_columns(&rotated, all).is_none(),
            "EXIF orientation 6"
        );
    }

    #[test]
    fn resizing_a_band_matches_resizing_the_whole_image() {
        let img = noise_image(301, 97, 5);
        let hw = |height, width| SizeSpec::HeightWidth { height, width };
        let cases = [
            (
                SizeSpec::ShortestEdge { shortest_edge: 24 },
                hw(24, 24),
                true,
            ),
            (
                SizeSpec::ShortestEdge { shortest_edge: 150 },
                hw(40, 60),
                true,
            ),
            (hw(20, 30), hw(24, 16), true),
            (hw(97, 301), hw(30, 100), false),
        ];
        for (size, crop_size, do_resize) in cases {
            let config = PreprocessorConfig {
                size,
                crop_size,
                do_resize,
                ..PreprocessorConfig::default()
            };
            let p = Preprocessor::from_config(&config);
            let cols = p.source_columns(img.width(), img.height());
            let x0 = cols.start.saturating_sub(3);
            let x1 = (cols.end + 5).min(img.width());
            let band = Columns {
                pixels: crop_rgb8(
                    &img,
                    Region {
                        x: x0,
                        y: 0,
                        width: x1 - x0,
                        height: img.height(),
                    },
                ),
                x0,
                full_width: img.width(),
            };
            assert_eq!(
                p.resize_and_crop_columns(&band),
                p.resize_and_crop_rgb8(&img),
                "{config:?}"
            );
        }
    }

    #[test]
    fn images_declaring_too_many_pixels_are_refused_before_decoding() {
        let bomb = jpeg_declaring(65500, 65500);
        assert!(bomb.len() < 1024);
        let started = std::time::Instant::now();
        let e = decode_image(Path::new("bomb.jpg"), &bomb)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("65500x65500") && e.contains("megapixel limit"),
            "{e}"
        );
        // Refused from the header: no 12 GB buffer, no minutes of decoding.
        assert!(started.elapsed() < std::time::Duration::from_secs(5));
        // An image within the limit still decodes.
        let ok = jpeg_declaring(8, 8);
        assert_eq!(decode_image(Path::new("ok.jpg"), &ok).unwrap().width(), 8);
    }

    #[test]
    fn only_regular_files_of_a_bounded_size_are_read_as_images() {
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("pano.jpg");
        let made = std::process::Command::new("mkfifo").arg(&fifo).status();
        if made.is_ok_and(|s| s.success()) {
            // Reading a FIFO nobody writes to would block forever.
            assert_eq!(read_image_file(&fifo).unwrap_err(), "not a regular file");
        }
        assert_eq!(
            read_image_file(Path::new("/dev/zero")).unwrap_err(),
            "not a regular file"
        );
        assert!(read_image_file(dir.path()).is_err());
    }

    #[test]
    fn resized_size_follows_transformers() {
        let p = Preprocessor::from_config(&PreprocessorConfig::default());
        assert_eq!(p.resized_size(320, 240), (298, 224));
        assert_eq!(p.resized_size(180, 300), (224, 373));
        assert_eq!(p.resized_size(512, 256), (448, 224));
        assert_eq!(p.resized_size(224, 224), (224, 224));
        assert_eq!(p.resized_size(100, 80), (280, 224));
    }

    #[test]
    fn crop_offsets_and_padding() {
        let mut img = RgbImage::new(5, 3);
        for (x, y, p) in img.enumerate_pixels_mut() {
            *p = image::Rgb([x as u8 + 1, y as u8 + 1, 9]);
        }
        let c = center_crop(&img, 2, 2);
        assert_eq!(c.get_pixel(0, 0).0, [2, 1, 9]); // (5-2)//2 = 1, (3-2)//2 = 0
        let p = center_crop(&img, 8, 6); // pads ceil(3/2)=2 left, ceil(3/2)=2 top
        assert_eq!(p.get_pixel(1, 1).0, [0, 0, 0]);
        assert_eq!(p.get_pixel(2, 2).0, [1, 1, 9]);
        assert_eq!(p.get_pixel(6, 4).0, [5, 3, 9]);
        assert_eq!(p.get_pixel(7, 5).0, [0, 0, 0]);
    }

    /// A `width` x `height` image of pseudo-random pixels (an LCG from `seed`).
    fn noise_image(width: u32, height: u32, mut seed: u32) -> RgbImage {
        RgbImage::from_fn(width, height, |_, _| {
            seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            image::Rgb([(seed >> 24) as u8, (seed >> 16) as u8, (seed >> 8) as u8])
        })
    }

    #[test]
    fn resizing_only_the_crop_matches_resizing_all_then_cropping() {
        let img = noise_image(90, 41, 11);
        let hw = |height, width| SizeSpec::HeightWidth { height, width };
        // (size, crop_size): crop inside the resized image, crop larger on one side and on
        // both (zero padding), no resize, no crop.
        let cases = [
            (
                SizeSpec::ShortestEdge { shortest_edge: 24 },
                hw(24, 24),
                true,
                true,
            ),
            (hw(20, 30), hw(24, 16), true, true),
            (hw(10, 12), hw(15, 17), true, true),
            (hw(41, 90), hw(30, 100), false, true),
            (hw(33, 50), hw(33, 50), true, false),
        ];
        for (size, crop_size, do_resize, do_center_crop) in cases {
            let config = PreprocessorConfig {
                size,
                crop_size,
                do_resize,
                do_center_crop,
                ..PreprocessorConfig::default()
            };
            let p = Preprocessor::from_config(&config);
            let mut want = img.clone();
            if do_resize {
                let (w, h) = p.resized_size(img.width(), img.height());
                want = resize_rgb8(&img, w, h, Filter::Bicubic);
            }
            if do_center_crop {
                let (ch, cw) = p.output_size();
                want = center_crop(&want, cw, ch);
            }
            assert_eq!(p.resize_and_crop_rgb8(&img), want, "{config:?}");
        }
    }

    #[test]
    fn alpha_over_white() {
        assert_eq!(over_white(0, 0, 0, 0), [255, 255, 255]);
        assert_eq!(over_white(10, 20, 30, 255), [10, 20, 30]);
        assert_eq!(over_white(0, 0, 0, 128), [127, 127, 127]);
    }

    #[test]
    fn config_defaults_are_openai_clip() {
        let c = PreprocessorConfig::default();
        assert_eq!(c.output_size(), (224, 224));
        assert_eq!(c.resample, 3);
        let old: PreprocessorConfig =
            serde_json::from_str(r#"{"size": 224, "crop_size": 224}"#).unwrap();
        assert_eq!(old.output_size(), (224, 224));
        let bad: PreprocessorConfig = serde_json::from_str(r#"{"resample": 0}"#).unwrap();
        assert!(bad.validate().is_err());
    }
}
