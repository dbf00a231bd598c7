//! What a camera sees of a synthetic performance: a landmark set and a webcam-like camera for
//! a rig ([`default_view`]) and landmark takes with pixel noise ([`observe`]).

use super::gaussian;
use crate::rig::{Camera, LandmarkRig, LandmarkSet, Rig, RigExt};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Landmarks of a rig that ships no set: this many, spread over the points that move.
pub const SPREAD_LANDMARKS: usize = 68;

/// Pixel noise of the synthetic landmark takes (standard deviation, px).
pub const PIXEL_NOISE: f64 = 0.5;

/// Width and height of the synthetic camera's image (px).
pub const IMAGE: [f64; 2] = [1280.0, 720.0];

/// The synthetic camera's focal length (px).
pub const FOCAL: f64 = 1000.0;

/// The view of a rig a synthetic video sees: `set` (the rig's own landmarks, e.g. ICT's 68;
/// None: [`SPREAD_LANDMARKS`] spread over its moving points) through a frontal camera
/// ([`Camera::frontal`], focal [`FOCAL`] px) placed so that the landmarks span 40% of the
/// image height.
pub fn default_view(
    rig: &dyn Rig,
    theta: &[f64],
    set: Option<LandmarkSet>,
) -> (LandmarkSet, Camera) {
    let set = set.unwrap_or_else(|| LandmarkSet::spread(rig, theta, SPREAD_LANDMARKS));
    let pts = set.gather(&rig.rest(theta));
    let k = set.len() as f64;
    let center = [0, 1, 2].map(|d| pts.iter().skip(d).step_by(3).sum::<f64>() / k);
    let ext = crate::linalg::extent3(&pts);
    let size = ext[0].max(ext[1]).max(1e-9);
    let distance = FOCAL * size / (0.4 * IMAGE[1]);
    (set, Camera::frontal(center, distance, FOCAL, IMAGE))
}

/// The pixels (F × 2K) of mesh frames seen by `view`, with Gaussian pixel noise of standard
/// deviation `pixel_noise` (seeded).
pub fn observe(
    view: &LandmarkRig,
    frames: &[Vec<f64>],
    pixel_noise: f64,
    seed: u64,
) -> Vec<Vec<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    frames
        .iter()
        .map(|f| {
            let mut px = view.pixels_of(&view.observe(f));
            if pixel_noise > 0.0 {
                for x in px.iter_mut() {
                    *x += pixel_noise * gaussian(&mut rng);
                }
            }
            px
        })
        .collect()
}
