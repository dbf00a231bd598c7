//! Small dense linear-algebra helpers over `faer` (f64). Everything here is deterministic:
//! sequential, or (the Gram matrix) parallel over a fixed split, never over the thread count.

use faer::{Mat, Side};
use rayon::prelude::*;

/// Dot product (sequential, fixed order).
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    debug_assert_eq!(a.len(), b.len());
    // Four accumulators: vectorises, and the order is fixed so the result is reproducible.
    let mut s = [0.0f64; 4];
    let chunks = a.len() / 4;
    for k in 0..chunks {
        let i = 4 * k;
        s[0] += a[i] * b[i];
        s[1] += a[i + 1] * b[i + 1];
        s[2] += a[i + 2] * b[i + 2];
        s[3] += a[i + 3] * b[i + 3];
    }
    let mut t = (s[0] + s[1]) + (s[2] + s[3]);
    for i in 4 * chunks..a.len() {
        t += a[i] * b[i];
    }
    t
}

/// y += alpha · x.
pub fn axpy(alpha: f64, x: &[f64], y: &mut [f64]) {
    for (yi, xi) in y.iter_mut().zip(x) {
        *yi += alpha * xi;
    }
}

/// Squared Euclidean norm.
pub fn norm2(a: &[f64]) -> f64 {
    dot(a, a)
}

/// Euclidean norm.
pub fn norm(a: &[f64]) -> f64 {
    norm2(a).sqrt()
}

/// Max-abs norm.
pub fn norm_inf(a: &[f64]) -> f64 {
    a.iter().fold(0.0f64, |m, x| m.max(x.abs()))
}

/// Extent (max − min) per axis of flat xyz points; −∞ per axis for no points.
pub fn extent3(points: &[f64]) -> [f64; 3] {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points.chunks_exact(3) {
        for d in 0..3 {
            lo[d] = lo[d].min(p[d]);
            hi[d] = hi[d].max(p[d]);
        }
    }
    [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]]
}

/// a − b.
pub fn sub(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| x - y).collect()
}

/// Gram matrix JᵀJ of a dense M×n matrix: only the lower triangle is computed, by column
/// blocks of 16 (block b gives rows b.. of its columns), in parallel, then mirrored. Each block
/// is one product of fixed shape, so the result does not depend on the thread count, and it
/// is exactly symmetric.
pub fn gram(j: &Mat<f64>) -> Mat<f64> {
    const B: usize = 16;
    let n = j.ncols();
    let blocks: Vec<(usize, usize)> = (0..n).step_by(B).map(|a| (a, (a + B).min(n))).collect();
    let parts: Vec<Mat<f64>> = blocks
        .par_iter()
        .map(|&(a, e)| j.subcols(a, n - a).transpose() * j.subcols(a, e - a))
        .collect();
    let mut g = Mat::<f64>::zeros(n, n);
    for (&(a, e), p) in blocks.iter().zip(&parts) {
        for c in a..e {
            for r in c..n {
                let v = p[(r - a, c - a)];
                g[(r, c)] = v;
                g[(c, r)] = v;
            }
        }
    }
    g
}

/// A · x for a dense matrix and a slice.
pub fn matvec(a: &Mat<f64>, x: &[f64]) -> Vec<f64> {
    let mut y = vec![0.0; a.nrows()];
    matvec_add(a, x, &mut y);
    y
}

/// y += A · x, column by column over the nonzeros of x (in order).
pub fn matvec_add(a: &Mat<f64>, x: &[f64], y: &mut [f64]) {
    for (k, &xk) in x.iter().enumerate() {
        if xk != 0.0 {
            axpy(xk, a.col_as_slice(k), y);
        }
    }
}

/// Aᵀ · y for a dense matrix and a slice.
pub fn matvec_t(a: &Mat<f64>, y: &[f64]) -> Vec<f64> {
    (0..a.ncols()).map(|k| dot(a.col_as_slice(k), y)).collect()
}

/// Dense matrix from a row-major slice.
pub fn from_row_major(nrows: usize, ncols: usize, data: &[f64]) -> Mat<f64> {
    Mat::from_fn(nrows, ncols, |i, j| data[i * ncols + j])
}

/// Row-major copy of a dense matrix.
pub fn to_row_major(a: &Mat<f64>) -> Vec<f64> {
    let mut out = Vec::with_capacity(a.nrows() * a.ncols());
    for i in 0..a.nrows() {
        for j in 0..a.ncols() {
            out.push(a[(i, j)]);
        }
    }
    out
}

