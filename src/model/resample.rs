//! PIL's convolution resampling of 8-bit RGB images (libImaging/Resample.c), bit for bit:
//! the filter functions, the fixed-point coefficients and the two separable passes, each
//! rounded to u8, in the order Pillow 13 chooses.
//!
//! [`resize_region_rgb8`] computes only a rectangle of the resized image. Every output pixel
//! depends only on its own coefficients and on the input pixels under them, so the rectangle
//! is exactly that crop of the full resize; CLIP's resize-then-centre-crop of a panorama needs
//! half of the resized pixels, and half the work.

use std::borrow::Cow;
use std::ops::Range;

use image::RgbImage;

/// PIL's resampling filters (the convolution ones).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Filter {
    /// PIL.Image.BOX (4).
    Box,
    /// PIL.Image.BILINEAR (2).
    Bilinear,
    /// PIL.Image.HAMMING (5).
    Hamming,
    /// PIL.Image.BICUBIC (3), a = -0.5.
    Bicubic,
    /// PIL.Image.LANCZOS (1), a = 3.
    Lanczos,
}

impl Filter {
    /// From PIL's resample number.
    pub fn from_pil(n: u32) -> std::result::Result<Self, String> {
        Ok(match n {
            1 => Self::Lanczos,
            2 => Self::Bilinear,
            3 => Self::Bicubic,
            4 => Self::Box,
            5 => Self::Hamming,
            0 => {
                return Err(
                    "resample 0 (nearest) is not supported; use 3 (bicubic) as CLIP does".into(),
                );
            }
            n => return Err(format!("unknown PIL resample filter {n}")),
        })
    }

    fn support(self) -> f64 {
        match self {
            Self::Box => 0.5,
            Self::Bilinear | Self::Hamming => 1.0,
            Self::Bicubic => 2.0,
            Self::Lanczos => 3.0,
        }
    }

    /// PIL's filter functions (libImaging/Resample.c).
    fn eval(self, x: f64) -> f64 {
        fn sinc(x: f64) -> f64 {
            if x == 0.0 {
                1.0
            } else {
                let x = x * std::f64::consts::PI;
                x.sin() / x
            }
        }
        match self {
            Self::Box => {
                if x > -0.5 && x <= 0.5 {
                    1.0
                } else {
                    0.0
                }
            }
            Self::Bilinear => {
                let x = x.abs();
                if x < 1.0 { 1.0 - x } else { 0.0 }
            }
            Self::Hamming => {
                let x = x.abs();
                if x == 0.0 {
                    1.0
                } else if x >= 1.0 {
                    0.0
                } else {
                    let x = x * std::f64::consts::PI;
                    x.sin() / x * (f64::from(0.54f32) + f64::from(0.46f32) * x.cos())
                }
            }
            Self::Bicubic => {
                const A: f64 = -0.5;
                let x = x.abs();
                if x < 1.0 {
                    ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
                } else if x < 2.0 {
                    (((x - 5.0) * x + 8.0) * x - 4.0) * A
                } else {
                    0.0
                }
            }
            Self::Lanczos => {
                if (-3.0..3.0).contains(&x) {
                    sinc(x) * sinc(x / 3.0)
                } else {
                    0.0
                }
            }
        }
    }
}

/// PIL's fixed-point precision for 8-bit resampling: `32 - 8 - 2`.
const PRECISION_BITS: u32 = 22;

/// Resampling coefficients of one axis, as PIL's `precompute_coeffs` + `normalize_coeffs_8bpc`.
struct Coeffs {
    ksize: usize,
    /// Per output pixel: first input pixel and number of taps.
    bounds: Vec<(usize, usize)>,
    /// `ksize` fixed-point weights per output pixel.
    k: Vec<i32>,
}

fn precompute_coeffs(in_size: usize, out_size: usize, filter: Filter) -> Coeffs {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = filter.support() * filterscale;
    let ksize = support.ceil() as usize * 2 + 1;
    let mut bounds = Vec::with_capacity(out_size);
    let mut k = vec![0i32; out_size * ksize];
    let mut w = vec![0f64; ksize];
    for xx in 0..out_size {
        let center = (xx as f64 + 0.5) * scale;
        let ss = 1.0 / filterscale;
        // C's (int) cast truncates toward zero, as `as i64` does.
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
        let n = xmax.saturating_sub(xmin);
        let mut total = 0.0;
        for (x, wx) in w.iter_mut().enumerate().take(n) {
            *wx = filter.eval((x as f64 + xmin as f64 - center + 0.5) * ss);
            total += *wx;
        }
        for (x, wx) in w.iter().enumerate().take(n) {
            let v = if total != 0.0 { wx / total } else { *wx };
            let fixed = v * f64::from(1u32 << PRECISION_BITS);
            k[xx * ksize + x] = if v < 0.0 {
                (fixed - 0.5) as i32
            } else {
                (fixed + 0.5) as i32
            };
        }
        bounds.push((xmin, n));
    }
    Coeffs { ksize, bounds, k }
}

