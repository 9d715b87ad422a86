//! Turning one view's image files into model input: read, hash, decode, project, normalise.
//!
//! Runs in the indexer's worker threads. Every failure is a [`PrepareError`] naming the file
//! and the reason (missing, zero bytes, truncated, not an image), so the indexer can list it
//! and go on with the rest of the scan.
use std::path::{Path, PathBuf};

use image::RgbImage;
use sha2::{Digest, Sha256};

use super::view_mode::ViewMode;
use crate::dataset::panorama::Panorama;
use crate::model::preprocess::{
    Filter, decode_jpeg_columns, into_rgb8, read_image_file, resize_rgb8,
};
use crate::model::{ModelError, Preprocessor};
use crate::projection::{equirect_from_skybox, perspective_from_equirect, split_skybox_strip};

/// Why a view has no vector.
#[derive(Debug, Clone, PartialEq)]
pub struct PrepareError {
    /// The file concerned.
    pub path: Option<PathBuf>,
    /// What is wrong with it.
    pub reason: String,
}

/// A panorama's files read into memory, with their content hash.
pub struct ReadPanorama {
    /// sha256 over every file's length and bytes, in face order.
    pub hash: String,
    files: Vec<(PathBuf, Vec<u8>)>,
}

/// Reads every file of a panorama and hashes them.
pub fn read_panorama(pano: &Panorama) -> Result<ReadPanorama, PrepareError> {
    let mut h = Sha256::new();
    let mut files = Vec::new();
    for path in pano.files() {
        let bytes = read_image_file(path).map_err(|reason| PrepareError {
            path: Some(path.to_path_buf()),
            reason,
        })?;
        h.update((bytes.len() as u64).to_le_bytes());
        h.update(&bytes);
        files.push((path.to_path_buf(), bytes));
    }
    Ok(ReadPanorama {
        hash: hex::encode(h.finalize()),
        files,
    })
}

/// Decodes an image from memory exactly as `vlloc embed` does (libjpeg for JPEG, EXIF
/// orientation applied), refusing empty, truncated and non-PNG/JPEG files with a reason.
pub fn decode_image(path: &Path, bytes: &[u8]) -> Result<RgbImage, PrepareError> {
    let fail = |reason: String| PrepareError {
        path: Some(path.to_path_buf()),
        reason,
    };
    if bytes.is_empty() {
        return Err(fail("empty file (0 bytes)".into()));
    }
    match image::guess_format(bytes) {
        Ok(image::ImageFormat::Jpeg | image::ImageFormat::Png) => {}
        Ok(other) => {
            return Err(fail(format!(
                "not a PNG or JPEG image (looks like {other:?})"
            )));
        }
        Err(_) => return Err(fail("not a PNG or JPEG image".into())),
    }
    let img = crate::model::preprocess::decode_image(path, bytes).map_err(|e| match e {
        ModelError::Image { reason, .. } => fail(reason),
        other => fail(other.to_string()),
    })?;
    Ok(into_rgb8(img))
}

/// The panorama as images: one equirect, or six skybox faces.
enum Decoded {
    Equirect(RgbImage),
    Faces(Box<[RgbImage; 6]>),
}

fn decode(pano: &Panorama, read: &ReadPanorama) -> Result<Decoded, PrepareError> {
    match pano {
        Panorama::Equirect(_) => {
            let (path, bytes) = &read.files[0];
            Ok(Decoded::Equirect(decode_image(path, bytes)?))
        }
        Panorama::SkyboxStrip(_) => {
            let (path, bytes) = &read.files[0];
            let strip = decode_image(path, bytes)?;
            let faces = split_skybox_strip(&strip).ok_or_else(|| PrepareError {
                path: Some(path.clone()),
                reason: format!(
                    "skybox strip is {}x{}, expected six square faces side by side",
                    strip.width(),
                    strip.height()
                ),
            })?;
            Ok(Decoded::Faces(Box::new(faces)))
        }
        Panorama::Skybox(_) => {
            let mut faces = Vec::with_capacity(6);
            for (path, bytes) in &read.files {
                let face = decode_image(path, bytes)?;
                if face.width() != face.height() {
                    return Err(PrepareError {
                        path: Some(path.clone()),
                        reason: format!(
                            "skybox face is {}x{}, not square",
                            face.width(),
                            face.height()
                        ),
                    });
                }
                faces.push(face);
            }
            let faces: [RgbImage; 6] = faces.try_into().map_err(|_| PrepareError {
                path: None,
                reason: "skybox needs six faces".into(),
            })?;
            Ok(Decoded::Faces(Box::new(faces)))
        }
    }
}

