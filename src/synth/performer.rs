//! The hidden performer: a face that a rig of the framework cannot reproduce exactly.
//!
//! The true geometry of controls c is
//!
//!   v*(c) = R(f(M c); θ*) + δ_identity + Σ_j f_j(M c) D_j + Σ_(i,j) κ_ij c_i c_j S*_j ⊙ w_ij,
//!
//! with θ* the rig's parameters with each control's blocks scaled (a different motion
//! signature), M a mixing of controls of the same region, f per-control response curves
//! c^γ, δ_identity a change of the neutral, D_j the performer's own version of shape j (a
//! share of other shapes on the points shape j moves), and combination correctives κ_ij on
//! the points two shapes both move (S*_j = R(e_j; θ*) − R(0; θ*)). Everything is built from
//! [`Rig`] products, so it works for every framework. Deterministic per seed.
//!
//! Two profiles ([`Profile`]): `hard` (the default) follows what real performers do (the
//! held-out performers of issue 35): shapes ±25% in scale plus ±20% of two other shapes on
//! their own moving points, responses c^γ with γ ∈ [0.7, 1.5], about 60 pairwise correctives
//! of ±30% between overlapping shapes, mistakes in a quarter of the captures of every kind
//! ([`super::MistakeKind`]). `classic` is the earlier generator: mixing only within a region,
//! γ ∈ [1/1.3, 1.3], 6 correctives anywhere, three mistakes of another region.

use super::mistakes::MistakeOptions;
use super::{face_size, Profile};
use crate::error::{Error, Result};
use crate::expressions::region_of_control;
use crate::linalg;
use crate::rig::{Rig, RigExt};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

/// How different the performer is from the rig.
#[derive(Clone, Debug, Serialize)]
pub struct SynthOptions {
    /// Seed (default 1).
    pub seed: u64,
    /// The profile the defaults came from.
    pub profile: Profile,
    /// Per-control scale of the motion signature: θ* blocks × U(1 − s, 1 + s) (0.25).
    pub scale_spread: f64,
    /// Mixing between controls of one region (classic 0.15, hard 0).
    pub mixing: f64,
    /// Other shapes mixed into each shape on the points it moves (hard 2, classic 0).
    pub cross_shapes: usize,
    /// Their strength: ± this share of each other shape, scaled to the shape's own size (hard
    /// 0.2).
    pub cross_strength: f64,
    /// Response-curve exponents f(c) = c^γ, γ uniform in [lo, hi] (hard [0.7, 1.5], classic
    /// [1/1.3, 1.3]).
    pub response: [f64; 2],
    /// Number of combination correctives (hard 60, classic 6).
    pub correctives: usize,
    /// Strength of the correctives (0.3).
    pub corrective_strength: f64,
    /// Correctives only between shapes that move common points, on those points (hard), or
    /// between any two controls with a fixed per-point weight (classic).
    pub overlapping_correctives: bool,
    /// Identity change amplitude relative to the face size (default 0.02).
    pub identity: f64,
    /// Capture noise (standard deviation, rig units; default 0.005, i.e. 0.005 cm on a rig in
    /// cm: [`SynthOptions::for_rig`] gives 0.005·s on a rig of length scale s,
    /// [`crate::rig::units`]).
    pub noise: f64,
    /// Rigid head motion of captures: max rotation in degrees (default 2) and translation
    /// relative to the face size (default 0.02).
    pub head_rotation_deg: f64,
    /// Relative translation.
    pub head_translation: f64,
    /// The mistakes the performer makes in the captures.
    pub mistakes: MistakeOptions,
}

impl Default for SynthOptions {
    fn default() -> Self {
        SynthOptions::of_profile(Profile::Hard)
    }
}