/// One half in that fixed point: the sums start from it, so that the shift rounds.
const HALF: i32 = 1 << (PRECISION_BITS - 1);

#[inline]
fn clip8(v: i32) -> u8 {
    (v >> PRECISION_BITS).clamp(0, 255) as u8
}

/// A rectangle of an image: columns `x..x + width`, rows `y..y + height`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Region {
    /// First column.
    pub x: u32,
    /// First row.
    pub y: u32,
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
}

impl Region {
    /// The whole of a `width` x `height` image.
    pub fn whole(width: u32, height: u32) -> Self {
        Self {
            x: 0,
            y: 0,
            width,
            height,
        }
    }

    fn columns32(&self) -> Range<u32> {
        self.x..self.x + self.width
    }

    fn columns(&self) -> Range<usize> {
        self.x as usize..(self.x + self.width) as usize
    }

    fn rows(&self) -> Range<usize> {
        self.y as usize..(self.y + self.height) as usize
    }

    fn check_inside(&self, width: u32, height: u32) {
        assert!(
            self.x + self.width <= width && self.y + self.height <= height,
            "region {self:?} outside the {width}x{height} image"
        );
    }
}

/// PIL's `Image.resize` of an 8-bit RGB image with a convolution filter: two separable passes,
/// each rounded to u8, a pass skipped when its axis keeps its size. The order is Pillow 13's:
/// vertical first when the height shrinks by more than twice what the width does, else
/// horizontal first (older Pillow always went horizontal first; the two orders differ by a
/// level here and there).
pub fn resize_rgb8(src: &RgbImage, width: u32, height: u32, filter: Filter) -> RgbImage {
    resize_region_rgb8(src, width, height, filter, Region::whole(width, height))
}

/// `region` of `resize_rgb8(src, width, height, filter)`, computing only the pixels of the
/// region (and, for the second pass, only the rows or columns of the first pass under it).
///
/// Panics if `region` is not inside `width` x `height`.
pub fn resize_region_rgb8(
    src: &RgbImage,
    width: u32,
    height: u32,
    filter: Filter,
    region: Region,
) -> RgbImage {
    resize_plane(
        &Plane::of(src),
        src.dimensions(),
        (width, height),
        filter,
        region,
    )
}

/// The columns of a `in_width`-wide image that the columns `cols` of its resize to `out_width`
/// (the whole resize, or [`resize_region_rgb8`]) read.
pub fn source_columns(
    in_width: u32,
    out_width: u32,
    filter: Filter,
    cols: Range<u32>,
) -> Range<u32> {
    if in_width == out_width || cols.is_empty() {
        return cols;
    }
    let c = precompute_coeffs(in_width as usize, out_width as usize, filter);
    let span = c.input_span(&(cols.start as usize..cols.end as usize));
    span.start as u32..span.end as u32
}

/// [`resize_region_rgb8`] of an image `full_width` wide of which only the columns
/// `x0..x0 + band.width()` are given (every row): the same pixels, since every column that
/// `region` reads ([`source_columns`]) must be in the band.
///
/// Panics if `region` is not inside `width` x `height`, or reads a column outside the band.
pub fn resize_region_of_band(
    band: &RgbImage,
    x0: u32,
    full_width: u32,
    (width, height): (u32, u32),
    filter: Filter,
    region: Region,
) -> RgbImage {
    let needed = source_columns(full_width, width, filter, region.columns32());
    assert!(
        region.width == 0 || (x0 <= needed.start && needed.end <= x0 + band.width()),
        "columns {needed:?} outside the band {x0}..{}",
        x0 + band.width()
    );
    let plane = Plane {
        pixels: Cow::Borrowed(band.as_raw()),
        x0: x0 as usize,
        y0: 0,
        width: band.width() as usize,
    };
    resize_plane(
        &plane,
        (full_width, band.height()),
        (width, height),
        filter,
        region,
    )
}

