//! Finding a view's panorama on disk: equirectangular images or Matterport skybox faces.
//!
//! Looked for, in this order, inside the scan folder (formats.md §2, §4):
//! 1. `matterport_stitched_images/<view>.{jpg,jpeg,png}` — a 2:1 equirectangular image;
//! 2. `<view>_rgb.png` or `equirect/<view>_rgb.png` — the Matterport3D 360° RGBD set's naming;
//! 3. `matterport_skybox_images/<view>_skybox<k>_sami.jpg`, k = 0..5 — six cube faces;
//! 4. `matterport_skybox_images/<view>_skybox_small.jpg` — the simulator's 6-face strip.
//!
//! Each folder is listed once per scan, so lookups for thousands of views stay cheap.
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// Where a view's pixels are.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Panorama {
    /// One equirectangular image (heading 0 at the centre column).
    Equirect(PathBuf),
    /// Six skybox faces: 0 up, 1–4 the horizontal ring turning right, 5 down.
    Skybox(Box<[PathBuf; 6]>),
    /// The simulator's downsized strip: six 512x512 faces left to right, order 0..5.
    SkyboxStrip(PathBuf),
}

impl Panorama {
    /// Every file this panorama is made of.
    pub fn files(&self) -> Vec<&Path> {
        match self {
            Panorama::Equirect(p) | Panorama::SkyboxStrip(p) => vec![p.as_path()],
            Panorama::Skybox(faces) => faces.iter().map(|p| p.as_path()).collect(),
        }
    }
}

/// The outcome of looking for one view's panorama.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Lookup {
    /// Found.
    Found(Panorama),
    /// Some skybox faces exist but not all six: these are missing.
    Incomplete(Vec<PathBuf>),
    /// No image of any known kind.
    Missing,
}

/// The image files of one scan folder, listed once.
#[derive(Debug, Clone, Default)]
pub struct PanoramaFiles {
    scan_dir: PathBuf,
    files: BTreeSet<PathBuf>,
}

const FOLDERS: [&str; 4] = [
    "",
    "matterport_stitched_images",
    "equirect",
    "matterport_skybox_images",
];

impl PanoramaFiles {
    /// Lists the image folders of `scan_dir` (missing folders are simply empty).
    pub fn list(scan_dir: &Path) -> std::io::Result<PanoramaFiles> {
        let mut files = BTreeSet::new();
        for folder in FOLDERS {
            let dir = scan_dir.join(folder);
            let entries = match std::fs::read_dir(&dir) {
                Ok(entries) => entries,
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
                Err(e) => return Err(e),
            };
            for entry in entries {
                let entry = entry?;
                files.insert(PathBuf::from(folder).join(entry.file_name()));
            }
        }
        Ok(PanoramaFiles {
            scan_dir: scan_dir.to_path_buf(),
            files,
        })
    }

    fn has(&self, rel: &Path) -> Option<PathBuf> {
        self.files.contains(rel).then(|| self.scan_dir.join(rel))
    }

    /// Finds a view's panorama.
    pub fn find(&self, view: &str) -> Lookup {
        let stitched = Path::new("matterport_stitched_images");
        for ext in ["jpg", "jpeg", "png"] {
            if let Some(p) = self.has(&stitched.join(format!("{view}.{ext}"))) {
                return Lookup::Found(Panorama::Equirect(p));
            }
        }
        for folder in ["", "equirect"] {
            if let Some(p) = self.has(&Path::new(folder).join(format!("{view}_rgb.png"))) {
                return Lookup::Found(Panorama::Equirect(p));
            }
        }
        let skybox = Path::new("matterport_skybox_images");
        let faces: Vec<PathBuf> = (0..6)
            .map(|k| skybox.join(format!("{view}_skybox{k}_sami.jpg")))
            .collect();
        let present: Vec<Option<PathBuf>> = faces.iter().map(|f| self.has(f)).collect();
        if present.iter().all(Option::is_some) {
            let faces: [PathBuf; 6] =
                std::array::from_fn(|k| present[k].clone().unwrap_or_default());
            return Lookup::Found(Panorama::Skybox(Box::new(faces)));
        }
        if let Some(p) = self.has(&skybox.join(format!("{view}_skybox_small.jpg"))) {
            return Lookup::Found(Panorama::SkyboxStrip(p));
        }
        if present.iter().any(Option::is_some) {
            let missing = faces
                .iter()
                .zip(&present)
                .filter(|(_, p)| p.is_none())
                .map(|(f, _)| self.scan_dir.join(f))
                .collect();
            return Lookup::Incomplete(missing);
        }
        Lookup::Missing
    }
}

/// Finds one view's panorama in a scan folder (lists the folder; use [`PanoramaFiles`]
/// for many views).
pub fn find_panorama(scan_dir: &Path, view: &str) -> std::io::Result<Lookup> {
    Ok(PanoramaFiles::list(scan_dir)?.find(view))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn touch(dir: &Path, rel: &str) {
        let p = dir.join(rel);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, b"x").unwrap();
    }

    #[test]
    fn finds_each_kind_in_priority_order() {
        let d = tempfile::tempdir().unwrap();
        let s = d.path();
        touch(s, "matterport_stitched_images/aaa.jpg");
        touch(s, "aaa_rgb.png");
        touch(s, "bbb_rgb.png");
        for k in 0..6 {
            touch(
                s,
                &format!("matterport_skybox_images/ccc_skybox{k}_sami.jpg"),
            );
        }
        touch(s, "matterport_skybox_images/ddd_skybox_small.jpg");
        for k in 0..3 {
            touch(
                s,
                &format!("matterport_skybox_images/eee_skybox{k}_sami.jpg"),
            );
        }
        let files = PanoramaFiles::list(s).unwrap();
        assert_eq!(
            files.find("aaa"),
            Lookup::Found(Panorama::Equirect(
                s.join("matterport_stitched_images/aaa.jpg")
            ))
        );
        assert_eq!(
            files.find("bbb"),
            Lookup::Found(Panorama::Equirect(s.join("bbb_rgb.png")))
        );
        match files.find("ccc") {
            Lookup::Found(Panorama::Skybox(faces)) => {
                assert_eq!(
                    faces[5],
                    s.join("matterport_skybox_images/ccc_skybox5_sami.jpg")
                )
            }
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            files.find("ddd"),
            Lookup::Found(Panorama::SkyboxStrip(_))
        ));
        match files.find("eee") {
            Lookup::Incomplete(missing) => assert_eq!(missing.len(), 3),
            other => panic!("{other:?}"),
        }
        assert_eq!(files.find("fff"), Lookup::Missing);
    }

    #[test]
    fn missing_scan_folder_is_empty_not_an_error() {
        let d = tempfile::tempdir().unwrap();
        let files = PanoramaFiles::list(&d.path().join("nope")).unwrap();
        assert_eq!(files.find("x"), Lookup::Missing);
    }
}
