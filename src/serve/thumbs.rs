//! The page's panorama images: one JPEG per view and size, made on first request from the
//! dataset's panorama (`vlloc serve --data DIR`) and cached in the index directory under
//! `thumbnails/`.
//!
//! A request names a scan and a view id, never a path: both are looked up in the snapshot
//! (an unknown one is a 404) and the file is found by the dataset's own panorama lookup. The
//! cache file's name is a hash of the scan, the view, the size and the identity of every
//! file the panorama is made of (path, length, modification time, inode), so a panorama
//! replaced on disk gets a new thumbnail and nothing a request says becomes a file name.
//! Files are written under a temporary name and renamed into place, so a reader never sees
//! half of one; an index directory that cannot be written is served without a cache.
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use sha2::{Digest, Sha256};
use vlloc::dataset::Dataset;
use vlloc::dataset::panorama::{Lookup, Panorama};

/// The folder of the cache, inside the index directory.
pub const FOLDER: &str = "thumbnails";

/// The sizes served: a thumbnail of the top guesses, and the panorama shown on a click.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Size {
    /// 128 pixels high.
    Thumbnail,
    /// 512 pixels high.
    Panorama,
}

impl Size {
    fn height(self) -> u32 {
        match self {
            Size::Thumbnail => 128,
            Size::Panorama => 512,
        }
    }
}

/// Where thumbnails come from and go.
pub struct Thumbnails {
    /// The dataset the panoramas are read from (`--data`); none: no images.
    pub data: Option<Dataset>,
    /// `INDEX/thumbnails`.
    pub dir: PathBuf,
    /// Set once the cache could not be written (said once on stderr).
    unwritable: AtomicBool,
}

/// Why there is no image: HTTP status and message.
pub struct NoImage(pub u16, pub String);

impl Thumbnails {
    /// Thumbnails of `data`'s panoramas cached under `index/thumbnails`.
    pub fn new(index: &Path, data: Option<Dataset>) -> Thumbnails {
        Thumbnails {
            data,
            dir: index.join(FOLDER),
            unwritable: AtomicBool::new(false),
        }
    }

    /// The JPEG of view `view` of scan `scan` (both already known to the index), at `size`.
    pub fn get(&self, scan: &str, view: &str, size: Size) -> Result<Vec<u8>, NoImage> {
        let Some(data) = &self.data else {
            return Err(NoImage(
                404,
                "this server was started without --data: it has no panoramas to show".into(),
            ));
        };
        let Some(scan_dir) = data.scan_dir(scan) else {
            return Err(NoImage(
                404,
                format!("scan {scan} has no folder in the dataset"),
            ));
        };
        let pano = match vlloc::dataset::panorama::find_panorama(&scan_dir, view) {
            Ok(Lookup::Found(p)) => p,
            Ok(_) => {
                return Err(NoImage(
                    404,
                    format!("view {view} of scan {scan} has no panorama"),
                ));
            }
            Err(e) => return Err(NoImage(500, format!("{}: {e}", scan_dir.display()))),
        };
        let cached = identity(&pano).map(|id| {
            self.dir
                .join(format!("{}.jpg", cache_key(scan, view, size, &id)))
        });
        if let Some(path) = &cached
            && let Ok(bytes) = std::fs::read(path)
        {
            return Ok(bytes);
        }
        let image = vlloc::index::prepare::equirect_image(&pano, size.height()).map_err(|e| {
            let file = e
                .path
                .map(|p| format!("{}: ", p.display()))
                .unwrap_or_default();
            NoImage(500, format!("{file}{}", e.reason))
        })?;
        let mut jpeg = std::io::Cursor::new(Vec::new());
        image
            .write_to(&mut jpeg, image::ImageFormat::Jpeg)
            .map_err(|e| NoImage(500, format!("cannot encode the thumbnail: {e}")))?;
        let jpeg = jpeg.into_inner();
        if let Some(path) = cached
            && !self.unwritable.load(Ordering::Relaxed)
            && let Err(e) = self.store(&path, &jpeg)
            && !self.unwritable.swap(true, Ordering::Relaxed)
        {
            eprintln!(
                "vlloc serve: warning: thumbnails are not cached ({}: {e})",
                self.dir.display()
            );
        }
        Ok(jpeg)
    }

    /// Writes `bytes` to `path` atomically (a cache: no directory fsync).
    fn store(&self, path: &Path, bytes: &[u8]) -> std::io::Result<()> {
        std::fs::create_dir_all(&self.dir)?;
        vlloc::store::fs::write_file_atomically(path, bytes)
    }
}

/// What identifies a panorama's files on disk: each file's path, length, modification time
/// and inode. None if one cannot be read (the image is then made but not cached).
fn identity(pano: &Panorama) -> Option<String> {
    let mut out = String::new();
    for file in pano.files() {
        let meta = std::fs::metadata(file).ok()?;
        let modified = meta
            .modified()
            .ok()
            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
            .map_or(0, |d| d.as_nanos());
        #[cfg(unix)]
        let inode = std::os::unix::fs::MetadataExt::ino(&meta);
        #[cfg(not(unix))]
        let inode = 0u64;
        out.push_str(&format!(
            "{}\n{}\n{modified}\n{inode}\n",
            file.display(),
            meta.len()
        ));
    }
    Some(out)
}

/// The cache file's name: a hash, so that no id becomes a path.
fn cache_key(scan: &str, view: &str, size: Size, identity: &str) -> String {
    let mut h = Sha256::new();
    for part in [scan, view, &size.height().to_string(), identity] {
        h.update((part.len() as u64).to_le_bytes());
        h.update(part.as_bytes());
    }
    hex::encode(&h.finalize()[..16])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cache_names_are_hashes_of_every_part() {
        let a = cache_key("S", "../../etc/passwd", Size::Thumbnail, "x");
        assert_eq!(a.len(), 32);
        assert!(a.chars().all(|c| c.is_ascii_hexdigit()));
        assert_ne!(a, cache_key("S", "../../etc/passwd", Size::Panorama, "x"));
        assert_ne!(a, cache_key("S", "../../etc/passwd", Size::Thumbnail, "y"));
        assert_ne!(
            cache_key("ab", "c", Size::Thumbnail, ""),
            cache_key("a", "bc", Size::Thumbnail, "")
        );
    }
}
