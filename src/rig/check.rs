//! A finite-difference gradient checker for every derivative product of a [`Rig`]
//! (in the spirit of Ceres' GradientChecker). Used by the tests of every framework.

use super::{ParamSubset, Rig, RigExt};
use crate::linalg;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Largest relative error of each derivative product against central finite differences.
#[derive(Clone, Debug, Default)]
pub struct CheckReport {
    /// ∂R/∂c (dense) against FD in c; (∂R/∂c)δc, the columns of ∂R/∂c and the rig at fixed
    /// θ against it.
    pub jacobian_c: f64,
    /// (∂R/∂c)ᵀr against the dense Jacobian.
    pub vjp_c: f64,
    /// Gram matrix against the dense Jacobian.
    pub gram_c: f64,
    /// (∂R/∂θ)ᵀλ against FD of λᵀR in random θ directions.
    pub vjp_theta: f64,
    /// (∂R/∂θ)δθ against FD of R.
    pub jvp_theta: f64,
    /// Mixed product against FD in θ of rᵀ(∂R/∂c)y.
    pub vjp_theta_mixed: f64,
    /// Residual Hessian against FD in c of (∂R/∂c)ᵀr.
    pub residual_hessian_c: f64,
    /// Restricted VJP against the full one gathered on the subset.
    pub subset: f64,
}

impl CheckReport {
    /// The largest of all errors.
    pub fn max(&self) -> f64 {
        [
            self.jacobian_c,
            self.vjp_c,
            self.gram_c,
            self.vjp_theta,
            self.jvp_theta,
            self.vjp_theta_mixed,
            self.residual_hessian_c,
            self.subset,
        ]
        .into_iter()
        .fold(0.0, f64::max)
    }
}

fn rel_err(a: &[f64], b: &[f64]) -> f64 {
    let scale = linalg::norm_inf(a).max(linalg::norm_inf(b)).max(1e-300);
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
        / scale
}

fn rel_err_scalar(a: f64, b: f64) -> f64 {
    (a - b).abs() / a.abs().max(b.abs()).max(1e-300)
}

fn randv(rng: &mut ChaCha8Rng, k: usize) -> Vec<f64> {
    (0..k).map(|_| rng.gen_range(-1.0..1.0)).collect()
}

/// Checks every derivative of `rig` at controls `c` and parameters `theta` against central
/// finite differences with step `h` (relative to the scale of the perturbed variable),
/// in `n_dirs` random directions drawn from `seed`.
pub fn check_rig(
    rig: &dyn Rig,
    c: &[f64],
    theta: &[f64],
    h: f64,
    n_dirs: usize,
    seed: u64,
) -> CheckReport {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (n, m) = (rig.n_controls(), rig.n_outputs());
    let ck = Checker { rig, c, theta };
    let mut rep = CheckReport::default();

    let jac = rig.jacobian_c(c, theta);
    rep.jacobian_c = ck.jacobian_c_fd(&jac, h);
    let r = randv(&mut rng, m);
    // (∂R/∂c)δc is checked for a δc with zeros (every third control).
    let dc: Vec<f64> = randv(&mut rng, n)
        .into_iter()
        .enumerate()
        .map(|(j, v)| if j % 3 == 1 { 0.0 } else { v })
        .collect();
    let g_ref = ck.control_products(&jac, &r, &dc, &mut rep);
    ck.fixed_theta(&jac, &g_ref, &r, &dc, &mut rep);

    let theta_scale = linalg::norm_inf(theta).max(1.0);
    let ht = h * theta_scale;
    for _ in 0..n_dirs {
        ck.theta_direction(ht, &mut rng, &mut rep);
    }

    rep.residual_hessian_c = ck.residual_hessian_fd(h, &r);
    ck.fixed_residual_hessian(&r, &mut rep);
    rep
}

