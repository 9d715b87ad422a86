//! Panorama geometry: directions <-> pixels of equirectangular images and skybox faces,
//! perspective crops, and skybox -> equirectangular stitching.
//!
//! One camera frame for everything, the Matterport3D / R2R convention: z up, heading 0
//! looks along +y, positive heading turns right (clockwise seen from above), so heading h
//! is the direction (sin h, cos h, 0) and elevation e tilts it up.
//!
//! - **Equirectangular** W x H: heading 0 at the centre column, heading increasing to the
//!   right (column u <-> heading (u/W - 0.5) * 2 pi), top row straight up.
//! - **Skybox** faces (formats.md §2): 0 up, 5 down, 1-4 the horizontal ring turning right,
//!   face 3 the camera's look direction (heading 0 here), so face k in 1..=4 looks at heading
//!   (k - 3) * 90°; their image up is world up. Face 0's bottom edge meets face 3's top
//!   edge, and face 5's top edge meets face 3's bottom edge (the usual cube-map layout).
//!
//! `vlloc synth` renders with these functions and the indexer reads with them, so the two
//! agree by construction.
use std::f64::consts::{PI, TAU};

use image::{Rgb, RgbImage};

/// A direction in the camera frame (need not be unit length).
pub type Dir = [f64; 3];

/// Heading (radians) to the horizontal unit direction.
pub fn heading_dir(h: f64) -> Dir {
    [h.sin(), h.cos(), 0.0]
}

fn right_of(h: f64) -> Dir {
    [h.cos(), -h.sin(), 0.0]
}

/// The direction through the centre of equirect pixel (u, v) of a W x H image.
pub fn equirect_dir(u: f64, v: f64, w: u32, h: u32) -> Dir {
    let heading = (u + 0.5) / w as f64 * TAU - PI;
    let elevation = PI / 2.0 - (v + 0.5) / h as f64 * PI;
    let c = elevation.cos();
    [c * heading.sin(), c * heading.cos(), elevation.sin()]
}

/// Continuous equirect pixel coordinates (x, y) where direction `d` lands.
pub fn dir_to_equirect(d: Dir, w: u32, h: u32) -> (f64, f64) {
    let heading = d[0].atan2(d[1]);
    let horizontal = (d[0] * d[0] + d[1] * d[1]).sqrt();
    let elevation = d[2].atan2(horizontal);
    let x = (heading + PI) / TAU * w as f64 - 0.5;
    let y = (PI / 2.0 - elevation) / PI * h as f64 - 0.5;
    (x, y)
}

/// Heading (radians) skybox face `k` in 1..=4 looks at.
pub fn face_heading(k: usize) -> f64 {
    (k as f64 - 3.0) * PI / 2.0
}

/// The direction through face `k`'s point (a, b), a right and b up, both in [-1, 1].
pub fn face_dir(k: usize, a: f64, b: f64) -> Dir {
    match k {
        0 => [a, -b, 1.0],
        5 => [a, b, -1.0],
        _ => {
            let (f, r) = (heading_dir(face_heading(k)), right_of(face_heading(k)));
            [f[0] + a * r[0], f[1] + a * r[1], b]
        }
    }
}

/// Which face direction `d` falls on, and its (a, b) there.
pub fn dir_to_face(d: Dir) -> (usize, f64, f64) {
    let [x, y, z] = d;
    let (ax, ay, az) = (x.abs(), y.abs(), z.abs());
    if az >= ax && az >= ay {
        return if z > 0.0 {
            (0, x / z, -y / z)
        } else {
            (5, x / az, y / az)
        };
    }
    // Horizontal ring: face 3 = +y, 4 = +x, 1 = -y, 2 = -x.
    let (k, fwd, right) = if ay >= ax {
        if y > 0.0 { (3, y, x) } else { (1, -y, -x) }
    } else if x > 0.0 {
        (4, x, -y)
    } else {
        (2, -x, y)
    };
    (k, right / fwd, z / fwd)
}

/// Pixel-centre direction of pixel (i, j) of a face of `size` pixels.
pub fn face_pixel_dir(k: usize, i: u32, j: u32, size: u32) -> Dir {
    let a = 2.0 * (i as f64 + 0.5) / size as f64 - 1.0;
    let b = 1.0 - 2.0 * (j as f64 + 0.5) / size as f64;
    face_dir(k, a, b)
}