impl SynthOptions {
    /// The defaults of a profile.
    pub fn of_profile(profile: Profile) -> Self {
        let base = SynthOptions {
            seed: 1,
            profile,
            scale_spread: 0.25,
            mixing: 0.0,
            cross_shapes: 2,
            cross_strength: 0.2,
            response: [0.7, 1.5],
            correctives: 60,
            corrective_strength: 0.3,
            overlapping_correctives: true,
            identity: 0.02,
            noise: 0.005,
            head_rotation_deg: 2.0,
            head_translation: 0.02,
            mistakes: MistakeOptions::of_profile(profile),
        };
        match profile {
            Profile::Hard => base,
            Profile::Classic => SynthOptions {
                mixing: 0.15,
                cross_shapes: 0,
                response: [1.0 / 1.3, 1.3],
                correctives: 6,
                overlapping_correctives: false,
                ..base
            },
        }
    }
    /// The defaults for `rig`: the noise 0.005·s rig units, s the rig's length scale
    /// ([`crate::rig::units`]); the other lengths are relative to the face already.
    pub fn for_rig(rig: &dyn Rig) -> SynthOptions {
        SynthOptions::for_rig_profile(rig, Profile::Hard)
    }
    /// [`SynthOptions::for_rig`] from another profile's defaults.
    pub fn for_rig_profile(rig: &dyn Rig, profile: Profile) -> SynthOptions {
        let d = SynthOptions::of_profile(profile);
        SynthOptions {
            noise: crate::rig::units::Length {
                scale: rig.length_scale(),
            }
            .apply(d.noise, 1),
            ..d
        }
    }
}

/// A vector stored on its nonzero entries.
#[derive(Clone, Debug, Default)]
pub(crate) struct Sparse {
    idx: Vec<u32>,
    val: Vec<f64>,
}

impl Sparse {
    fn from_dense(d: &[f64]) -> Sparse {
        let mut s = Sparse::default();
        for (i, &x) in d.iter().enumerate() {
            if x != 0.0 {
                s.idx.push(i as u32);
                s.val.push(x);
            }
        }
        s
    }
    /// y += a · self.
    fn axpy_into(&self, a: f64, y: &mut [f64]) {
        for (&i, &x) in self.idx.iter().zip(&self.val) {
            y[i as usize] += a * x;
        }
    }
}

/// A hidden true face. See the module docs.
#[derive(Clone, Debug, Serialize)]
pub struct Performer {
    /// θ* (the true parameters).
    pub theta: Vec<f64>,
    /// Row-major n×n control mixing M.
    pub mixing: Vec<f64>,
    /// Response exponents γ_j.
    pub gamma: Vec<f64>,
    /// (i, j, κ) correctives.
    pub correctives: Vec<(usize, usize, f64)>,
    /// (j, p, a): shape j holds a share a of shape p (scaled to shape j's largest
    /// displacement) on the points shape j moves.
    pub cross: Vec<(usize, usize, f64)>,
    /// Identity offset of the neutral (length M).
    #[serde(skip)]
    pub identity: Vec<f64>,
    /// D_j per control.
    #[serde(skip)]
    cross_delta: Vec<Sparse>,
    /// κ S*_j ⊙ w_ij per corrective.
    #[serde(skip)]
    corrective_delta: Vec<Sparse>,
}

/// Per point of a shape (outputs `dim` per point): its displacement's length.
fn point_norms(d: &[f64], dim: usize) -> Vec<f64> {
    d.chunks_exact(dim)
        .map(|x| x.iter().map(|v| v * v).sum::<f64>().sqrt())
        .collect()
}

/// The soft mask of a shape's moving points: 1 where it moves by at least a tenth of its
/// largest displacement, falling linearly to 0 where it does not move.
fn own_points(norms: &[f64]) -> Vec<f64> {
    let mx = norms.iter().cloned().fold(0.0, f64::max);
    norms
        .iter()
        .map(|&x| {
            if mx > 0.0 {
                (x / (0.1 * mx)).min(1.0)
            } else {
                0.0
            }
        })
        .collect()
}

