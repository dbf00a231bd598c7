//! The neutral from every capture.
//!
//! A point that an expression does not move is a second capture of the neutral there: after
//! rigid alignment, capture k at point p is x_kp = n_p + d_kp + ε_kp, with n the performer's
//! neutral, d_kp the expression's displacement and ε the capture noise (σ per coordinate). So
//! the neutral capture alone, noise σ, is not the best estimate of n: every capture whose
//! template displacement at p is below the noise (‖d⁰_kp‖ ≤ σ, the template's d⁰ subtracted)
//! and whose point agrees with the neutral capture within the noise (‖x_kp − d⁰_kp − x_0p‖² ≤
//! [`AGREEMENT_CHI2`] · 2σ², the 99.9 % quantile of the χ²₃ such a difference follows when p is
//! static) is averaged in. A point pooled from m captures has noise σ/√m; the forehead, the
//! ears and the neck are static in most expressions, the mouth corners in the eye and brow
//! ones. The agreement test keeps out what the template does not predict: a mistake (a
//! control the performer moved without being asked) and a performer's expression that reaches
//! further than the template's. Unlike smoothing, this adds no bias: a pooled capture differs
//! from the neutral only by noise and by a displacement below the noise.

use serde::Serialize;

/// The χ²₃ quantile of the agreement test (99.9 %).
pub const AGREEMENT_CHI2: f64 = 16.27;

/// What the pooling did.
#[derive(Clone, Debug, Serialize)]
pub struct PooledNeutral {
    /// Captures averaged per point, mean over the points (1 = the neutral capture alone).
    pub mean_captures: f64,
    /// Per-coordinate noise of the pooled neutral, the root mean over points of σ²/m_p.
    pub sigma: f64,
    /// Point samples kept out by the agreement test.
    pub rejected: usize,
    /// The pooled neutral (flat xyz).
    #[serde(skip)]
    pub neutral: Vec<f64>,
}

/// Pools `aligned` captures (flat xyz) into the neutral: `neutral` is the index of the
/// neutral capture, `displacement[k]` the template's displacement R(c_k; θ0) − R(0; θ0) of
/// capture k (flat xyz, same size), `sigma` the capture noise. `None` at σ ≤ 0 (nothing to
/// average out).
pub fn pool(
    aligned: &[Vec<f64>],
    neutral: usize,
    displacement: &[Vec<f64>],
    sigma: f64,
) -> Option<PooledNeutral> {
    if sigma.is_nan()
        || sigma <= 0.0
        || aligned.len() != displacement.len()
        || neutral >= aligned.len()
    {
        return None;
    }
    let x0 = &aligned[neutral];
    let np = x0.len() / 3;
    let tol2 = sigma * sigma;
    let gate = AGREEMENT_CHI2 * 2.0 * sigma * sigma;
    let mut out = x0.clone();
    let mut rejected = 0;
    let (mut captures, mut inv) = (0.0, 0.0);
    for p in 0..np {
        let mut sum = [x0[3 * p], x0[3 * p + 1], x0[3 * p + 2]];
        let mut m = 1usize;
        for (k, (x, d)) in aligned.iter().zip(displacement).enumerate() {
            if k == neutral {
                continue;
            }
            let dp = &d[3 * p..3 * p + 3];
            if dp.iter().map(|v| v * v).sum::<f64>() > tol2 {
                continue;
            }
            let y = [x[3 * p] - dp[0], x[3 * p + 1] - dp[1], x[3 * p + 2] - dp[2]];
            let dist2: f64 = (0..3).map(|i| (y[i] - x0[3 * p + i]).powi(2)).sum();
            if dist2.is_nan() || dist2 > gate {
                rejected += 1;
                continue;
            }
            (0..3).for_each(|i| sum[i] += y[i]);
            m += 1;
        }
        (0..3).for_each(|i| out[3 * p + i] = sum[i] / m as f64);
        captures += m as f64;
        inv += 1.0 / m as f64;
    }
    let npf = np.max(1) as f64;
    Some(PooledNeutral {
        mean_captures: captures / npf,
        sigma: sigma * (inv / npf).sqrt(),
        rejected,
        neutral: out,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Static points average down to σ/√K; a moved point (a mistake) stays the neutral
    /// capture's; a point the template moves is not pooled.
    #[test]
    fn static_points_average_and_moved_points_are_kept_out() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let (np, k, sigma) = (2000, 9, 0.02);
        let mut gauss = || -> f64 {
            let u1: f64 = rng.gen_range(f64::EPSILON..1.0);
            let u2: f64 = rng.gen_range(0.0..1.0);
            (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
        };
        let truth: Vec<f64> = (0..3 * np).map(|i| (i as f64 * 0.37).sin()).collect();
        let mut displacement = vec![vec![0.0; 3 * np]; k];
        // Capture 1 is asked to move the first 100 points (the template says so).
        for v in displacement[1][..300].iter_mut() {
            *v = 1.0;
        }
        let aligned: Vec<Vec<f64>> = (0..k)
            .map(|c| {
                (0..3 * np)
                    .map(|i| {
                        let mut x = truth[i] + sigma * gauss() + displacement[c][i];
                        // Capture 2 makes a mistake on points 100..200 the template does not
                        // predict.
                        if c == 2 && (300..600).contains(&i) {
                            x += 0.5;
                        }
                        x
                    })
                    .collect()
            })
            .collect();
        let pooled = pool(&aligned, 0, &displacement, sigma).unwrap();
        let rmse = |range: std::ops::Range<usize>, x: &[f64]| {
            (range
                .clone()
                .map(|i| (x[i] - truth[i]).powi(2))
                .sum::<f64>()
                / range.len() as f64)
                .sqrt()
        };
        let raw = rmse(600..3 * np, &aligned[0]);
        let got = rmse(600..3 * np, &pooled.neutral);
        assert!((raw / sigma - 1.0).abs() < 0.05, "raw {raw}");
        assert!(
            (got / (sigma / (k as f64).sqrt()) - 1.0).abs() < 0.1,
            "pooled {got}"
        );
        // The mistaken points pool the 8 other captures (not capture 2); the template-moved
        // ones the 8 captures other than 1. Both stay unbiased at σ/√8.
        assert!(rmse(0..600, &pooled.neutral) < 1.2 * sigma / 8f64.sqrt());
        // 100 mistaken points, and about 0.1 % of the 14,000 static samples by chance.
        assert!((100..130).contains(&pooled.rejected), "{}", pooled.rejected);
        assert!(pooled.mean_captures > 8.85 && pooled.mean_captures < 8.9);
        assert!((pooled.sigma / (sigma / 8.9f64.sqrt()) - 1.0).abs() < 0.01);
        assert!(pool(&aligned, 0, &displacement, 0.0).is_none());
    }
}
