//! Frames like a performance, made of the captures, to judge whether a stage's gain on the
//! Simon-Says captures carries over to takes the captures never showed.
//!
//! A stage lowers the control error on the very captures it trains on; on a rig calibrated to
//! those captures that error is dominated by the few the rig cannot explain (a mistake, a
//! combination corrective), and a θ_T that fits them can track everything else worse. A take
//! holds the same performer's expressions at other strengths and in combinations. So the
//! validation frames are the captures blended with the neutral capture at half strength and
//! sums of two captures of different controls at random strengths in [0.3, 0.9], each with its
//! target (the blend or sum of the captures' c⁺); the validation error is the mean absolute
//! control error over them. Deterministic (a fixed seed).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Frames and their target controls.
#[derive(Clone, Debug, Default)]
pub struct Validation {
    /// Geometry per frame.
    pub frames: Vec<Vec<f64>>,
    /// Target controls per frame.
    pub targets: Vec<Vec<f64>>,
}

/// Pairs of captures summed per capture (the frames are about 1 + this per capture).
const PAIRS_PER_CAPTURE: usize = 1;

impl Validation {
    /// The validation frames of `captures` (one per expression, aligned to the rig's frame)
    /// with their `c_plus`; `neutral` is the index of the neutral capture. Empty without one.
    pub fn new(captures: &[Vec<f64>], c_plus: &[Vec<f64>], neutral: Option<usize>) -> Self {
        let Some(k0) = neutral else {
            return Validation::default();
        };
        let n0 = &captures[k0];
        let moving: Vec<usize> = (0..captures.len())
            .filter(|&k| k != k0 && c_plus[k].iter().any(|c| *c != 0.0))
            .collect();
        let mut out = Validation::default();
        let mut push = |parts: &[(usize, f64)]| {
            let mut v = n0.clone();
            let mut t = vec![0.0; c_plus[0].len()];
            for &(k, a) in parts {
                for (x, (c, n)) in v.iter_mut().zip(captures[k].iter().zip(n0)) {
                    *x += a * (c - n);
                }
                for (y, c) in t.iter_mut().zip(&c_plus[k]) {
                    *y += a * c;
                }
            }
            out.frames.push(v);
            out.targets.push(t);
        };
        for &k in &moving {
            push(&[(k, 0.5)]);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(0x7a11);
        if moving.len() >= 2 {
            for _ in 0..PAIRS_PER_CAPTURE * moving.len() {
                let a = moving[rng.gen_range(0..moving.len())];
                let b = moving[rng.gen_range(0..moving.len())];
                let disjoint = c_plus[a]
                    .iter()
                    .zip(&c_plus[b])
                    .all(|(x, y)| *x == 0.0 || *y == 0.0);
                if a == b || !disjoint {
                    continue;
                }
                let (sa, sb) = (rng.gen_range(0.3..0.9), rng.gen_range(0.3..0.9));
                push(&[(a, sa), (b, sb)]);
            }
        }
        out
    }

    /// Whether there is anything to validate on.
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Mean absolute control error of `tracked` (one per frame; None: the tracker failed,
    /// left out) against the targets.
    pub fn error(&self, tracked: &[Option<Vec<f64>>]) -> f64 {
        let (mut sum, mut count) = (0.0, 0usize);
        for (t, target) in tracked.iter().zip(&self.targets) {
            if let Some(c) = t {
                sum += c
                    .iter()
                    .zip(target)
                    .map(|(a, b)| (a - b).abs())
                    .sum::<f64>();
                count += target.len();
            }
        }
        if count == 0 {
            f64::NAN
        } else {
            sum / count as f64
        }
    }
}