/// Bilinear sample of `img` at continuous pixel coordinates, wrapping horizontally
/// (equirect columns are periodic) and clamping vertically.
pub fn sample_wrapped(img: &RgbImage, x: f64, y: f64) -> [f32; 3] {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = ((x - x0) as f32, (y - y0) as f32);
    let px = |xi: i64, yi: i64| {
        let xi = xi.rem_euclid(w) as u32;
        let yi = yi.clamp(0, h - 1) as u32;
        img.get_pixel(xi, yi).0
    };
    let (x0, y0) = (x0 as i64, y0 as i64);
    let (a, b, c, d) = (
        px(x0, y0),
        px(x0 + 1, y0),
        px(x0, y0 + 1),
        px(x0 + 1, y0 + 1),
    );
    std::array::from_fn(|ch| {
        let top = a[ch] as f32 * (1.0 - fx) + b[ch] as f32 * fx;
        let bottom = c[ch] as f32 * (1.0 - fx) + d[ch] as f32 * fx;
        top * (1.0 - fy) + bottom * fy
    })
}

/// Bilinear sample clamped at every edge (for skybox faces).
fn sample_clamped(img: &RgbImage, x: f64, y: f64) -> [f32; 3] {
    let x = x.clamp(0.0, img.width() as f64 - 1.0);
    sample_wrapped(img, x.min(img.width() as f64 - 1.000_001), y)
}

fn to_rgb(v: [f32; 3]) -> Rgb<u8> {
    Rgb(v.map(|c| c.round().clamp(0.0, 255.0) as u8))
}

/// A square perspective view of `size` pixels rendered from an equirect panorama, looking at
/// `heading` (radians) on the horizon with horizontal field of view `fov` (radians).
pub fn perspective_from_equirect(pano: &RgbImage, heading: f64, fov: f64, size: u32) -> RgbImage {
    let (f, r) = (heading_dir(heading), right_of(heading));
    let t = (fov / 2.0).tan();
    let (w, h) = pano.dimensions();
    RgbImage::from_fn(size, size, |i, j| {
        let a = (2.0 * (i as f64 + 0.5) / size as f64 - 1.0) * t;
        let b = (1.0 - 2.0 * (j as f64 + 0.5) / size as f64) * t;
        let d = [f[0] + a * r[0], f[1] + a * r[1], b];
        let (x, y) = dir_to_equirect(d, w, h);
        to_rgb(sample_wrapped(pano, x, y))
    })
}

/// Stitches six skybox faces (index = face number) into a `2 * height` x `height` equirect.
pub fn equirect_from_skybox(faces: &[RgbImage; 6], height: u32) -> RgbImage {
    let w = 2 * height;
    RgbImage::from_fn(w, height, |u, v| {
        let d = equirect_dir(u as f64, v as f64, w, height);
        let (k, a, b) = dir_to_face(d);
        let face = &faces[k];
        let s = face.width() as f64;
        let x = (a + 1.0) / 2.0 * s - 0.5;
        let y = (1.0 - b) / 2.0 * s - 0.5;
        to_rgb(sample_clamped(face, x, y))
    })
}