/// [`resize_region_rgb8`] of an image of `(w0, h0)` pixels to `(width, height)`, from a plane
/// holding (at least) the input pixels that the region reads.
fn resize_plane(
    whole: &Plane,
    (w0, h0): (u32, u32),
    (width, height): (u32, u32),
    filter: Filter,
    region: Region,
) -> RgbImage {
    region.check_inside(width, height);
    let (w0, h0) = (w0 as usize, h0 as usize);
    let (w1, h1) = (width as usize, height as usize);
    let (cols, rows) = (region.columns(), region.rows());
    let out = if region.width == 0 || region.height == 0 {
        Plane::empty(cols.start, rows.start, cols.len(), rows.len())
    } else {
        // Skip a pass whose axis keeps its size, as PIL does.
        let horizontal = (w1 != w0).then(|| precompute_coeffs(w0, w1, filter));
        let vertical = (h1 != h0).then(|| precompute_coeffs(h0, h1, filter));
        let (dw, dh) = (w0 as i64 - w1 as i64, h0 as i64 - h1 as i64);
        let vertical_first = dh > 0 && dh > dw * 2;
        match (&horizontal, &vertical) {
            (Some(hc), Some(vc)) if vertical_first => {
                let first = resample_vertical(whole, vc, rows.clone(), hc.input_span(&cols));
                resample_horizontal(&first, hc, cols, rows)
            }
            (Some(hc), Some(vc)) => {
                let first = resample_horizontal(whole, hc, cols.clone(), vc.input_span(&rows));
                resample_vertical(&first, vc, rows, cols)
            }
            (Some(hc), None) => resample_horizontal(whole, hc, cols, rows),
            (None, Some(vc)) => resample_vertical(whole, vc, rows, cols),
            (None, None) => whole.crop(cols, rows),
        }
    };
    out.into_image(region)
}

/// The pixels of `region` of `src`, copied.
///
/// Panics if `region` is not inside `src`.
pub fn crop_rgb8(src: &RgbImage, region: Region) -> RgbImage {
    region.check_inside(src.width(), src.height());
    Plane::of(src)
        .crop(region.columns(), region.rows())
        .into_image(region)
}

/// A rectangle of RGB pixels at (`x0`, `y0`) of a larger (virtual) image.
struct Plane<'a> {
    pixels: Cow<'a, [u8]>,
    x0: usize,
    y0: usize,
    width: usize,
}

impl<'a> Plane<'a> {
    fn of(img: &'a RgbImage) -> Self {
        Self {
            pixels: Cow::Borrowed(img.as_raw()),
            x0: 0,
            y0: 0,
            width: img.width() as usize,
        }
    }

    fn empty(x0: usize, y0: usize, width: usize, height: usize) -> Plane<'static> {
        Plane {
            pixels: Cow::Owned(vec![0; width * height * 3]),
            x0,
            y0,
            width,
        }
    }

    /// Row `y` (in the larger image's numbering), columns `cols` (likewise).
    fn row(&self, y: usize, cols: &Range<usize>) -> &[u8] {
        let start = ((y - self.y0) * self.width + cols.start - self.x0) * 3;
        &self.pixels[start..start + cols.len() * 3]
    }

    /// The plane as an image; `region` is where it lies (its size is the plane's).
    fn into_image(self, region: Region) -> RgbImage {
        RgbImage::from_raw(region.width, region.height, self.pixels.into_owned())
            .expect("buffer size")
    }

    fn crop(&self, cols: Range<usize>, rows: Range<usize>) -> Plane<'static> {
        let mut out = Plane::empty(cols.start, rows.start, cols.len(), rows.len());
        let stride = cols.len() * 3;
        if stride > 0 {
            for (y, orow) in rows.zip(out.pixels.to_mut().chunks_exact_mut(stride)) {
                orow.copy_from_slice(self.row(y, &cols));
            }
        }
        out
    }
}

impl Coeffs {
    /// Output pixel `i`'s first input pixel and its weights, one per input pixel from there.
    fn taps(&self, i: usize) -> (usize, &[i32]) {
        let (first, n) = self.bounds[i];
        (first, &self.k[i * self.ksize..i * self.ksize + n])
    }

    /// The input pixels that the output pixels `out` read.
    fn input_span(&self, out: &Range<usize>) -> Range<usize> {
        let (start, end) = self.bounds[out.clone()]
            .iter()
            .fold((usize::MAX, 0), |(s, e), &(min, n)| {
                (s.min(min), e.max(min + n))
            });
        start..end.max(start)
    }
}