/// Central differences in c with step `h`, control by control (n of them): the `rows`
/// entries of (f(c + h eⱼ) − f(c − h eⱼ)) / 2h per control, with the analytic `an(i, j)` in
/// the same order. Returns (analytic, finite differences).
fn fd_columns(
    c: &[f64],
    h: f64,
    n: usize,
    rows: usize,
    f: impl Fn(&[f64]) -> Vec<f64>,
    an: impl Fn(usize, usize) -> f64,
) -> (Vec<f64>, Vec<f64>) {
    let mut fd = vec![0.0; rows * n];
    let mut a = vec![0.0; rows * n];
    for j in 0..n {
        let mut cp = c.to_vec();
        let mut cm = c.to_vec();
        cp[j] += h;
        cm[j] -= h;
        let gp = f(&cp);
        let gm = f(&cm);
        for i in 0..rows {
            fd[j * rows + i] = (gp[i] - gm[i]) / (2.0 * h);
            a[j * rows + i] = an(i, j);
        }
    }
    (a, fd)
}

/// The rig and the point (c, θ) that [`check_rig`] checks its products at.
struct Checker<'a> {
    rig: &'a dyn Rig,
    c: &'a [f64],
    theta: &'a [f64],
}

impl Checker<'_> {
    /// ∂R/∂c column by column against central differences in c.
    fn jacobian_c_fd(&self, jac: &faer::Mat<f64>, h: f64) -> f64 {
        let (rig, c, theta) = (self.rig, self.c, self.theta);
        let (n, m) = (rig.n_controls(), rig.n_outputs());
        let (an, fd) = fd_columns(c, h, n, m, |cx| rig.eval(cx, theta), |i, j| jac[(i, j)]);
        rel_err(&an, &fd)
    }

    /// (∂R/∂c)ᵀr, (∂R/∂c)δc, the columns of ∂R/∂c, the masked product and the Gram matrix
    /// against the dense Jacobian. Returns the reference Gram matrix.
    fn control_products(
        &self,
        jac: &faer::Mat<f64>,
        r: &[f64],
        dc: &[f64],
        rep: &mut CheckReport,
    ) -> faer::Mat<f64> {
        let (rig, c, theta) = (self.rig, self.c, self.theta);
        let (n, m) = (rig.n_controls(), rig.n_outputs());
        let full_vjp_c = rig.vjp_c(c, theta, r);
        rep.vjp_c = rel_err(&full_vjp_c, &linalg::matvec_t(jac, r));
        rep.jacobian_c = rep
            .jacobian_c
            .max(rel_err(&rig.jvp_c(c, theta, dc), &linalg::matvec(jac, dc)));
        // The columns of ∂R/∂c of every other control against the dense Jacobian.
        let cols: Vec<usize> = (0..n).filter(|j| j % 2 == 1).collect();
        let (jc, jr) = (&rig.jacobian_c_cols(c, theta, &cols), jac);
        let (got, want): (Vec<f64>, Vec<f64>) = cols
            .iter()
            .enumerate()
            .flat_map(|(t, &j)| (0..m).map(move |i| (jc[(i, t)], jr[(i, j)])))
            .unzip();
        rep.jacobian_c = rep.jacobian_c.max(rel_err(&got, &want));
        // The masked product against the full one (every other control).
        let mask: Vec<bool> = (0..n).map(|j| j % 2 == 0).collect();
        let masked_ref: Vec<f64> = full_vjp_c
            .iter()
            .zip(&mask)
            .map(|(v, k)| if *k { *v } else { 0.0 })
            .collect();
        rep.vjp_c = rep
            .vjp_c
            .max(rel_err(&rig.vjp_c_masked(c, theta, r, &mask), &masked_ref));
        let g = rig.gram_c(c, theta);
        let g_ref = linalg::gram(jac);
        rep.gram_c = rel_err(&linalg::to_row_major(&g), &linalg::to_row_major(&g_ref));
        g_ref
    }

    /// The rig at fixed θ (what trackers' inner loops use) against the plain products.
    fn fixed_theta(
        &self,
        jac: &faer::Mat<f64>,
        g_ref: &faer::Mat<f64>,
        r: &[f64],
        dc: &[f64],
        rep: &mut CheckReport,
    ) {
        let (rig, c, theta) = (self.rig, self.c, self.theta);
        let Some(f) = rig.fix_theta(theta) else {
            return;
        };
        rep.gram_c = rep.gram_c.max(rel_err(
            &linalg::to_row_major(&f.gauss_newton(c)),
            &linalg::to_row_major(g_ref),
        ));
        rep.vjp_c = rep
            .vjp_c
            .max(rel_err(&f.vjp_c(c, r), &linalg::matvec_t(jac, r)));
        rep.jacobian_c = rep.jacobian_c.max(rel_err(&f.eval(c), &rig.eval(c, theta)));
        rep.jacobian_c = rep
            .jacobian_c
            .max(rel_err(&f.jvp_c(c, dc), &linalg::matvec(jac, dc)));
        // The reduced data term of the target R(c) − r: ‖r‖², Jᵀr and JᵀJ (the value within
        // its stated round-off).
        let target = linalg::sub(&rig.eval(c, theta), r);
        if let Some(fm) = f.frame_model(&target) {
            let (val, jr, gn) = fm.model(c);
            let want = linalg::norm2(r);
            let err = ((val - want).abs() - fm.value_roundoff()).max(0.0) / want.max(1e-300);
            let err2 = (fm.value(c) - val).abs() / want.max(1e-300);
            rep.jacobian_c = rep.jacobian_c.max(err).max(err2);
            rep.vjp_c = rep.vjp_c.max(rel_err(&jr, &linalg::matvec_t(jac, r)));
            rep.gram_c = rep.gram_c.max(rel_err(
                &linalg::to_row_major(&gn),
                &linalg::to_row_major(g_ref),
            ));
        };
    }

    /// The θ products in one random direction δθ (step `ht`): JVP, VJP, mixed, the fused
    /// pair and the subset restrictions.
    fn theta_direction(&self, ht: f64, rng: &mut ChaCha8Rng, rep: &mut CheckReport) {
        let (rig, c, theta) = (self.rig, self.c, self.theta);
        let (n, m, p) = (rig.n_controls(), rig.n_outputs(), rig.n_params());
        let dth = randv(rng, p);
        let tp: Vec<f64> = theta.iter().zip(&dth).map(|(t, d)| t + ht * d).collect();
        let tm: Vec<f64> = theta.iter().zip(&dth).map(|(t, d)| t - ht * d).collect();
        let rp = rig.eval(c, &tp);
        let rm = rig.eval(c, &tm);
        let fd_dir: Vec<f64> = rp
            .iter()
            .zip(&rm)
            .map(|(a, b)| (a - b) / (2.0 * ht))
            .collect();
        rep.jvp_theta = rep
            .jvp_theta
            .max(rel_err(&rig.jvp_theta(c, theta, &dth), &fd_dir));
        let lam = randv(rng, m);
        let vjp = rig.vjp_theta(c, theta, &lam, None);
        rep.vjp_theta = rep.vjp_theta.max(rel_err_scalar(
            linalg::dot(&vjp, &dth),
            linalg::dot(&lam, &fd_dir),
        ));
        // Mixed: d/dθ [rᵀ J(c;θ) y] = d/dθ [yᵀ vjp_c(c, θ, r)].
        let y = randv(rng, n);
        let fp = linalg::dot(&y, &rig.vjp_c(c, &tp, &lam));
        let fm = linalg::dot(&y, &rig.vjp_c(c, &tm, &lam));
        let mixed = rig.vjp_theta_mixed(c, theta, &y, &lam, None);
        rep.vjp_theta_mixed = rep.vjp_theta_mixed.max(rel_err_scalar(
            linalg::dot(&mixed, &dth),
            (fp - fm) / (2.0 * ht),
        ));
        // The fused pair against its two parts.
        let pair = rig.vjp_theta_pair(c, theta, &lam, &y, &lam, None);
        let sum: Vec<f64> = vjp.iter().zip(&mixed).map(|(a, b)| a + b).collect();
        rep.vjp_theta_mixed = rep.vjp_theta_mixed.max(rel_err(&pair, &sum));
        // Subset restriction.
        let sub = rig.active_param_blocks(c);
        let packed = rig.vjp_theta(c, theta, &lam, Some(&sub));
        rep.subset = rep.subset.max(rel_err(&packed, &sub.gather(&vjp)));
        // A subset that cuts through parameter blocks (the middle third of θ, and the first
        // entry), for the VJP and the mixed product.
        let cut =
            ParamSubset::from_blocks(vec![0..1.min(p), p / 3..(2 * p / 3).max(p / 3 + 1).min(p)]);
        let packed = rig.vjp_theta(c, theta, &lam, Some(&cut));
        rep.subset = rep.subset.max(rel_err(&packed, &cut.gather(&vjp)));
        let packed = rig.vjp_theta_mixed(c, theta, &y, &lam, Some(&cut));
        rep.subset = rep.subset.max(rel_err(&packed, &cut.gather(&mixed)));
        self.pair_sum(rng, &lam, &y, &sub, &cut, rep);
    }

    /// The sum of pair products (two terms at other controls, one on the cutting subset)
    /// into a third subset, against the terms one by one.
    fn pair_sum(
        &self,
        rng: &mut ChaCha8Rng,
        lam: &[f64],
        y: &[f64],
        sub: &ParamSubset,
        cut: &ParamSubset,
        rep: &mut CheckReport,
    ) {
        let (rig, c, theta) = (self.rig, self.c, self.theta);
        let (n, m, p) = (rig.n_controls(), rig.n_outputs(), rig.n_params());
        let c2: Vec<f64> = c.iter().map(|v| 0.5 * v).collect();
        let (lam2, y2, r2) = (randv(rng, m), randv(rng, n), randv(rng, m));
        let full = ParamSubset::from_blocks(std::iter::once(0..p).collect());
        let terms = [
            super::PairTerm {
                c,
                lambda: lam,
                y,
                r: lam,
                subset: sub,
                alpha: 0.7,
            },
            super::PairTerm {
                c: &c2,
                lambda: &lam2,
                y: &y2,
                r: &r2,
                subset: cut,
                alpha: -1.3,
            },
        ];
        let to = ParamSubset::from_blocks(
            std::iter::once(p / 5..(4 * p / 5).max(p / 5 + 1).min(p)).collect(),
        );
        for target in [&to, &full] {
            let mut want = vec![0.0; target.len()];
            for t in &terms {
                let g = rig.vjp_theta_pair(t.c, theta, t.lambda, t.y, t.r, Some(t.subset));
                t.subset.add_packed_into(&g, t.alpha, target, &mut want);
            }
            let mut got = vec![0.0; target.len()];
            rig.vjp_theta_pair_sum(theta, &terms, target, &mut got);
            rep.subset = rep.subset.max(rel_err(&got, &want));
        }
    }

    /// Residual Hessian: d/dc [J(c)ᵀ r] with r fixed, against central differences in c.
    fn residual_hessian_fd(&self, h: f64, r: &[f64]) -> f64 {
        let (rig, c, theta) = (self.rig, self.c, self.theta);
        let n = rig.n_controls();
        let hess = rig.residual_hessian_c(c, theta, r);
        let (an_h, fd_h) = fd_columns(
            c,
            h,
            n,
            n,
            |cx| rig.vjp_c(cx, theta, r),
            |i, j| hess[(i, j)],
        );
        if linalg::norm_inf(&fd_h) < 1e-12 && linalg::norm_inf(&an_h) < 1e-12 {
            0.0
        } else {
            rel_err(&an_h, &fd_h)
        }
    }

    /// The fixed form's residual Hessian, when it has its own, and the reduced frame model's
    /// (of the target R(c) − r), against the rig's.
    fn fixed_residual_hessian(&self, r: &[f64], rep: &mut CheckReport) {
        let (rig, c, theta) = (self.rig, self.c, self.theta);
        let Some(f) = rig.fix_theta(theta) else {
            return;
        };
        let target = linalg::sub(&rig.eval(c, theta), r);
        let frame_h = f.frame_model(&target).and_then(|fm| fm.residual_hessian(c));
        for h in [f.residual_hessian_c(c, r), frame_h].into_iter().flatten() {
            let h_ref = rig.residual_hessian_c(c, theta, r);
            rep.residual_hessian_c = rep.residual_hessian_c.max(rel_err(
                &linalg::to_row_major(&h),
                &linalg::to_row_major(&h_ref),
            ));
        }
    }
}
