//! The reformulated Broyden estimate of ∂v̂/∂θ for black-box trackers (Section 2, Eq. 1-4).
//!
//! The estimate B ≈ ∂v̂/∂θ (M × P_sub) is kept in low-rank form B = Σ_k u_k w_kᵀ. One update
//! along a unit direction d (Eq. 3) adds the rank-one correction
//! ((v̂(θ + s d) − v̂(θ))/s − B d) dᵀ, after which B d equals the finite difference (Eq. 4). The
//! step s of each direction is chosen where the finite difference is least sensitive to s
//! (the L_Δ criterion of Section 3.6). Estimates are warm-started from the previous
//! optimisation step by keeping the factors; [`LowRank::compress`] caps the rank by an exact
//! truncated SVD of the factors.

use crate::error::Result;
use crate::linalg;
use faer::Mat;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// B = Σ_k u_k w_kᵀ with u_k ∈ R^M, w_k ∈ R^P.
#[derive(Clone, Debug, Default)]
pub struct LowRank {
    /// Output-side factors (length M each).
    pub u: Vec<Vec<f64>>,
    /// Parameter-side factors (length P each).
    pub w: Vec<Vec<f64>>,
}

impl LowRank {
    /// The zero estimate (the paper's initial guess).
    pub fn zero() -> Self {
        LowRank::default()
    }
    /// Rank (number of terms).
    pub fn rank(&self) -> usize {
        self.u.len()
    }
    /// B d (length M); `m` is M, for the zero estimate.
    pub fn apply(&self, d: &[f64], m: usize) -> Vec<f64> {
        let mut out = vec![0.0; m];
        for (u, w) in self.u.iter().zip(&self.w) {
            linalg::axpy(linalg::dot(w, d), u, &mut out);
        }
        out
    }
    /// Bᵀλ (length P). The zero estimate gives an empty vector's worth of zeros via `p`.
    pub fn vjp_len(&self, lambda: &[f64], p: usize) -> Vec<f64> {
        let mut out = vec![0.0; p];
        for (u, w) in self.u.iter().zip(&self.w) {
            linalg::axpy(linalg::dot(u, lambda), w, &mut out);
        }
        out
    }
    /// Bᵀλ, with P taken from the factors (empty when the estimate is zero).
    pub fn vjp(&self, lambda: &[f64]) -> Vec<f64> {
        let p = self.w.first().map_or(0, |w| w.len());
        self.vjp_len(lambda, p)
    }
    /// ‖B‖²_F = Σ_jk (u_j·u_k)(w_j·w_k).
    pub fn frob2(&self) -> f64 {
        let r = self.rank();
        let mut s = 0.0;
        for j in 0..r {
            for k in 0..r {
                s += linalg::dot(&self.u[j], &self.u[k]) * linalg::dot(&self.w[j], &self.w[k]);
            }
        }
        s
    }
    /// Dense M×P matrix (for diagnostics on small problems only).
    pub fn dense(&self, m: usize, p: usize) -> Mat<f64> {
        let mut b = Mat::<f64>::zeros(m, p);
        for (u, w) in self.u.iter().zip(&self.w) {
            for j in 0..p {
                for i in 0..m {
                    b[(i, j)] += u[i] * w[j];
                }
            }
        }
        b
    }
    /// One secant update along the unit direction `d` with finite difference `fd` ≈ ∂v̂/∂θ·d
    /// (Eq. 3): B ← B + (fd − B d) dᵀ.
    pub fn update(&mut self, d: &[f64], fd: &[f64]) {
        self.secant(d, fd, d.to_vec());
    }
    /// B ← B + (fd − B·step) wᵀ: [`update`](Self::update) where the step taken and the
    /// parameter-side factor differ (a step in other units, [`Estimator::in_units`]).
    fn secant(&mut self, step: &[f64], fd: &[f64], w: Vec<f64>) {
        let bs = self.apply(step, fd.len());
        self.u.push(linalg::sub(fd, &bs));
        self.w.push(w);
    }
    /// B·diag(u), or B·diag(1/u) with `divide`: every parameter-side factor scaled entrywise.
    fn scale_columns(&mut self, u: &[f64], divide: bool) {
        for w in &mut self.w {
            for (x, u) in w.iter_mut().zip(u) {
                *x = if divide { *x / u } else { *x * u };
            }
        }
    }
    /// Caps the rank at `max_rank` by the best rank-`max_rank` approximation (exact SVD of the
    /// small core after QR of both factor blocks).
    pub fn compress(&mut self, max_rank: usize) {
        let r = self.rank();
        if r <= max_rank {
            return;
        }
        let m = self.u[0].len();
        let p = self.w[0].len();
        let um = Mat::from_fn(m, r, |i, k| self.u[k][i]);
        let wm = Mat::from_fn(p, r, |i, k| self.w[k][i]);
        let qu = um.qr();
        let qw = wm.qr();
        let (qu_q, ru) = (qu.compute_thin_Q(), qu.thin_R().to_owned());
        let (qw_q, rw) = (qw.compute_thin_Q(), qw.thin_R().to_owned());
        let core = &ru * rw.transpose();
        let Ok(svd) = core.svd() else { return };
        let s = svd.S().column_vector();
        let keep = max_rank.min(s.nrows());
        let left = &qu_q * svd.U();
        let right = &qw_q * svd.V();
        self.u = (0..keep)
            .map(|k| (0..left.nrows()).map(|i| left[(i, k)] * s[k]).collect())
            .collect();
        self.w = (0..keep)
            .map(|k| (0..right.nrows()).map(|i| right[(i, k)]).collect())
            .collect();
    }
}