/// Splits the simulator's `<view>_skybox_small.jpg` strip (six square faces left to right,
/// order 0..5) into faces.
pub fn split_skybox_strip(strip: &RgbImage) -> Option<[RgbImage; 6]> {
    let (w, h) = strip.dimensions();
    if w != 6 * h {
        return None;
    }
    Some(std::array::from_fn(|k| {
        image::imageops::crop_imm(strip, k as u32 * h, 0, h, h).to_image()
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: Dir, b: Dir) -> bool {
        let n = |v: Dir| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        let (na, nb) = (n(a), n(b));
        (0..3).all(|i| (a[i] / na - b[i] / nb).abs() < 1e-9)
    }

    #[test]
    fn equirect_centre_is_heading_zero_and_right_is_positive() {
        let d = equirect_dir(511.5, 255.5, 1024, 512);
        assert!(close(d, [0.0, 1.0, 0.0]));
        let d = equirect_dir(767.5, 255.5, 1024, 512);
        assert!(
            close(d, [1.0, 0.0, 0.0]),
            "three quarters across = heading +90 = +x"
        );
        let (x, y) = dir_to_equirect([1.0, 0.0, 0.0], 1024, 512);
        assert!((x - 767.5).abs() < 1e-9 && (y - 255.5).abs() < 1e-9);
    }

    #[test]
    fn faces_match_formats_md() {
        assert!(close(face_dir(3, 0.0, 0.0), [0.0, 1.0, 0.0]));
        assert!(
            close(face_dir(4, 0.0, 0.0), [1.0, 0.0, 0.0]),
            "4 is 90 degrees right of 3"
        );
        assert!(
            close(face_dir(1, 0.0, 0.0), [0.0, -1.0, 0.0]),
            "1 is opposite 3"
        );
        assert!(
            close(face_dir(2, 0.0, 0.0), [-1.0, 0.0, 0.0]),
            "2 is 90 degrees right of 1"
        );
        assert!(close(face_dir(0, 0.0, 0.0), [0.0, 0.0, 1.0]));
        assert!(close(face_dir(5, 0.0, 0.0), [0.0, 0.0, -1.0]));
        // Face 0's bottom edge meets face 3's top edge.
        assert!(close(face_dir(0, 0.0, -1.0), face_dir(3, 0.0, 1.0)));
        assert!(close(face_dir(5, 0.0, 1.0), face_dir(3, 0.0, -1.0)));
        // Right edge of 3 meets left edge of 4.
        assert!(close(face_dir(3, 1.0, 0.3), face_dir(4, -1.0, 0.3)));
    }

    #[test]
    fn dir_to_face_inverts_face_dir() {
        for k in 0..6 {
            for (a, b) in [(0.0, 0.0), (0.5, -0.3), (-0.9, 0.9), (0.99, 0.2)] {
                let (k2, a2, b2) = dir_to_face(face_dir(k, a, b));
                assert_eq!(k2, k, "face {k} at ({a},{b})");
                assert!((a - a2).abs() < 1e-9 && (b - b2).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn stitching_puts_each_face_where_it_looks() {
        let colours = [
            [255, 0, 0],
            [0, 255, 0],
            [0, 0, 255],
            [255, 255, 0],
            [0, 255, 255],
            [255, 0, 255],
        ];
        let faces: [RgbImage; 6] =
            std::array::from_fn(|k| RgbImage::from_pixel(16, 16, Rgb(colours[k])));
        let e = equirect_from_skybox(&faces, 64);
        assert_eq!(e.get_pixel(64, 32).0, colours[3], "centre = face 3");
        assert_eq!(
            e.get_pixel(96, 32).0,
            colours[4],
            "right of centre = face 4"
        );
        assert_eq!(e.get_pixel(0, 32).0, colours[1], "edges = face 1");
        assert_eq!(e.get_pixel(32, 32).0, colours[2]);
        assert_eq!(e.get_pixel(10, 0).0, colours[0]);
        assert_eq!(e.get_pixel(10, 63).0, colours[5]);
    }

    #[test]
    fn perspective_crop_looks_at_its_heading() {
        // Left half of the panorama red, right half blue: heading +90 sees blue.
        let pano = RgbImage::from_fn(128, 64, |u, _| {
            if u < 64 {
                Rgb([255, 0, 0])
            } else {
                Rgb([0, 0, 255])
            }
        });
        let crop = perspective_from_equirect(&pano, PI / 2.0, PI / 2.0, 32);
        assert_eq!(crop.get_pixel(16, 16).0, [0, 0, 255]);
        let crop = perspective_from_equirect(&pano, -PI / 2.0, PI / 2.0, 32);
        assert_eq!(crop.get_pixel(16, 16).0, [255, 0, 0]);
    }

    #[test]
    fn strip_splits_into_six() {
        let strip = RgbImage::from_fn(60, 10, |u, _| Rgb([(u / 10) as u8, 0, 0]));
        let faces = split_skybox_strip(&strip).unwrap();
        assert_eq!(faces[4].get_pixel(3, 3).0[0], 4);
        assert!(split_skybox_strip(&RgbImage::new(10, 10)).is_none());
    }
}
