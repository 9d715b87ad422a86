//! How a panorama becomes the square images CLIP sees (`--view-mode`).
//!
//! A 2:1 equirectangular panorama does not fit CLIP's square input, so there are three ways:
//! - `pano`: the paper's choice, the whole panorama through the model's own preprocessing
//!   (shortest side resized, then the centre crop: about the middle 180° of heading);
//! - `squash`: the whole panorama resized to the model input, aspect ratio ignored;
//! - `crops:K:FOV`: K perspective views at headings 0, 360/K, ... with a horizontal field of
//!   view of FOV degrees (default `crops:4:90`); with skybox input and K = 4, FOV = 90, the
//!   four side faces themselves. A view then has K vectors, pooled at query time.
use std::fmt;
use std::str::FromStr;

/// A view mode (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ViewMode {
    /// Model preprocessing of the panorama (centre crop).
    Pano,
    /// The whole panorama resized to the input size.
    Squash,
    /// K perspective crops around the horizon.
    Crops {
        /// Number of crops.
        k: usize,
        /// Horizontal field of view of each crop, degrees.
        fov_deg: f64,
    },
}

impl ViewMode {
    /// Vectors per view.
    pub fn vectors_per_view(&self) -> usize {
        match self {
            ViewMode::Crops { k, .. } => *k,
            _ => 1,
        }
    }

    /// Headings (radians, 0 = the panorama's centre) of the crops.
    pub fn crop_headings(&self) -> Vec<f64> {
        match self {
            ViewMode::Crops { k, .. } => (0..*k)
                .map(|i| i as f64 * std::f64::consts::TAU / *k as f64)
                .collect(),
            _ => vec![],
        }
    }
}

impl fmt::Display for ViewMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ViewMode::Pano => write!(f, "pano"),
            ViewMode::Squash => write!(f, "squash"),
            ViewMode::Crops { k, fov_deg } => write!(f, "crops:{k}:{fov_deg}"),
        }
    }
}

impl FromStr for ViewMode {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let usage = "expected pano, squash or crops[:K[:FOV]] (e.g. crops:4:90)";
        let mut parts = s.split(':');
        match parts.next() {
            Some("pano") if parts.next().is_none() => Ok(ViewMode::Pano),
            Some("squash") if parts.next().is_none() => Ok(ViewMode::Squash),
            Some("crops") => {
                let k = match parts.next() {
                    None => 4,
                    Some(k) => k
                        .parse()
                        .map_err(|_| format!("crop count {k:?} is not a number; {usage}"))?,
                };
                let fov_deg = match parts.next() {
                    None => 90.0,
                    Some(f) => f
                        .parse()
                        .map_err(|_| format!("field of view {f:?} is not a number; {usage}"))?,
                };
                if parts.next().is_some()
                    || !(1..=64).contains(&k)
                    || !(fov_deg > 0.0 && fov_deg < 180.0)
                {
                    return Err(format!(
                        "{s:?}: K must be 1..=64 and FOV in (0, 180) degrees; {usage}"
                    ));
                }
                Ok(ViewMode::Crops { k, fov_deg })
            }
            _ => Err(format!("unknown view mode {s:?}: {usage}")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_prints_canonically() {
        assert_eq!("pano".parse::<ViewMode>().unwrap(), ViewMode::Pano);
        assert_eq!("squash".parse::<ViewMode>().unwrap().to_string(), "squash");
        assert_eq!(
            "crops".parse::<ViewMode>().unwrap().to_string(),
            "crops:4:90"
        );
        assert_eq!(
            "crops:6".parse::<ViewMode>().unwrap().to_string(),
            "crops:6:90"
        );
        assert_eq!(
            "crops:3:120"
                .parse::<ViewMode>()
                .unwrap()
                .vectors_per_view(),
            3
        );
        for bad in [
            "",
            "crop",
            "pano:2",
            "crops:0",
            "crops:x",
            "crops:4:200",
            "crops:4:90:1",
        ] {
            assert!(bad.parse::<ViewMode>().is_err(), "{bad}");
        }
    }
}