/// A panorama as one equirectangular image at most `height` pixels high (skybox faces
/// stitched at that height, or at their own resolution if lower), for people to look at
/// (`vlloc serve`'s thumbnails). Every failure names the file, as when indexing.
pub fn equirect_image(pano: &Panorama, height: u32) -> Result<RgbImage, PrepareError> {
    let read = read_panorama(pano)?;
    let height = height.max(2);
    let image = match decode(pano, &read)? {
        Decoded::Equirect(e) => e,
        Decoded::Faces(f) => equirect_from_skybox(&f, (f[1].height() * 2).clamp(2, height)),
    };
    if image.height() <= height {
        return Ok(image);
    }
    let width = ((image.width() as u64 * height as u64) / image.height().max(1) as u64).max(1);
    Ok(image::imageops::resize(
        &image,
        width as u32,
        height,
        image::imageops::FilterType::Triangle,
    ))
}

/// Decodes a read panorama and writes its `vectors_per_view` model inputs (CHW, normalised)
/// into `out`, which holds `vectors_per_view * preprocessor.output_len()` values.
pub fn prepare(
    pano: &Panorama,
    read: &ReadPanorama,
    mode: ViewMode,
    pre: &Preprocessor,
    out: &mut [f32],
) -> Result<(), PrepareError> {
    let per = pre.output_len();
    if let (ViewMode::Pano, Panorama::Equirect(_)) = (mode, pano) {
        // Only the columns that the centre crop reads are decoded (the same bytes as decoding
        // all of them); anything that band decode declines goes the whole way below.
        let bytes = &read.files[0].1;
        if let Some(band) = decode_jpeg_columns(bytes, |w, h| pre.source_columns(w, h)) {
            let rgb = pre.resize_and_crop_columns(&band);
            pre.normalize_into(&rgb, &mut out[..per]);
            return Ok(());
        }
    }
    let decoded = decode(pano, read)?;
    let (h, w) = pre.output_size();
    let filter = Filter::from_pil(pre.config().resample).unwrap_or(Filter::Bicubic);
    let equirect = |d: Decoded| match d {
        Decoded::Equirect(e) => e,
        // Stitch at the faces' own resolution (a face spans 90° of the 360° width).
        Decoded::Faces(f) => {
            let height = (f[1].height() * 2).max(2);
            equirect_from_skybox(&f, height)
        }
    };
    match mode {
        ViewMode::Pano => {
            let rgb = pre.resize_and_crop_rgb8(&equirect(decoded));
            pre.normalize_into(&rgb, &mut out[..per]);
        }
        ViewMode::Squash => {
            let rgb = resize_rgb8(&equirect(decoded), w, h, filter);
            pre.normalize_into(&rgb, &mut out[..per]);
        }
        ViewMode::Crops { k, fov_deg } => {
            let side_faces =
                matches!(&decoded, Decoded::Faces(_)) && k == 4 && (fov_deg - 90.0).abs() < 1e-9;
            if side_faces && let Decoded::Faces(faces) = &decoded {
                // Headings 0, 90, 180, 270 are faces 3, 4, 1, 2.
                for (i, face) in [3, 4, 1, 2].into_iter().enumerate() {
                    let rgb = resize_rgb8(&faces[face], w, h, filter);
                    pre.normalize_into(&rgb, &mut out[i * per..(i + 1) * per]);
                }
                return Ok(());
            }
            let pano = equirect(decoded);
            let size = w.max(h);
            for (i, heading) in mode.crop_headings().into_iter().enumerate() {
                let crop = perspective_from_equirect(&pano, heading, fov_deg.to_radians(), size);
                let rgb = if (w, h) == (size, size) {
                    crop
                } else {
                    resize_rgb8(&crop, w, h, filter)
                };
                pre.normalize_into(&rgb, &mut out[i * per..(i + 1) * per]);
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Cursor;

    fn jpeg(w: u32, h: u32) -> Vec<u8> {
        let img = RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 7) as u8, (y * 5) as u8, 90]));
        let mut out = Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Jpeg).unwrap();
        out.into_inner()
    }

    /// A panorama-like JPEG: smooth colour, edges and noise.
    fn scene_jpeg(w: u32, h: u32, seed: u32) -> Vec<u8> {
        let mut state = seed;
        let img = RgbImage::from_fn(w, h, |x, y| {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            let n = state >> 27;
            let stripe = if (x / 37 + y / 23) % 2 == 0 { 60 } else { 0 };
            image::Rgb([
                ((x * 255 / w.max(1)) + n) as u8,
                ((y * 255 / h.max(1)) as u8).wrapping_add(stripe),
                ((x ^ y) as u8) / 2 + n as u8,
            ])
        });
        let mut out = Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Jpeg).unwrap();
        out.into_inner()
    }

    #[test]
    fn pano_inputs_from_a_band_decode_equal_the_whole_decodes() {
        let pre = crate::model::ModelDir::open(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny-clip"),
        )
        .unwrap()
        .preprocessor();
        let dir = tempfile::tempdir().unwrap();
        // 2:1 panoramas, odd widths, portrait (the crop takes rows, not columns), smaller than
        // the crop (upscaled), and a golden fixture with an EXIF rotation (decoded whole).
        let mut files = Vec::new();
        for (i, (w, h)) in [
            (1024, 512),
            (2048, 1024),
            (1001, 499),
            (300, 640),
            (120, 60),
            (224, 224),
        ]
        .into_iter()
        .enumerate()
        {
            let path = dir.path().join(format!("p{i}.jpg"));
            std::fs::write(&path, scene_jpeg(w, h, i as u32)).unwrap();
            files.push(path);
        }
        let golden =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny-clip-golden/images");
        for name in ["exif_rotated.jpg", "panorama_2to1.jpg", "rgb_portrait.jpg"] {
            files.push(golden.join(name));
        }
        for path in files {
            let pano = Panorama::Equirect(path.clone());
            let read = read_panorama(&pano).unwrap();
            let mut got = vec![0f32; pre.output_len()];
            prepare(&pano, &read, ViewMode::Pano, &pre, &mut got).unwrap();
            let whole = crate::model::preprocess::load_image(&path).unwrap();
            assert!(got == pre.pixel_values(&whole), "{}", path.display());
        }
    }

    #[test]
    fn bad_files_have_reasons() {
        let p = Path::new("x.jpg");
        assert!(decode_image(p, &[]).unwrap_err().reason.contains("0 bytes"));
        let good = jpeg(64, 32);
        assert_eq!(decode_image(p, &good).unwrap().dimensions(), (64, 32));
        let cut = &good[..good.len() / 2];
        assert!(
            decode_image(p, cut)
                .unwrap_err()
                .reason
                .contains("truncated")
        );
        assert!(
            decode_image(p, b"hello world, not an image")
                .unwrap_err()
                .reason
                .contains("not a PNG or JPEG")
        );
        let mut corrupt = good.clone();
        for b in corrupt[20..200].iter_mut() {
            *b = 0x00;
        }
        assert!(
            decode_image(p, &corrupt).is_err(),
            "a mangled header does not decode"
        );
    }
}