/// Solution of the symmetric positive semi-definite system G x = b by the pseudo-inverse:
/// eigenvalues below `rcond · λ_max` are dropped (minimum-norm solution). Returns x and the
/// number of dropped directions.
pub fn sym_pinv_solve(g: &Mat<f64>, b: &[f64], rcond: f64) -> (Vec<f64>, usize) {
    let n = g.nrows();
    if n == 0 {
        return (Vec::new(), 0);
    }
    // Cholesky first: cheap and exact for the well-posed case.
    if let Ok(llt) = g.llt(Side::Lower) {
        let l = llt.L();
        let mut min_d = f64::INFINITY;
        let mut max_d = 0.0f64;
        for i in 0..n {
            let d = l[(i, i)] * l[(i, i)];
            min_d = min_d.min(d);
            max_d = max_d.max(d);
        }
        if min_d > rcond.sqrt() * max_d {
            let mut x = Mat::from_fn(n, 1, |i, _| b[i]);
            faer::linalg::solvers::Solve::solve_in_place(&llt, x.as_mut());
            if x.col_as_slice(0).iter().all(|v| v.is_finite()) {
                return (x.col_as_slice(0).to_vec(), 0);
            }
        }
    }
    let evd = match g.self_adjoint_eigen(Side::Lower) {
        Ok(e) => e,
        Err(_) => return (vec![0.0; n], n),
    };
    let u = evd.U();
    let s = evd.S().column_vector();
    let mut smax = 0.0f64;
    for i in 0..n {
        smax = smax.max(s[i].abs());
    }
    let tol = rcond * smax;
    let mut x = vec![0.0; n];
    let mut dropped = 0;
    for k in 0..n {
        let lam = s[k];
        if lam <= tol || lam <= 0.0 {
            dropped += 1;
            continue;
        }
        let mut ub = 0.0;
        for i in 0..n {
            ub += u[(i, k)] * b[i];
        }
        let coef = ub / lam;
        for i in 0..n {
            x[i] += coef * u[(i, k)];
        }
    }
    (x, dropped)
}

/// Pseudo-inverse of a general dense matrix (SVD, relative cutoff `rcond`).
pub fn pinv(a: &Mat<f64>, rcond: f64) -> Mat<f64> {
    let (m, n) = (a.nrows(), a.ncols());
    let svd = match a.thin_svd() {
        Ok(s) => s,
        Err(_) => return Mat::zeros(n, m),
    };
    let s = svd.S().column_vector();
    let k = s.nrows();
    let smax = if k > 0 { s[0].abs() } else { 0.0 };
    let mut out = Mat::<f64>::zeros(n, m);
    for r in 0..k {
        if s[r] <= rcond * smax || s[r] <= 0.0 {
            continue;
        }
        let inv = 1.0 / s[r];
        for i in 0..n {
            let vi = svd.V()[(i, r)] * inv;
            for j in 0..m {
                out[(i, j)] += vi * svd.U()[(j, r)];
            }
        }
    }
    out
}

/// Solves the square system A x = b by LU with partial pivoting. Returns None when A is
/// numerically singular (a non-finite solution or a tiny pivot).
pub fn lu_solve(a: &Mat<f64>, b: &[f64]) -> Option<Vec<f64>> {
    if b.len() != a.nrows() {
        return None;
    }
    let x = lu_solve_mat(a, &Mat::from_fn(b.len(), 1, |i, _| b[i]))?;
    Some(x.col_as_slice(0).to_vec())
}

/// Solves A X = B for a square A (LU with partial pivoting, one factorisation for every
/// column of B). None when A is numerically singular.
pub fn lu_solve_mat(a: &Mat<f64>, b: &Mat<f64>) -> Option<Mat<f64>> {
    let n = a.nrows();
    if a.ncols() != n || b.nrows() != n {
        return None;
    }
    // faer's factor and solve in place, without `PartialPivLu`'s copies of L and U: on the
    // tiny systems of the linear examples those copies cost as much as the factorisation.
    use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
    use faer::linalg::lu::partial_pivoting::{factor, solve};
    let par = faer::Par::Seq;
    let mut lu = a.clone();
    let mut perm = vec![0usize; n];
    let mut perm_inv = vec![0usize; n];
    let mut mem = MemBuffer::new(StackReq::any_of(&[
        factor::lu_in_place_scratch::<usize, f64>(n, n, par, Default::default()),
        solve::solve_in_place_scratch::<usize, f64>(n, b.ncols(), par),
    ]));
    let stack = MemStack::new(&mut mem);
    let (_, p) = factor::lu_in_place(
        lu.as_mut(),
        &mut perm,
        &mut perm_inv,
        par,
        stack,
        Default::default(),
    );
    let mut umax = 0.0f64;
    let mut umin = f64::INFINITY;
    for i in 0..n {
        umax = umax.max(lu[(i, i)].abs());
        umin = umin.min(lu[(i, i)].abs());
    }
    if n > 0 && (umin <= 1e-14 * umax || umax == 0.0) {
        return None;
    }
    let mut x = b.clone();
    // L is the unit lower triangle of `lu`, U its upper triangle: each solve reads only its own.
    solve::solve_in_place(lu.as_ref(), lu.as_ref(), p, x.as_mut(), par, stack);
    (0..x.ncols())
        .all(|j| x.col_as_slice(j).iter().all(|v| v.is_finite()))
        .then_some(x)
}