/// PIL's `ImagingResampleHorizontal_8bpc` for 3 bands: output columns `cols` of rows `rows`.
fn resample_horizontal(
    src: &Plane,
    c: &Coeffs,
    cols: Range<usize>,
    rows: Range<usize>,
) -> Plane<'static> {
    let mut out = Plane::empty(cols.start, rows.start, cols.len(), rows.len());
    let span = c.input_span(&cols);
    let stride = cols.len() * 3;
    for (y, orow) in rows.zip(out.pixels.to_mut().chunks_exact_mut(stride)) {
        let row = src.row(y, &span);
        for (opx, xx) in orow.chunks_exact_mut(3).zip(cols.clone()) {
            let (xmin, k) = c.taps(xx);
            let (mut s0, mut s1, mut s2) = (HALF, HALF, HALF);
            let pixels = &row[(xmin - span.start) * 3..(xmin - span.start + k.len()) * 3];
            for (p, &kx) in pixels.chunks_exact(3).zip(k) {
                s0 += i32::from(p[0]) * kx;
                s1 += i32::from(p[1]) * kx;
                s2 += i32::from(p[2]) * kx;
            }
            opx.copy_from_slice(&[clip8(s0), clip8(s1), clip8(s2)]);
        }
    }
    out
}

/// PIL's `ImagingResampleVertical_8bpc` for 3 bands: output rows `rows` of columns `cols`.
fn resample_vertical(
    src: &Plane,
    c: &Coeffs,
    rows: Range<usize>,
    cols: Range<usize>,
) -> Plane<'static> {
    let mut out = Plane::empty(cols.start, rows.start, cols.len(), rows.len());
    let stride = cols.len() * 3;
    let mut acc = vec![0i32; stride];
    for (yy, orow) in rows.zip(out.pixels.to_mut().chunks_exact_mut(stride)) {
        let (ymin, k) = c.taps(yy);
        acc.fill(HALF);
        for (y, &ky) in (ymin..).zip(k) {
            for (a, &p) in acc.iter_mut().zip(src.row(y, &cols)) {
                *a += i32::from(p) * ky;
            }
        }
        for (o, &a) in orow.iter_mut().zip(&acc) {
            *o = clip8(a);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resize_keeps_flat_images_flat_and_coefficients_sum_to_one() {
        let img = RgbImage::from_pixel(300, 200, image::Rgb([10, 128, 250]));
        for f in [
            Filter::Bicubic,
            Filter::Bilinear,
            Filter::Lanczos,
            Filter::Box,
            Filter::Hamming,
        ] {
            let r = resize_rgb8(&img, 97, 333, f);
            assert!(r.pixels().all(|p| p.0 == [10, 128, 250]), "{f:?}");
            let c = precompute_coeffs(300, 97, f);
            for i in 0..c.bounds.len() {
                let s: i64 = c.taps(i).1.iter().map(|&k| i64::from(k)).sum();
                assert!((s - (1 << PRECISION_BITS)).abs() < 64, "{f:?} {s}");
            }
        }
    }

    #[test]
    fn a_region_is_exactly_that_crop_of_the_whole_resize() {
        // Noise, so that every tap matters; sizes that take each pass order and each skip.
        let mut seed = 7u32;
        let img = RgbImage::from_fn(61, 47, |_, _| {
            let mut next = || {
                seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (seed >> 24) as u8
            };
            image::Rgb([next(), next(), next()])
        });
        let sizes = [
            (30, 20),
            (61, 11),
            (20, 47),
            (13, 40),
            (100, 90),
            (61, 47),
            (45, 52),
        ];
        for f in [Filter::Bicubic, Filter::Lanczos, Filter::Box] {
            for (w, h) in sizes {
                let whole = resize_rgb8(&img, w, h, f);
                for region in [
                    Region {
                        x: 0,
                        y: 0,
                        width: w,
                        height: h,
                    },
                    Region {
                        x: w / 3,
                        y: h / 4,
                        width: w / 2,
                        height: h / 2,
                    },
                    Region {
                        x: w - 1,
                        y: 0,
                        width: 1,
                        height: h,
                    },
                    Region {
                        x: 0,
                        y: h - 1,
                        width: w,
                        height: 1,
                    },
                    Region {
                        x: 2,
                        y: 3,
                        width: 0,
                        height: 5,
                    },
                ] {
                    let part = resize_region_rgb8(&img, w, h, f, region);
                    assert_eq!(part.dimensions(), (region.width, region.height));
                    assert_eq!(crop_rgb8(&whole, region), part, "{f:?} {w}x{h} {region:?}");
                    for (x, y, p) in part.enumerate_pixels() {
                        assert_eq!(
                            p,
                            whole.get_pixel(region.x + x, region.y + y),
                            "{f:?} {w}x{h} {region:?} at ({x}, {y})"
                        );
                    }
                }
            }
        }
    }
}