/// The default step grid of Section 3.6: 1e-7, 1e-6, …, 1e2.
pub fn default_steps() -> Vec<f64> {
    (-7..=2).map(|e| 10f64.powi(e)).collect()
}

/// L_Δ(s) for every s of the grid: the sum of the distances of the finite difference at s to
/// those at its lower and higher neighbours (one neighbour at the ends).
pub fn l_delta(fds: &[Vec<f64>]) -> Vec<f64> {
    let k = fds.len();
    (0..k)
        .map(|i| {
            let mut s = 0.0;
            if i > 0 {
                s += linalg::norm(&linalg::sub(&fds[i], &fds[i - 1]));
            }
            if i + 1 < k {
                s += linalg::norm(&linalg::sub(&fds[i], &fds[i + 1]));
            }
            if k > 2 && (i == 0 || i + 1 == k) {
                // One neighbour only: count it twice so the ends are not favoured.
                s *= 2.0;
            }
            s
        })
        .collect()
}

/// Finite differences of `vhat` along `d` for each step of `steps`, and the index of the step
/// with the smallest L_Δ. `vhat(s)` returns v̂(θ + s·d); `v0` = v̂(θ).
pub fn finite_differences(
    v0: &[f64],
    steps: &[f64],
    mut vhat: impl FnMut(f64) -> Result<Vec<f64>>,
) -> Result<(Vec<Vec<f64>>, Vec<f64>, usize)> {
    let mut fds = Vec::with_capacity(steps.len());
    for &s in steps {
        let v = vhat(s)?;
        fds.push(
            v.iter()
                .zip(v0)
                .map(|(a, b)| (a - b) / s)
                .collect::<Vec<f64>>(),
        );
    }
    let ld = l_delta(&fds);
    let best = if steps.len() == 1 {
        0
    } else {
        ld.iter()
            .enumerate()
            .filter(|(_, x)| x.is_finite())
            .min_by(|a, b| a.1.total_cmp(b.1))
            .map_or(steps.len() / 2, |(i, _)| i)
    };
    Ok((fds, ld, best))
}

/// How update directions are chosen.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Directions {
    /// k random unit directions per optimisation step.
    Random(usize),
    /// One direction along the current (estimated) steepest-descent direction.
    SteepestDescent,
}

impl Directions {
    /// The update directions of one optimisation step in a parameter space of dimension `p`:
    /// k unit directions from `stream`, or the unit steepest-descent direction −g/‖g‖ of the
    /// gradient `predicted` with the current estimates (none when it is zero).
    pub fn pick(
        &self,
        stream: &mut DirectionStream,
        p: usize,
        predicted: impl FnOnce() -> Result<Vec<f64>>,
    ) -> Result<Vec<Vec<f64>>> {
        Ok(match self {
            Directions::Random(k) => (0..*k).map(|_| stream.next_unit(p)).collect(),
            Directions::SteepestDescent => {
                let g = predicted()?;
                let nrm = linalg::norm(&g);
                if nrm > 0.0 {
                    vec![g.iter().map(|x| -x / nrm).collect()]
                } else {
                    Vec::new()
                }
            }
        })
    }
}

/// One Broyden estimate B ≈ ∂v̂/∂θ and how it is updated (Eq. 3): the steps s tried per
/// direction (chosen by L_Δ, Section 3.6) and the rank cap. Fine-tuning and `paper linear`
/// both update their estimates through [`Estimator::update`].
///
/// With units u ([`Estimator::in_units`], θ = u ⊙ y: the rig's length unit on the entries
/// that are lengths) the directions, the steps and the rank cap work in the unitless y, as
/// the fine-tuning descent does, so a rig in metres gets the estimate of the same rig in cm;
/// `b` is kept as ∂v̂/∂θ = (∂v̂/∂y)·diag(1/u), ready for Bᵀλ.
#[derive(Clone, Debug)]
pub struct Estimator {
    /// The estimate B (zero at first, the paper's initial guess).
    pub b: LowRank,
    steps: Vec<f64>,
    keep_step: bool,
    max_rank: usize,
    /// u, None when every entry's unit is 1.
    unit: Option<Vec<f64>>,
}