/// Points two soft masks share (∑ of the products).
fn overlap(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

impl Performer {
    /// A performer for `rig`; `identity` replaces the smooth random neutral change by a given
    /// neutral (same point count).
    pub fn new(rig: &dyn Rig, identity: Option<&[f64]>, o: &SynthOptions) -> Result<Performer> {
        let mut rng = ChaCha8Rng::seed_from_u64(o.seed);
        let n = rig.n_controls();
        let theta0 = rig.params();
        let rest = rig.rest(theta0);
        let m = rig.n_outputs();
        // Motion signature: scale each control's own parameter blocks.
        let mut theta = theta0.to_vec();
        for j in 0..n {
            let s = 1.0 + rng.gen_range(-o.scale_spread..=o.scale_spread);
            for b in rig.control_param_blocks(j).blocks() {
                theta[b.clone()].iter_mut().for_each(|x| *x *= s);
            }
        }
        // Mixing within regions.
        let regions: Vec<&str> = rig
            .control_names()
            .iter()
            .map(|c| region_of_control(c))
            .collect();
        let mut mixing = vec![0.0; n * n];
        for i in 0..n {
            mixing[i * n + i] = 1.0;
            for j in 0..n {
                if i != j && regions[i] == regions[j] && rng.gen_bool(0.3) {
                    // (An empty range panics: no mixing is 0.)
                    mixing[i * n + j] = if o.mixing > 0.0 {
                        rng.gen_range(0.0..o.mixing)
                    } else {
                        0.0
                    };
                }
            }
        }
        let [g_lo, g_hi] = o.response;
        if !(g_lo.is_finite() && g_hi.is_finite() && 0.0 < g_lo && g_lo <= g_hi) {
            return Err(Error::invalid(format!(
                "synthetic performer: response exponents [{g_lo}, {g_hi}]: expected 0 < lo ≤ hi"
            )));
        }
        let gamma = (0..n).map(|_| rng.gen_range(g_lo..=g_hi)).collect();
        let np = rig.n_points();
        let dim = (m / np.max(1)).max(1);
        // The performer's shapes S*_j and the points each moves.
        let zero = vec![0.0; n];
        let rest_star = rig.eval(&zero, &theta);
        let shapes: Vec<Vec<f64>> = (0..n)
            .into_par_iter()
            .map(|j| {
                let mut e = zero.clone();
                e[j] = 1.0;
                linalg::sub(&rig.eval(&e, &theta), &rest_star)
            })
            .collect();
        let norms: Vec<Vec<f64>> = shapes.iter().map(|s| point_norms(s, dim)).collect();
        let own: Vec<Vec<f64>> = norms.iter().map(|x| own_points(x)).collect();
        // Pairs of shapes that move common points.
        let size_of = |j: usize| norms[j].iter().cloned().fold(0.0, f64::max);
        let overlapping = |i: usize| -> Vec<usize> {
            (0..n)
                .filter(|&j| j != i && overlap(&own[i], &own[j]) > 0.0)
                .collect()
        };

        let mut correctives = Vec::new();
        let mut corrective_delta = Vec::new();
        if o.overlapping_correctives {
            let mut pairs: Vec<(usize, usize)> = (0..n)
                .flat_map(|i| {
                    overlapping(i)
                        .into_iter()
                        .filter(move |&j| j > i)
                        .map(move |j| (i, j))
                })
                .collect();
            for t in 0..o.correctives.min(pairs.len()) {
                let k = rng.gen_range(t..pairs.len());
                pairs.swap(t, k);
                let (mut i, mut j) = pairs[t];
                if rng.gen_bool(0.5) {
                    std::mem::swap(&mut i, &mut j);
                }
                let kappa = rng.gen_range(-o.corrective_strength..=o.corrective_strength);
                correctives.push((i, j, kappa));
                let d: Vec<f64> = (0..m)
                    .map(|q| kappa * shapes[j][q] * own[i][q / dim] * own[j][q / dim])
                    .collect();
                corrective_delta.push(Sparse::from_dense(&d));
            }
        } else {
            let weight: Vec<f64> = (0..np)
                .map(|p| 0.5 + 0.5 * ((p as f64) * 0.01).sin().abs())
                .collect();
            for _ in 0..o.correctives.min(n * n.saturating_sub(1) / 2) {
                let i = rng.gen_range(0..n);
                let mut j = rng.gen_range(0..n);
                if j == i {
                    j = (i + 1) % n;
                }
                let kappa = rng.gen_range(-o.corrective_strength..=o.corrective_strength);
                correctives.push((i, j, kappa));
                let d: Vec<f64> = (0..m)
                    .map(|q| kappa * shapes[j][q] * weight[q / dim])
                    .collect();
                corrective_delta.push(Sparse::from_dense(&d));
            }
        }

        // The identity: a given neutral, else a few smooth bumps.
        let size = if m == 3 * np { face_size(&rest) } else { 1.0 };
        let identity = match identity {
            Some(v) => {
                if v.len() != m {
                    return Err(Error::shape("identity neutral", m, v.len()));
                }
                linalg::sub(v, &rest)
            }
            None => {
                // A few smooth bumps (Gaussians in space) make a different but plausible face.
                let mut off = vec![0.0; m];
                if m == 3 * np {
                    for _ in 0..6 {
                        let c = rng.gen_range(0..np);
                        let centre = [rest[3 * c], rest[3 * c + 1], rest[3 * c + 2]];
                        let dir: Vec<f64> = (0..3).map(|_| rng.gen_range(-1.0..1.0)).collect();
                        let width = 0.25 * size;
                        for p in 0..np {
                            let d2: f64 =
                                (0..3).map(|d| (rest[3 * p + d] - centre[d]).powi(2)).sum();
                            let w = (-d2 / (2.0 * width * width)).exp() * o.identity * size;
                            for d in 0..3 {
                                off[3 * p + d] += w * dir[d];
                            }
                        }
                    }
                }
                off
            }
        };

        // The performer's own version of each shape: shares of other shapes on its points
        // (a stream of its own, so the classic draws above stay as they were).
        let mut cross = Vec::new();
        let mut cross_delta = vec![Sparse::default(); n];
        if o.cross_shapes > 0 && o.cross_strength > 0.0 {
            let mut rng = ChaCha8Rng::seed_from_u64(o.seed.wrapping_add(6000));
            for j in 0..n {
                let mut partners = overlapping(j);
                let mut d = vec![0.0; m];
                for t in 0..o.cross_shapes.min(partners.len()) {
                    let k = rng.gen_range(t..partners.len());
                    partners.swap(t, k);
                    let p = partners[t];
                    let a = rng.gen_range(-o.cross_strength..=o.cross_strength);
                    cross.push((j, p, a));
                    let rel = size_of(j) / size_of(p).max(1e-300);
                    for q in 0..m {
                        d[q] += a * rel * shapes[p][q] * own[j][q / dim];
                    }
                }
                cross_delta[j] = Sparse::from_dense(&d);
            }
        }
        Ok(Performer {
            theta,
            mixing,
            gamma,
            correctives,
            cross,
            identity,
            cross_delta,
            corrective_delta,
        })
    }

    /// The effective rig controls f(M c), clamped to the bounds.
    pub fn effective_controls(&self, rig: &dyn Rig, c: &[f64]) -> Vec<f64> {
        let n = c.len();
        (0..n)
            .map(|i| {
                let x: f64 = (0..n).map(|j| self.mixing[i * n + j] * c[j]).sum();
                let (lo, hi) = rig.bounds()[i];
                let y = x.signum() * x.abs().powf(self.gamma[i]);
                y.clamp(lo, hi)
            })
            .collect()
    }

    /// The true geometry v*(c).
    pub fn geometry(&self, rig: &dyn Rig, c: &[f64]) -> Vec<f64> {
        let ce = self.effective_controls(rig, c);
        let mut v = rig.eval(&ce, &self.theta);
        linalg::axpy(1.0, &self.identity, &mut v);
        for (j, d) in self.cross_delta.iter().enumerate() {
            if ce[j] != 0.0 {
                d.axpy_into(ce[j], &mut v);
            }
        }
        for (&(i, j, _), d) in self.correctives.iter().zip(&self.corrective_delta) {
            let a = c[i] * c[j];
            if a != 0.0 {
                d.axpy_into(a, &mut v);
            }
        }
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The performer's own version of each shape (shares of other shapes) lives on the points
    /// the shape moves: with responses, mixing and correctives off, v*(e_j) − v*(0) differs
    /// from the θ* shape only where the template's shape j moves, and does differ somewhere.
    #[test]
    fn the_performers_shapes_differ_from_the_templates_on_their_own_points() {
        let rig = crate::rig::demo::demo_rig();
        let o = SynthOptions {
            seed: 4,
            response: [1.0, 1.0],
            correctives: 0,
            ..SynthOptions::default()
        };
        let p = Performer::new(&rig, None, &o).unwrap();
        let n = rig.n_controls();
        let zero = vec![0.0; n];
        let base = p.geometry(&rig, &zero);
        let rest_star = rig.eval(&zero, &p.theta);
        let mut differ = 0;
        for j in 0..n {
            let mut e = zero.clone();
            e[j] = 1.0;
            let star = linalg::sub(&rig.eval(&e, &p.theta), &rest_star);
            let own = linalg::sub(&p.geometry(&rig, &e), &base);
            let template = linalg::sub(&rig.eval(&e, rig.params()), &rig.rest(rig.params()));
            for q in 0..own.len() {
                let d = (own[q] - star[q]).abs();
                if template[3 * (q / 3)..3 * (q / 3) + 3]
                    .iter()
                    .all(|x| *x == 0.0)
                {
                    assert!(
                        d < 1e-12,
                        "control {j}: moves point {} it does not move",
                        q / 3
                    );
                }
                if d > 1e-6 {
                    differ += 1;
                }
            }
        }
        assert!(differ > 0);
        assert_eq!(p.cross.len(), 2 * n);
    }
}