/// Solves G X = B for a symmetric positive semi-definite G: Cholesky when well-conditioned,
/// else the pseudo-inverse column by column.
pub fn sym_solve_mat(g: &Mat<f64>, b: &Mat<f64>, rcond: f64) -> Mat<f64> {
    if let Ok(llt) = g.llt(Side::Lower) {
        let l = llt.L();
        let n = g.nrows();
        let (mut dmin, mut dmax) = (f64::INFINITY, 0.0f64);
        for i in 0..n {
            let d = l[(i, i)] * l[(i, i)];
            dmin = dmin.min(d);
            dmax = dmax.max(d);
        }
        if dmin > rcond.sqrt() * dmax {
            let mut x = b.clone();
            faer::linalg::solvers::Solve::solve_in_place(&llt, x.as_mut());
            return x;
        }
    }
    let mut x = Mat::<f64>::zeros(b.nrows(), b.ncols());
    for j in 0..b.ncols() {
        let (col, _) = sym_pinv_solve(g, b.col_as_slice(j), rcond);
        x.col_as_slice_mut(j).copy_from_slice(&col);
    }
    x
}

/// Squared Frobenius norm of a dense matrix.
pub fn frob2(a: &Mat<f64>) -> f64 {
    let mut s = 0.0;
    for j in 0..a.ncols() {
        s += norm2(a.col_as_slice(j));
    }
    s
}

/// Solves the 3×3 system A x = b (Cramer's rule); None when A is singular to working
/// precision (|det| ≤ 1e-12 · ‖A‖³).
pub fn solve3(a: &[[f64; 3]; 3], b: [f64; 3]) -> Option<[f64; 3]> {
    let det = |m: &[[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(a);
    let scale = a.iter().flatten().fold(0.0f64, |m, x| m.max(x.abs()));
    if !d.is_finite() || d.abs() <= 1e-12 * scale.powi(3) || scale == 0.0 {
        return None;
    }
    let mut x = [0.0; 3];
    for (c, xc) in x.iter_mut().enumerate() {
        let mut m = *a;
        for r in 0..3 {
            m[r][c] = b[r];
        }
        *xc = det(&m) / d;
    }
    Some(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pinv_solve_handles_singular_and_regular() {
        let g = from_row_major(2, 2, &[2.0, 0.0, 0.0, 0.0]);
        let (x, dropped) = sym_pinv_solve(&g, &[4.0, 1.0], 1e-12);
        assert_eq!(dropped, 1);
        assert!((x[0] - 2.0).abs() < 1e-12 && x[1].abs() < 1e-12);
        let g = from_row_major(2, 2, &[4.0, 1.0, 1.0, 3.0]);
        let (x, dropped) = sym_pinv_solve(&g, &[1.0, 2.0], 1e-12);
        assert_eq!(dropped, 0);
        assert!((4.0 * x[0] + x[1] - 1.0).abs() < 1e-12);
        assert!((x[0] + 3.0 * x[1] - 2.0).abs() < 1e-12);
    }

    #[test]
    fn pinv_of_rank_deficient() {
        let a = from_row_major(3, 2, &[1.0, 2.0, 2.0, 4.0, 3.0, 6.0]);
        let p = pinv(&a, 1e-12);
        // A A⁺ A = A
        let r = &(&a * &p) * &a;
        for i in 0..3 {
            for j in 0..2 {
                assert!((r[(i, j)] - a[(i, j)]).abs() < 1e-10);
            }
        }
        assert!(lu_solve(&from_row_major(2, 2, &[1.0, 2.0, 2.0, 4.0]), &[1.0, 1.0]).is_none());
    }

    #[test]
    fn lu_solve_mat_pivots() {
        // A zero leading pivot forces row exchanges; several right-hand sides at once.
        let a = from_row_major(
            4,
            4,
            &[
                0.0, 2.0, -1.0, 3.0, 1.0, 1.0, 0.5, -2.0, 4.0, -1.0, 2.0, 0.0, -2.0, 3.0, 1.0, 1.0,
            ],
        );
        let b = Mat::from_fn(4, 3, |i, j| (i as f64 + 1.0) * (j as f64 - 1.0) + 0.5);
        let x = lu_solve_mat(&a, &b).unwrap();
        let r = &(&a * &x) - &b;
        for j in 0..3 {
            for i in 0..4 {
                assert!(r[(i, j)].abs() < 1e-12, "{r:?}");
            }
        }
    }
}