impl Estimator {
    /// The zero estimate, updated with the steps of `steps`; with `keep_step` the step chosen
    /// at the first update is the only one tried afterwards. [`LowRank::compress`] caps the
    /// rank at `max_rank` after every update.
    pub fn new(steps: Vec<f64>, keep_step: bool, max_rank: usize) -> Self {
        Estimator {
            b: LowRank::zero(),
            steps,
            keep_step,
            max_rank,
            unit: None,
        }
    }

    /// The estimator over parameters of units `u` (see the type's docs); all 1 changes
    /// nothing, bit for bit.
    pub fn in_units(mut self, u: Vec<f64>) -> Self {
        self.unit = (!u.iter().all(|&x| x == 1.0)).then_some(u);
        self
    }

    /// u ⊙ `v`: the move in θ of a direction in y, and ∂ℓ/∂y of a gradient ∂ℓ/∂θ (`v` itself
    /// without units).
    pub fn times_units(&self, mut v: Vec<f64>) -> Vec<f64> {
        if let Some(u) = &self.unit {
            v.iter_mut().zip(u).for_each(|(x, u)| *x *= u);
        }
        v
    }

    /// Eq. 3 along each unit direction of `dirs` (in y) in turn, then the rank cap:
    /// `vhat(i, s)` is v̂(θ + s·u ⊙ dirs[i]) ([`Estimator::times_units`]) and `v0` is v̂(θ);
    /// the finite difference of the step with the smallest L_Δ is used. Returns L_Δ(s) per
    /// direction. Every finite difference is formed before the estimate changes, so on an
    /// error of `vhat` it is left as it was.
    pub fn update(
        &mut self,
        dirs: &[Vec<f64>],
        v0: &[f64],
        mut vhat: impl FnMut(usize, f64) -> Result<Vec<f64>>,
    ) -> Result<Vec<Vec<f64>>> {
        let mut steps = self.steps.clone();
        let mut found = Vec::with_capacity(dirs.len());
        for i in 0..dirs.len() {
            let (mut fds, ld, best) = finite_differences(v0, &steps, |s| vhat(i, s))?;
            if self.keep_step {
                steps = vec![steps[best]];
            }
            found.push((fds.swap_remove(best), ld));
        }
        self.steps = steps;
        let mut lds = Vec::with_capacity(dirs.len());
        for (d, (fd, ld)) in dirs.iter().zip(found) {
            match &self.unit {
                None => self.b.update(d, &fd),
                // B_y ← B_y + (fd − B_y d) dᵀ, kept as B_θ = B_y·diag(1/u).
                Some(u) => self.b.secant(
                    &self.times_units(d.clone()),
                    &fd,
                    d.iter().zip(u).map(|(x, u)| x / u).collect(),
                ),
            }
            lds.push(ld);
        }
        match &self.unit {
            None => self.b.compress(self.max_rank),
            Some(u) => {
                // The rank cap in y (the truncation depends on the metric): B_y = B_θ·diag(u).
                self.b.scale_columns(u, false);
                self.b.compress(self.max_rank);
                self.b.scale_columns(u, true);
            }
        }
        Ok(lds)
    }
}

/// Options of the Broyden estimator.
#[derive(Clone, Debug)]
pub struct BroydenOptions {
    /// Direction choice (default: steepest descent, the paper's best).
    pub directions: Directions,
    /// Steps s tried per direction (default [`default_steps`]; one entry = fixed step).
    pub steps: Vec<f64>,
    /// Rank cap of each estimate (default 32).
    pub max_rank: usize,
    /// Seed of the random directions (default 0).
    pub seed: u64,
}

impl Default for BroydenOptions {
    fn default() -> Self {
        BroydenOptions {
            directions: Directions::SteepestDescent,
            steps: default_steps(),
            max_rank: 32,
            seed: 0,
        }
    }
}

/// A deterministic stream of random unit directions.
pub struct DirectionStream {
    rng: ChaCha8Rng,
}

