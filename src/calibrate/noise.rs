//! Capture noise, estimated from the captures themselves.
//!
//! After rigid alignment, a point that no expression moves (the back of the head, the neck,
//! the ears: the rig's static points) differs between an expression's capture and the neutral
//! capture only by the two captures' noise: per coordinate ε_k − ε_0, of variance 2σ². So
//! σ̂ = 1.4826 · MAD / √2 over all those differences, the median absolute deviation being
//! robust to the few points that do move (mistakes, a static point that is not quite static).
//! A rig without static points uses, per expression, the points outside its mask instead.

use serde::Serialize;

/// The estimate.
#[derive(Clone, Debug, Serialize)]
pub struct NoiseEstimate {
    /// Standard deviation per coordinate, rig units.
    pub sigma: f64,
    /// Where it was measured: `static points` or `outside the masks`.
    pub source: String,
    /// Coordinate differences used.
    pub samples: usize,
}

/// σ̂ from `aligned` captures (flat xyz) against the capture `neutral`, on the points
/// `points[k]` of each capture k (the neutral's own entry is skipped). `None` without samples.
pub fn estimate(
    aligned: &[Vec<f64>],
    neutral: usize,
    points: &[&[usize]],
    source: &str,
) -> Option<NoiseEstimate> {
    let mut diffs: Vec<f64> = Vec::new();
    for (k, (cap, pts)) in aligned.iter().zip(points).enumerate() {
        if k == neutral {
            continue;
        }
        for &p in pts.iter() {
            for d in 0..3 {
                let x = cap[3 * p + d] - aligned[neutral][3 * p + d];
                if x.is_finite() {
                    diffs.push(x);
                }
            }
        }
    }
    if diffs.is_empty() {
        return None;
    }
    let samples = diffs.len();
    let med = median(&mut diffs);
    let mut dev: Vec<f64> = diffs.iter().map(|x| (x - med).abs()).collect();
    let mad = median(&mut dev);
    Some(NoiseEstimate {
        sigma: 1.4826 * mad / std::f64::consts::SQRT_2,
        source: source.into(),
        samples,
    })
}

fn median(x: &mut [f64]) -> f64 {
    let n = x.len();
    let (_, m, _) = x.select_nth_unstable_by(n / 2, f64::total_cmp);
    let m = *m;
    if n % 2 == 1 {
        m
    } else {
        let lower = x[..n / 2].iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        0.5 * (m + lower)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn recovers_gaussian_noise_and_ignores_moving_points() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let sigma = 0.02;
        let np = 4000;
        let gauss = |rng: &mut rand_chacha::ChaCha8Rng| -> f64 {
            let u1: f64 = rng.gen_range(f64::EPSILON..1.0);
            let u2: f64 = rng.gen_range(0.0..1.0);
            (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
        };
        let caps: Vec<Vec<f64>> = (0..6)
            .map(|k| {
                (0..3 * np)
                    .map(|i| {
                        // 5% of the points of every expression capture move a lot.
                        let moved = k > 0 && (i / 3) % 20 == 0;
                        sigma * gauss(&mut rng) + if moved { 1.0 } else { 0.0 }
                    })
                    .collect()
            })
            .collect();
        let all: Vec<usize> = (0..np).collect();
        let pts: Vec<&[usize]> = (0..6).map(|_| all.as_slice()).collect();
        let e = estimate(&caps, 0, &pts, "static points").unwrap();
        assert!(
            // The 5% moving points bias the MAD by about +6%.
            (e.sigma / sigma - 1.0).abs() < 0.1,
            "σ̂ = {} for σ = {sigma}",
            e.sigma
        );
        assert_eq!(e.samples, 5 * 3 * np);
        let none: Vec<&[usize]> = (0..6).map(|_| &all[..0]).collect();
        assert!(estimate(&caps, 0, &none, "x").is_none());
    }
}