impl DirectionStream {
    /// A stream from `seed`.
    pub fn new(seed: u64) -> Self {
        DirectionStream {
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }
    /// The next unit direction of dimension p (Gaussian via Box-Muller, normalised).
    pub fn next_unit(&mut self, p: usize) -> Vec<f64> {
        let mut d: Vec<f64> = (0..p)
            .map(|_| {
                let u1: f64 = self.rng.gen_range(f64::EPSILON..1.0);
                let u2: f64 = self.rng.gen_range(0.0..1.0);
                (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
            })
            .collect();
        let nrm = linalg::norm(&d).max(1e-300);
        d.iter_mut().for_each(|v| *v /= nrm);
        d
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn update_satisfies_secant_equation_and_compress_is_exact() {
        let mut b = LowRank::zero();
        let mut ds = DirectionStream::new(1);
        let truth = |d: &[f64]| -> Vec<f64> { vec![d[0] + 2.0 * d[1], -d[2], 3.0 * d[3] - d[0]] };
        for _ in 0..6 {
            let d = ds.next_unit(4);
            let fd = truth(&d);
            b.update(&d, &fd);
            // Eq. 4: B d = finite difference.
            let bd = b.apply(&d, 3);
            assert!(linalg::norm(&linalg::sub(&bd, &fd)) < 1e-12);
        }
        let dense = b.dense(3, 4);
        let mut c = b.clone();
        c.compress(3);
        assert_eq!(c.rank(), 3);
        let dc = c.dense(3, 4);
        // Rank of B is ≤ 3 (M = 3), so the compression is lossless.
        assert!(
            linalg::frob2(&(&dense - &dc)) < 1e-20,
            "{:?}",
            linalg::frob2(&(&dense - &dc))
        );
        assert!((c.frob2() - linalg::frob2(&dense)).abs() < 1e-10);
        // After enough random directions the estimate approaches the truth.
        let truth_m = Mat::from_fn(3, 4, |i, j| {
            let mut e = vec![0.0; 4];
            e[j] = 1.0;
            truth(&e)[i]
        });
        for _ in 0..200 {
            let d = ds.next_unit(4);
            c.update(&d, &truth(&d));
            c.compress(4);
        }
        assert!(linalg::frob2(&(&c.dense(3, 4) - &truth_m)) < 1e-8);
    }

    #[test]
    fn step_choice_avoids_roundoff_and_truncation() {
        // v̂(s) = sin(θ + s): FD error is truncation at large s, round-off at tiny s.
        let v0 = vec![0.3f64.sin()];
        let (fds, ld, best) =
            finite_differences(&v0, &default_steps(), |s| Ok(vec![(0.3 + s).sin()])).unwrap();
        assert_eq!(ld.len(), 10);
        let s = default_steps()[best];
        assert!((1e-7..=1e-2).contains(&s), "chose s = {s}");
        assert!((fds[best][0] - 0.3f64.cos()).abs() < 1e-4);
    }

    #[test]
    fn an_estimate_in_unitless_coordinates_acts_the_same_in_theta() {
        // v̂(θ) = Aθ. An estimator in units u, updated along unit directions d in y (θ moves
        // by s·u ⊙ d), holds B_θ: B_θ(u ⊙ y) equals the estimate made without units of the
        // map y ↦ A(u ⊙ y) at y, and Bᵀλ picks up 1/u. The rank cap (2 of 3 updates) works
        // in y, so the two agree after it too.
        let u = [0.01, 0.01, 1.0, 2.0];
        let a = |t: &[f64]| vec![t[0] - t[3], 2.0 * t[1] + t[2]];
        let mut with = Estimator::new(vec![1e-3], false, 2).in_units(u.to_vec());
        let mut plain = Estimator::new(vec![1e-3], false, 2);
        let mut ds = DirectionStream::new(3);
        let v0 = vec![0.0, 0.0];
        for _ in 0..3 {
            let d = vec![ds.next_unit(4)];
            let moved = with.times_units(d[0].clone());
            with.update(&d, &v0, |_, s| {
                Ok(a(&moved.iter().map(|x| s * x).collect::<Vec<_>>()))
            })
            .unwrap();
            plain
                .update(&d, &v0, |_, s| {
                    Ok(a(&moved.iter().map(|x| s * x).collect::<Vec<_>>()))
                })
                .unwrap();
        }
        assert_eq!(with.b.rank(), 2);
        let y = [0.3, -1.0, 0.5, 0.2];
        let theta: Vec<f64> = y.iter().zip(&u).map(|(y, u)| y * u).collect();
        let (by, bt) = (plain.b.apply(&y, 2), with.b.apply(&theta, 2));
        assert!(
            linalg::norm(&linalg::sub(&by, &bt)) < 1e-9,
            "{by:?} vs {bt:?}"
        );
        let lambda = [0.7, -0.4];
        let (gy, gt) = (plain.b.vjp(&lambda), with.b.vjp(&lambda));
        for i in 0..4 {
            assert!((gy[i] / u[i] - gt[i]).abs() < 1e-7 * (gy[i] / u[i]).abs().max(1.0));
        }
        // Without units the estimator is the plain one, bit for bit.
        let e = Estimator::new(vec![1e-3], false, 2).in_units(vec![1.0; 4]);
        assert_eq!(e.times_units(y.to_vec()), y.to_vec());
    }
}
