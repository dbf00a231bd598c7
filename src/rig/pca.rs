//! `PcaRig`: a PCA face model with a semantic layer — the semantic FLAME rig (Section 6.3).
//!
//! Semantic controls s (n) → PCA coefficients φ = B·s + g = [φ_expr (K); φ_jaw (3)] →
//! u = base + S_expr·φ_expr with base = template + S_shape·β (identity, fixed) → jaw linear
//! blend skinning: v_i = u_i + w_i (R(φ_jaw) − I)(u_i − j), R by Rodrigues (axis-angle, as
//! FLAME), j the jaw joint's rest position, w_i the vertex's jaw weight (the other vertices
//! follow the fixed head joint). Simplifications against full FLAME, documented here once:
//! the jaw joint does not move with the expression, the global/neck/eye joints stay at rest
//! and the pose correctives (`posedirs`) are read and validated but not applied.
//!
//! θ is selected by [`PcaParams`]: the expression basis S_expr (3V×K, column-major, column k
//! contiguous: θ[k·3V + i]), the semantic map B ((K+3)×n, column-major, column j contiguous:
//! θ[j·(K+3) + k]), or both (θ = [S_expr; B], S_expr first). R is linear in S_expr and in B;
//! it is nonlinear in φ_jaw, whose Rodrigues derivatives (first and second) are analytic with
//! series expansions near zero angle ([`rodrigues`]).

use super::{Capabilities, Curvature, Inputs, Outputs, ParamSubset, Rig, RigExt, Topology};
use crate::error::{Error, Result};
use faer::Mat;
use rayon::prelude::*;

type M3 = [[f64; 3]; 3];

/// Which arrays of a [`PcaRig`] are its parameters θ (Section 6.3).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PcaParams {
    /// The expression basis S_expr (3V·K entries).
    Expr,
    /// The semantic map B ((K+3)·n entries).
    Map,
    /// Both, θ = [S_expr; B].
    Both,
}

fn hat(w: [f64; 3]) -> M3 {
    [[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]]
}
fn mul(a: &M3, b: &M3) -> M3 {
    let mut o = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            o[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    o
}
fn lin(terms: &[(f64, &M3)]) -> M3 {
    let mut o = [[0.0; 3]; 3];
    for (s, m) in terms {
        for i in 0..3 {
            for j in 0..3 {
                o[i][j] += s * m[i][j];
            }
        }
    }
    o
}
fn mv(a: &M3, x: &[f64]) -> [f64; 3] {
    [
        a[0][0] * x[0] + a[0][1] * x[1] + a[0][2] * x[2],
        a[1][0] * x[0] + a[1][1] * x[1] + a[1][2] * x[2],
        a[2][0] * x[0] + a[2][1] * x[1] + a[2][2] * x[2],
    ]
}
fn mtv(a: &M3, x: &[f64]) -> [f64; 3] {
    [
        a[0][0] * x[0] + a[1][0] * x[1] + a[2][0] * x[2],
        a[0][1] * x[0] + a[1][1] * x[1] + a[2][1] * x[2],
        a[0][2] * x[0] + a[1][2] * x[1] + a[2][2] * x[2],
    ]
}

/// a(t) = sin θ/θ, b(t) = (1 − cos θ)/θ² as functions of t = θ², with their first and second
/// t-derivatives: [a, a', a'', b, b', b'']. Series for t < 4 (no cancellation), closed form
/// beyond.
pub fn rodrigues_coeffs(t: f64) -> [f64; 6] {
    if t < 4.0 {
        let mut o = [0.0; 6];
        // term_k = (−1)^k t^k / (2k+1)!  and  (−1)^k t^k / (2k+2)!
        let mut fact_a = 1.0; // (2k+1)!
        let mut fact_b = 2.0; // (2k+2)!
        for k in 0..24usize {
            if k > 0 {
                fact_a *= ((2 * k) * (2 * k + 1)) as f64;
                fact_b *= ((2 * k + 1) * (2 * k + 2)) as f64;
            }
            let sgn = if k % 2 == 0 { 1.0 } else { -1.0 };
            let kf = k as f64;
            let tk = t.powi(k as i32);
            o[0] += sgn * tk / fact_a;
            o[3] += sgn * tk / fact_b;
            if k >= 1 {
                let tk1 = t.powi(k as i32 - 1);
                o[1] += sgn * kf * tk1 / fact_a;
                o[4] += sgn * kf * tk1 / fact_b;
            }
            if k >= 2 {
                let tk2 = t.powi(k as i32 - 2);
                o[2] += sgn * kf * (kf - 1.0) * tk2 / fact_a;
                o[5] += sgn * kf * (kf - 1.0) * tk2 / fact_b;
            }
        }
        o
    } else {
        let th = t.sqrt();
        let (s, c) = th.sin_cos();
        [
            s / th,
            (th * c - s) / (2.0 * th.powi(3)),
            (3.0 * s - 3.0 * th * c - t * s) / (4.0 * th.powi(5)),
            (1.0 - c) / t,
            (th * s - 2.0 + 2.0 * c) / (2.0 * t * t),
            (t * c - 5.0 * th * s + 8.0 - 8.0 * c) / (4.0 * t.powi(3)),
        ]
    }
}

/// Rodrigues' rotation R(ω) = I + a K + b K² (K = [ω]×) with its first derivatives ∂R/∂ω_i
/// and second derivatives ∂²R/∂ω_i∂ω_j, exact at and near ω = 0 (Section 6.3, FLAME jaw).
pub fn rodrigues(w: [f64; 3]) -> (M3, [M3; 3], [[M3; 3]; 3]) {
    let t = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
    let [a, a1, a2, b, b1, b2] = rodrigues_coeffs(t);
    let k = hat(w);
    let k2 = mul(&k, &k);
    let id = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let r = lin(&[(1.0, &id), (a, &k), (b, &k2)]);
    let e = |i: usize| {
        let mut v = [0.0; 3];
        v[i] = 1.0;
        hat(v)
    };
    let ki = [e(0), e(1), e(2)];
    // S_i = K_i K + K K_i
    let si: Vec<M3> = (0..3)
        .map(|i| lin(&[(1.0, &mul(&ki[i], &k)), (1.0, &mul(&k, &ki[i]))]))
        .collect();
    let mut d1 = [[[0.0; 3]; 3]; 3];
    for i in 0..3 {
        d1[i] = lin(&[
            (a, &ki[i]),
            (b, &si[i]),
            (2.0 * w[i] * a1, &k),
            (2.0 * w[i] * b1, &k2),
        ]);
    }
    let mut d2 = [[[[0.0; 3]; 3]; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            let kij = lin(&[(1.0, &mul(&ki[i], &ki[j])), (1.0, &mul(&ki[j], &ki[i]))]);
            let dij = if i == j { 1.0 } else { 0.0 };
            d2[i][j] = lin(&[
                (b, &kij),
                (2.0 * w[j] * a1, &ki[i]),
                (2.0 * w[j] * b1, &si[i]),
                (2.0 * w[i] * a1, &ki[j]),
                (2.0 * w[i] * b1, &si[j]),
                (4.0 * w[i] * w[j] * a2 + 2.0 * dij * a1, &k),
                (4.0 * w[i] * w[j] * b2 + 2.0 * dij * b1, &k2),
            ]);
        }
    }
    (r, d1, d2)
}

/// The raw arrays of a [`PcaRig`] (all matrices column-major: column k contiguous).
#[derive(Clone, Debug, Default)]
pub struct PcaArrays {
    /// Semantic control names (n).
    pub names: Vec<String>,
    /// Template mesh (3V).
    pub template: Vec<f64>,
    /// Identity basis S_shape (3V × S, column-major); may be empty with `beta` empty.
    pub shape_basis: Vec<f64>,
    /// Identity coefficients β (S).
    pub beta: Vec<f64>,
    /// Expression basis S_expr (3V × K, column-major).
    pub expr_basis: Vec<f64>,
    /// Number of expression coefficients K.
    pub n_expr: usize,
    /// Semantic map B ((K+3) × n, column-major): rows 0..K expression, K..K+3 jaw axis-angle.
    pub map: Vec<f64>,
    /// Offset g (K+3), or empty for zero.
    pub offset: Vec<f64>,
    /// Rest position of the jaw joint.
    pub jaw_joint: [f64; 3],
    /// Per-vertex jaw skinning weight (V), in [0, 1].
    pub jaw_weights: Vec<f64>,
    /// Mesh topology.
    pub topology: Option<Topology>,
}

/// The semantic FLAME rig. See the module docs.
#[derive(Clone, Debug)]
pub struct PcaRig {
    inputs: Inputs,
    base: Vec<f64>,
    expr: Vec<f64>,
    map: Vec<f64>,
    offset: Vec<f64>,
    k: usize,
    jaw: [f64; 3],
    wj: Vec<f64>,
    kind: PcaParams,
    topology: Option<Topology>,
}

/// Quantities shared by the products at one (s, θ).
struct State {
    phi: Vec<f64>,
    /// Pre-skinning vertices u (3V).
    u: Vec<f64>,
    r: M3,
    d1: [M3; 3],
    d2: [[M3; 3]; 3],
}

impl PcaRig {
    /// A semantic PCA rig (Section 6.3) from raw arrays; every shape is checked, errors name
    /// the array and its expected shape. Controls are bounded to [0, 1].
    pub fn new(a: PcaArrays, kind: PcaParams) -> Result<Self> {
        let nv3 = a.template.len();
        if nv3 % 3 != 0 {
            return Err(Error::shape("template", "3·V coordinates", nv3));
        }
        let ns = a.beta.len();
        if a.shape_basis.len() != nv3 * ns {
            return Err(Error::shape(
                "shape_basis",
                format!("3V × S = {nv3} × {ns} = {}", nv3 * ns),
                a.shape_basis.len(),
            ));
        }
        let k = a.n_expr;
        if a.expr_basis.len() != nv3 * k {
            return Err(Error::shape(
                "expr_basis",
                format!("3V × K = {nv3} × {k} = {}", nv3 * k),
                a.expr_basis.len(),
            ));
        }
        let n = a.names.len();
        if a.map.len() != (k + 3) * n {
            return Err(Error::shape(
                "map",
                format!("(K+3) × n = {} × {n} = {}", k + 3, (k + 3) * n),
                a.map.len(),
            ));
        }
        if !a.offset.is_empty() && a.offset.len() != k + 3 {
            return Err(Error::shape(
                "offset",
                format!("K+3 = {}", k + 3),
                a.offset.len(),
            ));
        }
        if a.jaw_weights.len() != nv3 / 3 {
            return Err(Error::shape(
                "jaw_weights",
                format!("V = {}", nv3 / 3),
                a.jaw_weights.len(),
            ));
        }
        for (i, nm) in a.names.iter().enumerate() {
            if a.names[..i].contains(nm) {
                return Err(Error::invalid(format!("duplicate control name `{nm}`")));
            }
        }
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        if !(finite(&a.template)
            && finite(&a.shape_basis)
            && finite(&a.beta)
            && finite(&a.expr_basis)
            && finite(&a.map)
            && finite(&a.offset)
            && finite(&a.jaw_weights))
        {
            return Err(Error::invalid("PCA rig arrays must be finite"));
        }
        // Skinning weights are a partition of unity: the jaw's share lies in [0, 1] (the
        // fixed-θ Gram matrices weight vertices by w(1 − w) ≥ 0). Round-off of summed weights
        // (within 1e-6) is clamped.
        let tol = 1e-6;
        if let Some(i) = a
            .jaw_weights
            .iter()
            .position(|w| !(-tol..=1.0 + tol).contains(w))
        {
            return Err(Error::invalid(format!(
                "jaw weight of vertex {i} is {}: expected a value in [0, 1]",
                a.jaw_weights[i]
            )));
        }
        let mut a = a;
        a.jaw_weights
            .iter_mut()
            .for_each(|w| *w = w.clamp(0.0, 1.0));
        let mut base = a.template.clone();
        for (s, &b) in a.beta.iter().enumerate() {
            if b != 0.0 {
                crate::linalg::axpy(b, &a.shape_basis[s * nv3..(s + 1) * nv3], &mut base);
            }
        }
        let offset = if a.offset.is_empty() {
            vec![0.0; k + 3]
        } else {
            a.offset
        };
        let mut rig = PcaRig {
            inputs: Inputs::new(a.names, vec![(0.0, 1.0); n], Vec::new()),
            base,
            expr: a.expr_basis,
            map: a.map,
            offset,
            k,
            jaw: a.jaw_joint,
            wj: a.jaw_weights,
            kind,
            topology: a.topology,
        };
        rig.inputs.theta = match kind {
            PcaParams::Expr => rig.expr.clone(),
            PcaParams::Map => rig.map.clone(),
            PcaParams::Both => [rig.expr.as_slice(), rig.map.as_slice()].concat(),
        };
        Ok(rig)
    }

    /// The semantic FLAME rig (Section 6.3) from a FLAME-structured model: the first K
    /// expression directions (K = rows of `map` − 3), identity β (≤ the model's shape
    /// directions, zero-padded), the jaw (joint 2) rotating about its regressed rest position
    /// with the summed skinning weights of the jaw and its descendants. `map` is B, (K+3) × n
    /// with n = `names.len()`; `offset` is g (K+3) or None.
    pub fn from_flame(
        model: &FlameModel,
        map: &Mat<f64>,
        offset: Option<&[f64]>,
        names: Vec<String>,
        beta: &[f64],
        kind: PcaParams,
    ) -> Result<Self> {
        let n = names.len();
        if map.ncols() != n {
            return Err(Error::shape(
                "semantic map columns",
                format!("one per semantic control name ({n})"),
                map.ncols(),
            ));
        }
        if map.nrows() < 3 || map.nrows() - 3 > model.n_expr() {
            return Err(Error::shape(
                "semantic map rows",
                format!(
                    "K + 3 with K ≤ {} (the model's expression directions) plus 3 jaw angles",
                    model.n_expr()
                ),
                map.nrows(),
            ));
        }
        if beta.len() > model.n_shape {
            return Err(Error::shape(
                "identity beta",
                format!("at most {} (the model's shape directions)", model.n_shape),
                beta.len(),
            ));
        }
        if model.n_joints() <= FLAME_JAW {
            return Err(Error::invalid(format!(
                "FLAME model has {} joints; the jaw is joint {FLAME_JAW}",
                model.n_joints()
            )));
        }
        let k = map.nrows() - 3;
        let nv = model.n_vertices();
        let nd = model.n_dirs;
        // shapedirs (V, 3, D) C-order → column-major 3V × (count) from direction `first`.
        let dirs = |first: usize, count: usize| -> Vec<f64> {
            let mut out = vec![0.0; 3 * nv * count];
            for c in 0..count {
                for i in 0..3 * nv {
                    out[c * 3 * nv + i] = model.shapedirs[i * nd + first + c];
                }
            }
            out
        };
        let template = model.v_template.clone();
        let shape_basis = dirs(0, beta.len());
        let mut neutral = template.clone();
        for (s, &b) in beta.iter().enumerate() {
            crate::linalg::axpy(b, &shape_basis[s * 3 * nv..(s + 1) * 3 * nv], &mut neutral);
        }
        let mut jaw = [0.0; 3];
        for v in 0..nv {
            let w = model.j_regressor[FLAME_JAW * nv + v];
            for d in 0..3 {
                jaw[d] += w * neutral[3 * v + d];
            }
        }
        let jaw_set = model.descendants(FLAME_JAW);
        let nj = model.n_joints();
        let jaw_weights = (0..nv)
            .map(|v| jaw_set.iter().map(|&j| model.weights[v * nj + j]).sum())
            .collect();
        let mut map_cm = vec![0.0; (k + 3) * n];
        for j in 0..n {
            for r in 0..k + 3 {
                map_cm[j * (k + 3) + r] = map[(r, j)];
            }
        }
        let topology = Some(Topology {
            faces: model.faces.iter().map(|f| f.to_vec()).collect(),
            ..Default::default()
        });
        PcaRig::new(
            PcaArrays {
                names,
                template,
                shape_basis,
                beta: beta.to_vec(),
                expr_basis: dirs(model.n_shape, k),
                n_expr: k,
                map: map_cm,
                offset: offset.map(|o| o.to_vec()).unwrap_or_default(),
                jaw_joint: jaw,
                jaw_weights,
                topology,
            },
            kind,
        )
    }

    /// Sets the control bounds.
    pub fn set_bounds(&mut self, bounds: Vec<(f64, f64)>) -> Result<()> {
        if bounds.len() != self.inputs.names.len() {
            return Err(Error::shape(
                "bounds",
                self.inputs.names.len(),
                bounds.len(),
            ));
        }
        self.inputs.bounds = bounds;
        Ok(())
    }
    /// Scales the rig's geometry by `s` (a change of length unit): the neutral, the expression
    /// basis S_expr (in θ where θ holds it) and the jaw joint; the semantic map and the jaw's
    /// axis-angle are unitless. Afterwards R(c; θ) = s·R_before(c; θ_before).
    pub fn scale_units(&mut self, s: f64) -> Result<()> {
        self.inputs.change_unit("PCA rig", s)?;
        let n_expr = self.expr.len();
        self.base.iter_mut().for_each(|x| *x *= s);
        self.expr.iter_mut().for_each(|x| *x *= s);
        self.jaw.iter_mut().for_each(|x| *x *= s);
        if self.has_expr() {
            self.inputs.theta[..n_expr].iter_mut().for_each(|x| *x *= s);
        }
        Ok(())
    }
    /// Which arrays θ holds.
    pub fn param_kind(&self) -> PcaParams {
        self.kind
    }
    /// Number of vertices V.
    pub fn n_vertices(&self) -> usize {
        self.base.len() / 3
    }
    /// Number of expression coefficients K.
    pub fn n_expr(&self) -> usize {
        self.k
    }
    /// The identity neutral template + S_shape·β (3V).
    pub fn base(&self) -> &[f64] {
        &self.base
    }
    /// The jaw joint's rest position.
    pub fn jaw_joint(&self) -> [f64; 3] {
        self.jaw
    }
    /// Per-vertex jaw weights.
    pub fn jaw_weights(&self) -> &[f64] {
        &self.wj
    }
    /// Offset g (K+3).
    pub fn offset(&self) -> &[f64] {
        &self.offset
    }
    /// S_expr (3V × K, column-major) under parameters θ.
    pub fn expr_basis<'a>(&'a self, theta: &'a [f64]) -> &'a [f64] {
        match self.kind {
            PcaParams::Map => &self.expr,
            _ => &theta[..self.expr.len()],
        }
    }
    /// B ((K+3) × n, column-major) under parameters θ.
    pub fn map<'a>(&'a self, theta: &'a [f64]) -> &'a [f64] {
        match self.kind {
            PcaParams::Expr => &self.map,
            PcaParams::Map => theta,
            PcaParams::Both => &theta[self.expr.len()..],
        }
    }
    /// PCA coefficients φ = B·s + g (K+3): expression, then jaw axis-angle.
    pub fn coefficients(&self, s: &[f64], theta: &[f64]) -> Vec<f64> {
        let b = self.map(theta);
        let k3 = self.k + 3;
        let mut phi = self.offset.clone();
        for (j, &sj) in s.iter().enumerate() {
            if sj != 0.0 {
                crate::linalg::axpy(sj, &b[j * k3..(j + 1) * k3], &mut phi);
            }
        }
        phi
    }
    fn has_expr(&self) -> bool {
        self.kind != PcaParams::Map
    }
    fn has_map(&self) -> bool {
        self.kind != PcaParams::Expr
    }
    /// Whether the entries of θ that `subset` asks for (all of θ when None) include the
    /// semantic map's: the θ-products form the map's parts (a pass over S_expr) only then.
    fn wants_map(&self, subset: Option<&ParamSubset>) -> bool {
        let off = self.map_offset();
        self.has_map()
            && subset.is_none_or(|s| s.blocks().iter().any(|b| !b.is_empty() && b.end > off))
    }
    fn map_offset(&self) -> usize {
        if self.kind == PcaParams::Both {
            self.expr.len()
        } else {
            0
        }
    }
    fn state(&self, s: &[f64], theta: &[f64]) -> State {
        let phi = self.coefficients(s, theta);
        let sb = self.expr_basis(theta);
        let nv3 = self.base.len();
        let mut u = self.base.clone();
        for k in 0..self.k {
            if phi[k] != 0.0 {
                crate::linalg::axpy(phi[k], &sb[k * nv3..(k + 1) * nv3], &mut u);
            }
        }
        let (r, d1, d2) = rodrigues([phi[self.k], phi[self.k + 1], phi[self.k + 2]]);
        State { phi, u, r, d1, d2 }
    }
    /// Q x per vertex: (1 − w) x + w R x.
    fn q_apply(&self, r: &M3, x: &[f64], transpose: bool) -> Vec<f64> {
        let mut out = vec![0.0; x.len()];
        for (i, (o, xi)) in out.chunks_exact_mut(3).zip(x.chunks_exact(3)).enumerate() {
            let w = self.wj[i];
            let rx = if transpose { mtv(r, xi) } else { mv(r, xi) };
            for d in 0..3 {
                o[d] = (1.0 - w) * xi[d] + w * rx[d];
            }
        }
        out
    }
    /// The jaw skinning: v_i = u_i + w_i (R − I)(u_i − j).
    fn skin_into(&self, u: &[f64], r: &M3, out: &mut [f64]) {
        for (i, o) in out.chunks_exact_mut(3).enumerate() {
            let w = self.wj[i];
            let d = [
                u[3 * i] - self.jaw[0],
                u[3 * i + 1] - self.jaw[1],
                u[3 * i + 2] - self.jaw[2],
            ];
            let rd = mv(r, &d);
            for a in 0..3 {
                o[a] = u[3 * i + a] + w * (rd[a] - d[a]);
            }
        }
    }
    /// ∂v/∂φ_jaw,a: w_i · M (u_i − j) per vertex, for M = ∂R/∂ω_a (or any 3×3).
    fn jaw_apply(&self, u: &[f64], m: &M3) -> Vec<f64> {
        let mut out = vec![0.0; u.len()];
        for (i, o) in out.chunks_exact_mut(3).enumerate() {
            let w = self.wj[i];
            if w == 0.0 {
                continue;
            }
            let d = [
                u[3 * i] - self.jaw[0],
                u[3 * i + 1] - self.jaw[1],
                u[3 * i + 2] - self.jaw[2],
            ];
            let md = mv(m, &d);
            for c in 0..3 {
                o[c] = w * md[c];
            }
        }
        out
    }
    /// ρ = w_i Mᵀ r_i per vertex.
    fn jaw_adjoint(&self, m: &M3, r: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; r.len()];
        for (i, (o, ri)) in out.chunks_exact_mut(3).zip(r.chunks_exact(3)).enumerate() {
            let w = self.wj[i];
            if w != 0.0 {
                let t = mtv(m, ri);
                for c in 0..3 {
                    o[c] = w * t[c];
                }
            }
        }
        out
    }
    /// S_exprᵀ v for several v in one pass over S_expr (column k read once for all of them):
    /// out[t][k] = S_kᵀ v_t. S_expr is the largest array (3V×K); the θ-products are
    /// memory-bound on it.
    fn basis_dots(&self, theta: &[f64], vs: &[&[f64]]) -> Vec<Vec<f64>> {
        let sb = self.expr_basis(theta);
        let nv3 = self.base.len();
        let mut out = vec![vec![0.0; self.k]; vs.len()];
        for k in 0..self.k {
            let col = &sb[k * nv3..(k + 1) * nv3];
            for (t, v) in vs.iter().enumerate() {
                out[t][k] = crate::linalg::dot(col, v);
            }
        }
        out
    }
    /// (∂v/∂φ)ᵀ r and z = Qᵀ r.
    fn grad_phi(&self, st: &State, theta: &[f64], r: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let z = self.q_apply(&st.r, r, true);
        let mut g = self.basis_dots(theta, &[&z]).remove(0);
        self.push_jaw_grad(st, r, &mut g);
        (z, g)
    }
    /// Appends the 3 jaw entries of (∂v/∂φ)ᵀ r.
    fn push_jaw_grad(&self, st: &State, r: &[f64], g: &mut Vec<f64>) {
        for a in 0..3 {
            g.push(crate::linalg::dot(&self.jaw_apply(&st.u, &st.d1[a]), r));
        }
    }
    /// Σ_m r_m ∇²_φ v_m ((K+3)², row-major) and the ρ_a = w ∂R/∂ω_aᵀ r vectors.
    fn hess_phi(&self, st: &State, theta: &[f64], r: &[f64]) -> (Vec<f64>, [Vec<f64>; 3]) {
        let rho = self.jaw_adjoints(st, r);
        let d = self.basis_dots(theta, &[&rho[0], &rho[1], &rho[2]]);
        (self.hess_phi_from(st, r, &d), rho)
    }
    /// ρ_a = w ∂R/∂ω_aᵀ r.
    fn jaw_adjoints(&self, st: &State, r: &[f64]) -> [Vec<f64>; 3] {
        [
            self.jaw_adjoint(&st.d1[0], r),
            self.jaw_adjoint(&st.d1[1], r),
            self.jaw_adjoint(&st.d1[2], r),
        ]
    }
    /// [`hess_phi`](Self::hess_phi) from the dots S_kᵀρ_a (`d[a][k]`).
    fn hess_phi_from(&self, st: &State, r: &[f64], d: &[Vec<f64>]) -> Vec<f64> {
        let k3 = self.k + 3;
        let mut h = vec![0.0; k3 * k3];
        for k in 0..self.k {
            for a in 0..3 {
                let v = d[a][k];
                h[k * k3 + self.k + a] = v;
                h[(self.k + a) * k3 + k] = v;
            }
        }
        for a in 0..3 {
            for b in 0..3 {
                h[(self.k + a) * k3 + self.k + b] =
                    crate::linalg::dot(&self.jaw_apply(&st.u, &st.d2[a][b]), r);
            }
        }
        h
    }
    /// Packed θ-vector over `subset` (or all of θ): `fe(k, i)` for S_expr entry (i, k),
    /// `fm(k, j)` for B entry (k, j).
    fn per_entry(
        &self,
        subset: Option<&ParamSubset>,
        fe: impl Fn(usize, usize) -> f64,
        fm: impl Fn(usize, usize) -> f64,
    ) -> Vec<f64> {
        let nv3 = self.base.len();
        let k3 = self.k + 3;
        let off = self.map_offset();
        let full = std::slice::from_ref(&(0..self.inputs.theta.len())).to_vec();
        let blocks = subset.map_or(full.as_slice(), |s| s.blocks());
        let mut out = Vec::with_capacity(blocks.iter().map(|b| b.len()).sum());
        for b in blocks {
            for e in b.clone() {
                out.push(if self.has_expr() && e < self.expr.len() {
                    fe(e / nv3, e % nv3)
                } else {
                    let e = e - off;
                    fm(e % k3, e / k3)
                });
            }
        }
        out
    }
    fn expr_block(&self, k: usize) -> std::ops::Range<usize> {
        let nv3 = self.base.len();
        k * nv3..(k + 1) * nv3
    }
    fn map_block(&self, j: usize) -> std::ops::Range<usize> {
        let k3 = self.k + 3;
        let off = self.map_offset();
        off + j * k3..off + (j + 1) * k3
    }
}

/// A [`PcaRig`] at one θ ([`FastProducts::fix_theta`](super::FastProducts::fix_theta)). With U = S_expr·B_expr (3V×n) and
/// u0 = base + S_expr·g_expr formed once, u(s) = u0 + U s costs the active controls only, and
/// ∂v/∂s = Q U + Jaw·B_jaw (Q = per-vertex (1 − w)I + wR, Jaw = the 3 jaw columns). The
/// Gauss-Newton matrix never forms ∂v/∂s: with QᵢᵀQᵢ = I − ωᵢ(1 − cos t)(I − aaᵀ),
/// ωᵢ = 2wᵢ(1 − wᵢ) (zero off the jaw's blend zone), R = rotation by t about a,
///   (QU)ᵀ(QU) = G0 − b(t)·(t²·G1 − Σ_de φ_d φ_e G_de),   b(t) = (1 − cos t)/t²,
/// G0 = UᵀU, G_de = Σᵢ ωᵢ U_{i,d}ᵀU_{i,e} (over the blend zone), G1 = Σ_d G_dd; the jaw terms
/// add (QU)ᵀJaw·B_jaw (+ transpose) and B_jawᵀ(JawᵀJaw)B_jaw.
struct FixedPca<'a> {
    rig: &'a PcaRig,
    theta: &'a [f64],
    u0: Vec<f64>,
    /// U, column-major 3V×n.
    u: Mat<f64>,
    g0: Mat<f64>,
    /// All G_de at once (3n×3n, block (d, e) = G_de): the Gram matrix of [√ω U_0 | √ω U_1 |
    /// √ω U_2] over the blend zone, U_d = the rows of coordinate d.
    gde: Mat<f64>,
    /// The moments of the reduced frame models, formed on the first [`FixedRig::frame_model`].
    moments: std::sync::OnceLock<Moments>,
}

/// φ_jaw, u(s), R, ∂R/∂ω and ∂²R/∂ω² of a [`FixedPca`] at s.
type FixedState = ([f64; 3], Vec<f64>, M3, [M3; 3], [[M3; 3]; 3]);

/// The Gram matrix of [√ω U_0 | √ω U_1 | √ω U_2] (3n×3n, block (d, e) = Σᵢ ωᵢ U_idᵀU_ie) over
/// the vertices where `sqrt_weight(w)` = √ω ≠ 0 (U_d = the rows of coordinate d of U), as one
/// [`crate::linalg::gram`] (the full symmetric matrix; computed as its lower triangle in
/// fixed parallel blocks).
fn zone_gram(u: &Mat<f64>, wj: &[f64], sqrt_weight: impl Fn(f64) -> f64) -> Mat<f64> {
    let n = u.ncols();
    let zone: Vec<usize> = (0..wj.len())
        .filter(|&i| sqrt_weight(wj[i]) != 0.0)
        .collect();
    let rows = Mat::from_fn(zone.len(), 3 * n, |z, col| {
        let i = zone[z];
        sqrt_weight(wj[i]) * u[(3 * i + col / n, col % n)]
    });
    crate::linalg::gram(&rows)
}

/// G_de s for all nine (d, e) (index 3d + e) from a [`zone_gram`], times `scale`: for each e,
/// the e-th block column times s (columns of s's zeros skipped).
fn zone_mv(g3: &Mat<f64>, s: &[f64], scale: f64) -> Vec<Vec<f64>> {
    let n = s.len();
    let mut out = vec![vec![0.0; n]; 9];
    for e in 0..3 {
        for (j, &sj) in s.iter().enumerate() {
            if sj != 0.0 {
                let col = g3.col_as_slice(e * n + j);
                for d in 0..3 {
                    crate::linalg::axpy(scale * sj, &col[d * n..(d + 1) * n], &mut out[3 * d + e]);
                }
            }
        }
    }
    out
}

impl<'a> FixedPca<'a> {
    fn new(rig: &'a PcaRig, theta: &'a [f64]) -> Self {
        let nv3 = rig.base.len();
        let (k, k3, n) = (rig.k, rig.k + 3, rig.inputs.names.len());
        let sb = rig.expr_basis(theta);
        let b = rig.map(theta);
        let s_mat = faer::MatRef::from_column_major_slice(sb, nv3, k);
        let b_expr = faer::MatRef::from_column_major_slice(b, k3, n).subrows(0, k);
        // U = S_expr·B_expr: a sparse map (each semantic control drives a few coefficients)
        // costs 3V per nonzero, column by column; a dense one is one matrix product.
        let nnz = (0..n)
            .map(|j| b[j * k3..j * k3 + k].iter().filter(|&&x| x != 0.0).count())
            .sum::<usize>();
        let u = if 4 * nnz <= k * n {
            let cols: Vec<Vec<f64>> = (0..n)
                .into_par_iter()
                .map(|j| {
                    let mut col = vec![0.0; nv3];
                    for (kk, &bk) in b[j * k3..j * k3 + k].iter().enumerate() {
                        if bk != 0.0 {
                            crate::linalg::axpy(bk, &sb[kk * nv3..(kk + 1) * nv3], &mut col);
                        }
                    }
                    col
                })
                .collect();
            Mat::from_fn(nv3, n, |i, j| cols[j][i])
        } else {
            s_mat * b_expr
        };
        let mut u0 = rig.base.clone();
        for (kk, &g) in rig.offset[..k].iter().enumerate() {
            if g != 0.0 {
                crate::linalg::axpy(g, &sb[kk * nv3..(kk + 1) * nv3], &mut u0);
            }
        }
        let g0 = crate::linalg::gram(&u);
        // The blend zone (0 < w < 1), ω = 2w(1 − w).
        let gde = zone_gram(&u, &rig.wj, |w| (2.0 * w * (1.0 - w)).sqrt());
        FixedPca {
            rig,
            theta,
            u0,
            u,
            g0,
            gde,
            moments: std::sync::OnceLock::new(),
        }
    }
    /// φ_jaw, u(s) and the rotation with its first derivatives.
    fn state(&self, s: &[f64]) -> FixedState {
        let rig = self.rig;
        let (k, k3) = (rig.k, rig.k + 3);
        let b = rig.map(self.theta);
        let mut w = [rig.offset[k], rig.offset[k + 1], rig.offset[k + 2]];
        for (j, &sj) in s.iter().enumerate() {
            if sj != 0.0 {
                for a in 0..3 {
                    w[a] += sj * b[j * k3 + k + a];
                }
            }
        }
        // u = u0 + U s over the active controls only (a tracked expression has few).
        let mut u = self.u0.clone();
        crate::linalg::matvec_add(&self.u, s, &mut u);
        let (r, d1, d2) = rodrigues(w);
        (w, u, r, d1, d2)
    }
    /// The jaw rows of B: B_jaw[a][j].
    fn b_jaw(&self) -> [Vec<f64>; 3] {
        let rig = self.rig;
        let (k, k3) = (rig.k, rig.k + 3);
        let b = rig.map(self.theta);
        std::array::from_fn(|a| {
            (0..rig.inputs.names.len())
                .map(|j| b[j * k3 + k + a])
                .collect()
        })
    }
}

impl super::FixedRig for FixedPca<'_> {
    fn eval(&self, c: &[f64]) -> Vec<f64> {
        self.skin(&self.state(c))
    }
    fn vjp_c(&self, c: &[f64], res: &[f64]) -> Vec<f64> {
        let st = self.state(c);
        self.products(&st, Some(res), false).0
    }
    fn jvp_c(&self, c: &[f64], dc: &[f64]) -> Vec<f64> {
        // Q(U δc) + Σ_a (B_jaw δc)_a Jaw_a.
        let (_, u, r, d1, _) = self.state(c);
        let ud = &self.u * Mat::from_fn(dc.len(), 1, |j, _| dc[j]);
        let mut out = self.rig.q_apply(&r, ud.col_as_slice(0), false);
        let bj = self.b_jaw();
        for a in 0..3 {
            let e: f64 = bj[a].iter().zip(dc).map(|(b, d)| b * d).sum();
            if e != 0.0 {
                crate::linalg::axpy(e, &self.rig.jaw_apply(&u, &d1[a]), &mut out);
            }
        }
        out
    }
    fn residual_hessian_c(&self, c: &[f64], res: &[f64]) -> Option<Mat<f64>> {
        // Bᵀ H_φ B with H_φ's expression-jaw block S_kᵀρ_a folded into X_a = Uᵀρ_a (one
        // product on U instead of three passes over S_expr) and its jaw-jaw block.
        let n = c.len();
        let (_, u, _, d1, d2) = self.state(c);
        let rig = self.rig;
        let rho: Vec<Vec<f64>> = (0..3).map(|a| rig.jaw_adjoint(&d1[a], res)).collect();
        let z = Mat::from_fn(res.len(), 3, |i, a| rho[a][i]);
        let x = self.u.transpose() * &z;
        let hjj: [[f64; 3]; 3] = std::array::from_fn(|a| {
            std::array::from_fn(|b| crate::linalg::dot(&self.rig.jaw_apply(&u, &d2[a][b]), res))
        });
        let bj = self.b_jaw();
        Some(Mat::from_fn(n, n, |i, j| {
            let mut s = 0.0;
            for a in 0..3 {
                s += x[(i, a)] * bj[a][j] + bj[a][i] * x[(j, a)];
                for b in 0..3 {
                    s += bj[a][i] * hjj[a][b] * bj[b][j];
                }
            }
            s
        }))
    }
    fn gauss_newton(&self, c: &[f64]) -> Mat<f64> {
        let st = self.state(c);
        self.products(&st, None, true).1
    }
    fn residual_model(&self, c: &[f64], target: &[f64]) -> (Vec<f64>, Vec<f64>, Mat<f64>) {
        let st = self.state(c);
        let r = crate::linalg::sub(&self.skin(&st), target);
        let (g, h) = self.products(&st, Some(&r), true);
        (r, g, h)
    }
    fn frame_model(&self, target: &[f64]) -> Option<Box<dyn super::FrameModel + '_>> {
        self.frame_models(&[target]).and_then(|mut v| v.pop())
    }
    fn frame_models(&self, targets: &[&[f64]]) -> Option<Vec<Box<dyn super::FrameModel + '_>>> {
        let m = self.moments.get_or_init(|| Moments::new(self));
        Some(
            PcaFrame::batch(self, m, targets)
                .into_iter()
                .map(|f| Box::new(f) as Box<dyn super::FrameModel>)
                .collect(),
        )
    }
    fn prepare_frame_models(&self) {
        self.moments.get_or_init(|| Moments::new(self));
    }
}

/// The per-θ half of the reduced frame models of a [`FixedPca`] ([`PcaFrame`]). With
/// d_i = c0_i + U_i s (c0 = u0 − j: the vertex relative to the jaw joint before the jaw turns,
/// U_i the vertex's 3 rows of U) and the vertex weights σ_i = w_i(1 − w_i), ρ_i = w_i²:
///   G^ω_de = Σᵢ ωᵢ U_idᵀU_ie,  π^ω_de = Σᵢ ωᵢ c0_id U_ie,  κ^ω_de = Σᵢ ωᵢ c0_id c0_ie,
/// so that D^ω_de(s) = Σᵢ ωᵢ d_id d_ie = κ^ω_de + π^ω_deᵀs + sᵀN^ω_de(s) and
/// N^ω_de(s) = Σᵢ ωᵢ U_idᵀ d_ie = π^ω_ed + G^ω_de s. (G^σ = G_de/2 of [`FixedPca`].)
struct Moments {
    /// U's rows of coordinate e (V×n), e = 0, 1, 2: the per-target products.
    ue: [Mat<f64>; 3],
    c0: Vec<f64>,
    /// Σᵢ qᵢ U_iᵀU_i with qᵢ = (1 − wᵢ)² + wᵢ² = 1 − 2σᵢ: G0 − 2 Σ_d G^σ_dd.
    gq: Mat<f64>,
    /// Σᵢ qᵢ U_iᵀc0_i and Σᵢ qᵢ‖c0_i‖².
    pq: Vec<f64>,
    kq: f64,
    /// All G^ρ_de ([`zone_gram`] with √ρ = w).
    gr: Mat<f64>,
    /// For (d, e) = (0,0), (0,1), (0,2), (1,1), (1,2), (2,2): 2G^σ_dd, and 2(G^σ_de + G^σ_ed)
    /// for d < e (what Σ_de (R + Rᵀ)_de G^σ_de sums with the weights (R_de + R_ed)/2).
    gsym: Vec<(usize, usize, Mat<f64>)>,
    /// π^σ_ed and π^ρ_ed at index 3d + e (the constant of N_de).
    ps_t: Vec<Vec<f64>>,
    pr_t: Vec<Vec<f64>>,
    /// π^σ_de and π^ρ_de at index 3d + e.
    ps: Vec<Vec<f64>>,
    pr: Vec<Vec<f64>>,
    ks: M3,
    kr: M3,
}

impl Moments {
    fn new(f: &FixedPca) -> Self {
        let rig = f.rig;
        let (nv, n) = (rig.wj.len(), f.u.ncols());
        let c0: Vec<f64> = (0..3 * nv).map(|i| f.u0[i] - rig.jaw[i % 3]).collect();
        let ue: [Mat<f64>; 3] =
            std::array::from_fn(|e| Mat::from_fn(nv, n, |i, j| f.u[(3 * i + e, j)]));
        let gr = zone_gram(&f.u, &rig.wj, |w| w);
        let g = &f.gde;
        let block = |d: usize, e: usize| g.submatrix(d * n, e * n, n, n).to_owned();
        let gsym = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
            .iter()
            .map(|&(d, e)| {
                let m = if d == e {
                    block(d, d)
                } else {
                    block(d, e) + block(e, d)
                };
                (d, e, m)
            })
            .collect();
        let mut gq = f.g0.clone();
        for d in 0..3 {
            gq -= block(d, d);
        }
        // π: per coordinate e, one product of U_e with the six weighted columns ω c0_d.
        let wts = |w: f64| [w * (1.0 - w), w * w];
        let mut ps = vec![Vec::new(); 9];
        let mut pr = vec![Vec::new(); 9];
        for e in 0..3 {
            let cols = Mat::from_fn(nv, 6, |i, col| {
                wts(rig.wj[i])[col / 3] * c0[3 * i + col % 3]
            });
            let p = ue[e].transpose() * &cols;
            for d in 0..3 {
                ps[3 * d + e] = p.col_as_slice(d).to_vec();
                pr[3 * d + e] = p.col_as_slice(3 + d).to_vec();
            }
        }
        let kappa = |t: usize| -> M3 {
            std::array::from_fn(|d| {
                std::array::from_fn(|e| {
                    (0..nv)
                        .map(|i| wts(rig.wj[i])[t] * c0[3 * i + d] * c0[3 * i + e])
                        .sum()
                })
            })
        };
        let transposed = |p: &[Vec<f64>]| -> Vec<Vec<f64>> {
            (0..9).map(|ix| p[3 * (ix % 3) + ix / 3].clone()).collect()
        };
        let qc = Mat::from_fn(3 * nv, 1, |i, _| {
            let w = rig.wj[i / 3];
            (1.0 - 2.0 * w * (1.0 - w)) * c0[i]
        });
        let pq = (f.u.transpose() * &qc).col_as_slice(0).to_vec();
        let kq = (0..3 * nv).map(|i| qc[(i, 0)] * c0[i]).sum();
        let (ks, kr) = (kappa(0), kappa(1));
        Moments {
            ue,
            c0,
            gq,
            pq,
            kq,
            gr,
            gsym,
            ps_t: transposed(&ps),
            pr_t: transposed(&pr),
            ps,
            pr,
            ks,
            kr,
        }
    }
}

/// The reduced data term of one target z (relative to the jaw joint, z_i = v_i − j) on a
/// [`FixedPca`] ([`super::FrameModel`]). With r_i = (1 − w_i) d_i + w_i R d_i − z_i,
///   ‖r‖² = Σ_d D^q_dd + 2 Σ_de R_de (D^σ_de − T_de) − 2(zᵀc0 + hᵀs) + 2 Σ_d T_dd + ‖z‖²,
/// T_de(s) = Σᵢ wᵢ z_id d_ie = τ_de + t_deᵀs, h = Uᵀz: the per-target products t_de, h (one
/// pass over U) are formed here once; everything at s is O(n²). The gradient and the
/// Gauss-Newton matrix follow from the same moments:
///   Jᵀr = N^q + Σ_de R_de (N^σ_de + N^σ_ed − t_de) + Σ_a b_a Σ_de ∂R_de/∂φ_a (D^σ_de − T_de)
///         − h + Σ_d t_dd,
///   JᵀJ = G^q + Σ_de (R + Rᵀ)_de G^σ_de + X B_jaw + B_jawᵀXᵀ + B_jawᵀ K B_jaw,
/// X_a = Σ_de (M_a)_de N^σ_de + (RᵀM_a)_de N^ρ_de, K_ab = Σ_de (M_aᵀM_b)_de D^ρ_de,
/// M_a = ∂R/∂φ_a, b_a = the jaw rows of B.
struct PcaFrame<'a> {
    f: &'a FixedPca<'a>,
    m: &'a Moments,
    h: Vec<f64>,
    /// t_de at index 3d + e.
    t: Vec<Vec<f64>>,
    tau: M3,
    zc: f64,
    zz: f64,
}

/// What [`PcaFrame`] evaluates at s.
struct FrameAt {
    r: M3,
    d1: [M3; 3],
    /// N^σ_de and N^ρ_de (N^ρ and D^ρ only with derivatives), index 3d + e.
    ns: Vec<Vec<f64>>,
    nr: Vec<Vec<f64>>,
    ds: M3,
    dr: M3,
    tt: M3,
    /// Σ_d D^q_dd and N^q.
    dq: f64,
    nq: Vec<f64>,
}

impl<'a> PcaFrame<'a> {
    /// The frame models of several targets: per coordinate e, one matrix product
    /// U_eᵀ[z_e, w∘z_0, w∘z_1, w∘z_2] over all targets (U read once for the batch).
    fn batch(f: &'a FixedPca<'a>, m: &'a Moments, targets: &[&[f64]]) -> Vec<Self> {
        let rig = f.rig;
        let (nv, n, k) = (rig.wj.len(), f.u.ncols(), targets.len());
        let z: Vec<Vec<f64>> = targets
            .iter()
            .map(|t| (0..3 * nv).map(|i| t[i] - rig.jaw[i % 3]).collect())
            .collect();
        let prods: Vec<Mat<f64>> = (0..3)
            .map(|e| {
                let zm = Mat::from_fn(nv, 4 * k, |i, col| {
                    let (t, c) = (col / 4, col % 4);
                    if c == 0 {
                        z[t][3 * i + e]
                    } else {
                        rig.wj[i] * z[t][3 * i + c - 1]
                    }
                });
                m.ue[e].transpose() * &zm
            })
            .collect();
        z.into_iter()
            .enumerate()
            .map(|(t, z)| {
                let mut h = vec![0.0; n];
                let mut tv = vec![Vec::new(); 9];
                for (e, p) in prods.iter().enumerate() {
                    crate::linalg::axpy(1.0, p.col_as_slice(4 * t), &mut h);
                    for d in 0..3 {
                        tv[3 * d + e] = p.col_as_slice(4 * t + 1 + d).to_vec();
                    }
                }
                let mut tau = [[0.0; 3]; 3];
                for i in 0..nv {
                    for d in 0..3 {
                        for e in 0..3 {
                            tau[d][e] += rig.wj[i] * z[3 * i + d] * m.c0[3 * i + e];
                        }
                    }
                }
                PcaFrame {
                    f,
                    m,
                    h,
                    t: tv,
                    tau,
                    zc: crate::linalg::dot(&z, &m.c0),
                    zz: crate::linalg::norm2(&z),
                }
            })
            .collect()
    }

    /// φ_jaw at s.
    fn jaw(&self, s: &[f64]) -> [f64; 3] {
        let rig = self.f.rig;
        let (k, k3) = (rig.k, rig.k + 3);
        let b = rig.map(self.f.theta);
        let mut w = [rig.offset[k], rig.offset[k + 1], rig.offset[k + 2]];
        for (j, &sj) in s.iter().enumerate() {
            if sj != 0.0 {
                for a in 0..3 {
                    w[a] += sj * b[j * k3 + k + a];
                }
            }
        }
        w
    }

    /// The moments at s; N^ρ only when `derivs`.
    fn at(&self, s: &[f64], derivs: bool) -> FrameAt {
        let (f, m) = (self.f, self.m);
        let (r, d1, _) = rodrigues(self.jaw(s));
        let dot = crate::linalg::dot;
        // N_de = π_ed + G_de s (G^σ = G_de/2 of the fixed rig).
        let n_of = |g: &Mat<f64>, p_t: &[Vec<f64>], scale: f64| -> Vec<Vec<f64>> {
            let mut v = zone_mv(g, s, scale);
            for (x, p) in v.iter_mut().zip(p_t) {
                crate::linalg::axpy(1.0, p, x);
            }
            v
        };
        let ns = n_of(&f.gde, &m.ps_t, 0.5);
        let moments = |nn: &[Vec<f64>], p: &[Vec<f64>], k: &M3| -> M3 {
            std::array::from_fn(|d| {
                std::array::from_fn(|e| k[d][e] + dot(&p[3 * d + e], s) + dot(s, &nn[3 * d + e]))
            })
        };
        let ds = moments(&ns, &m.ps, &m.ks);
        let (nr, dr) = if derivs {
            let nr = n_of(&m.gr, &m.pr_t, 1.0);
            let dr = moments(&nr, &m.pr, &m.kr);
            (nr, dr)
        } else {
            (Vec::new(), [[0.0; 3]; 3])
        };
        let tt: M3 = std::array::from_fn(|d| {
            std::array::from_fn(|e| self.tau[d][e] + dot(&self.t[3 * d + e], s))
        });
        let mut nq = crate::linalg::matvec(&m.gq, s);
        crate::linalg::axpy(1.0, &m.pq, &mut nq);
        let dq = m.kq + dot(&m.pq, s) + dot(s, &nq);
        FrameAt {
            r,
            d1,
            ns,
            nr,
            ds,
            dr,
            tt,
            dq,
            nq,
        }
    }

    /// Jᵀr at s (see the struct docs).
    fn grad_at(&self, c: &[f64], a: &FrameAt) -> Vec<f64> {
        let n = c.len();
        let bj = self.f.b_jaw();
        let r = &a.r;
        let mut g = a.nq.clone();
        crate::linalg::axpy(-1.0, &self.h, &mut g);
        for d in 0..3 {
            crate::linalg::axpy(1.0, &self.t[4 * d], &mut g);
            for e in 0..3 {
                let (de, ed) = (3 * d + e, 3 * e + d);
                for j in 0..n {
                    g[j] += r[d][e] * (a.ns[de][j] + a.ns[ed][j] - self.t[de][j]);
                }
            }
        }
        for (ax, b) in bj.iter().enumerate() {
            let mut coef = 0.0;
            for d in 0..3 {
                for e in 0..3 {
                    coef += a.d1[ax][d][e] * (a.ds[d][e] - a.tt[d][e]);
                }
            }
            crate::linalg::axpy(coef, b, &mut g);
        }
        g
    }

    fn value_at(&self, s: &[f64], a: &FrameAt) -> f64 {
        let mut f = a.dq - 2.0 * (self.zc + crate::linalg::dot(&self.h, s)) + self.zz;
        for d in 0..3 {
            f += 2.0 * a.tt[d][d];
            for e in 0..3 {
                f += 2.0 * a.r[d][e] * (a.ds[d][e] - a.tt[d][e]);
            }
        }
        f
    }
}

impl super::FrameModel for PcaFrame<'_> {
    fn value(&self, c: &[f64]) -> f64 {
        self.value_at(c, &self.at(c, false))
    }
    fn value_grad(&self, c: &[f64]) -> (f64, Vec<f64>) {
        let a = self.at(c, false);
        (self.value_at(c, &a), self.grad_at(c, &a))
    }
    fn value_roundoff(&self) -> f64 {
        let m = self.m;
        let mut big = self.zz + m.kq.abs() + 2.0 * self.zc.abs();
        for d in 0..3 {
            for e in 0..3 {
                big += 2.0 * (m.ks[d][e].abs() + 2.0 * self.tau[d][e].abs());
            }
        }
        64.0 * f64::EPSILON * big
    }
    fn model(&self, c: &[f64]) -> (f64, Vec<f64>, Mat<f64>) {
        let n = c.len();
        let a = self.at(c, true);
        let value = self.value_at(c, &a);
        let g = self.grad_at(c, &a);
        let bj = self.f.b_jaw();
        let r = &a.r;
        // JᵀJ: G^q + Σ_de (R + Rᵀ)_de G^σ_de, column by column.
        let mut hm = self.m.gq.clone();
        for (d, e, gs) in &self.m.gsym {
            let coef = 0.5 * (r[*d][*e] + r[*e][*d]);
            for q in 0..n {
                crate::linalg::axpy(coef, gs.col_as_slice(q), hm.col_as_slice_mut(q));
            }
        }
        if bj.iter().any(|row| row.iter().any(|&x| x != 0.0)) {
            // X B_jaw + B_jawᵀXᵀ + B_jawᵀ K B_jaw = Σ_a (Y_a b_aᵀ + b_a Y_aᵀ) with
            // Y_a = X_a + ½ Σ_b K_ab b_b (K symmetric).
            let tr = |m: &M3| -> M3 { std::array::from_fn(|i| std::array::from_fn(|j| m[j][i])) };
            let rt = tr(r);
            let kk: M3 = std::array::from_fn(|p| {
                std::array::from_fn(|q| {
                    let mm = mul(&tr(&a.d1[p]), &a.d1[q]);
                    (0..9)
                        .map(|ix| mm[ix / 3][ix % 3] * a.dr[ix / 3][ix % 3])
                        .sum()
                })
            });
            let y: Vec<Vec<f64>> = (0..3)
                .map(|ax| {
                    let rm = mul(&rt, &a.d1[ax]);
                    let mut v = vec![0.0; n];
                    for d in 0..3 {
                        for e in 0..3 {
                            crate::linalg::axpy(a.d1[ax][d][e], &a.ns[3 * d + e], &mut v);
                            crate::linalg::axpy(rm[d][e], &a.nr[3 * d + e], &mut v);
                        }
                    }
                    for bx in 0..3 {
                        crate::linalg::axpy(0.5 * kk[ax][bx], &bj[bx], &mut v);
                    }
                    v
                })
                .collect();
            for q in 0..n {
                let col = hm.col_as_slice_mut(q);
                for ax in 0..3 {
                    crate::linalg::axpy(bj[ax][q], &y[ax], col);
                    crate::linalg::axpy(y[ax][q], &bj[ax], col);
                }
            }
        }
        (value, g, hm)
    }
}

impl FixedPca<'_> {
    /// v from a state.
    fn skin(&self, st: &FixedState) -> Vec<f64> {
        let mut out = vec![0.0; st.1.len()];
        self.rig.skin_into(&st.1, &st.2, &mut out);
        out
    }
    /// (∂v/∂s)ᵀ res (when given) and the Gauss-Newton matrix (when `gn`), sharing one product
    /// Uᵀ[Qᵀres, QᵀJaw] (n×4, one matrix product).
    fn products(&self, st: &FixedState, res: Option<&[f64]>, gn: bool) -> (Vec<f64>, Mat<f64>) {
        let n = self.rig.inputs.names.len();
        let (w, u, r, d1, _) = st;
        let jaw: Vec<Vec<f64>> = (0..3).map(|a| self.rig.jaw_apply(u, &d1[a])).collect();
        let bj = self.b_jaw();
        let jaw_driven = bj.iter().any(|row| row.iter().any(|&x| x != 0.0));
        let mut cols: Vec<Vec<f64>> = Vec::new();
        if let Some(res) = res {
            cols.push(self.rig.q_apply(r, res, true));
        }
        if gn && jaw_driven {
            cols.extend(jaw.iter().map(|j| self.rig.q_apply(r, j, true)));
        }
        let m = u.len();
        let y = if cols.is_empty() {
            Mat::<f64>::zeros(n, 0)
        } else {
            let z = Mat::from_fn(m, cols.len(), |i, t| cols[t][i]);
            self.u.transpose() * &z
        };
        let mut g = Vec::new();
        if let Some(res) = res {
            let jr: Vec<f64> = (0..3).map(|a| crate::linalg::dot(&jaw[a], res)).collect();
            g = (0..n)
                .map(|j| y[(j, 0)] + (0..3).map(|a| bj[a][j] * jr[a]).sum::<f64>())
                .collect();
        }
        if !gn {
            return (g, Mat::zeros(0, 0));
        }
        let t = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
        let bt = rodrigues_coeffs(t)[3];
        // (QU)ᵀ(QU).
        let mut h = self.g0.clone();
        for p in 0..n {
            for q in 0..n {
                let g = &self.gde;
                let mut s = t * (g[(p, q)] + g[(n + p, n + q)] + g[(2 * n + p, 2 * n + q)]);
                for d in 0..3 {
                    for e in 0..3 {
                        s -= w[d] * w[e] * g[(d * n + p, e * n + q)];
                    }
                }
                h[(p, q)] -= bt * s;
            }
        }
        // Jaw terms: X = (QU)ᵀJaw (n×3), then X·B_jaw + B_jawᵀXᵀ + B_jawᵀ(JawᵀJaw)B_jaw.
        if jaw_driven {
            let off = usize::from(res.is_some());
            let jj: [[f64; 3]; 3] = std::array::from_fn(|a| {
                std::array::from_fn(|b| crate::linalg::dot(&jaw[a], &jaw[b]))
            });
            for p in 0..n {
                for q in 0..n {
                    let mut s = 0.0;
                    for a in 0..3 {
                        s += y[(p, off + a)] * bj[a][q] + bj[a][p] * y[(q, off + a)];
                        for b in 0..3 {
                            s += bj[a][p] * jj[a][b] * bj[b][q];
                        }
                    }
                    h[(p, q)] += s;
                }
            }
        }
        (g, h)
    }
}

/// Index of the jaw joint in FLAME's kinematic tree (0 global, 1 neck, 2 jaw, 3/4 eyes).
pub const FLAME_JAW: usize = 2;

impl Rig for PcaRig {
    fn inputs(&self) -> &Inputs {
        &self.inputs
    }
    fn inputs_mut(&mut self) -> &mut Inputs {
        &mut self.inputs
    }
    fn outputs(&self) -> Outputs<'_> {
        Outputs::vertices(self.base.len(), self.topology.as_ref())
    }
    fn framework(&self) -> super::Framework {
        super::Framework::Pca
    }
    /// Affine only when θ cannot move the jaw and the map never drives it; else exact.
    fn curvature(&self) -> Curvature<'_> {
        let k3 = self.k + 3;
        let affine = self.kind == PcaParams::Expr
            && self.offset[self.k..].iter().all(|&g| g == 0.0)
            && (0..self.inputs.names.len()).all(|j| {
                self.map[j * k3 + self.k..(j + 1) * k3]
                    .iter()
                    .all(|&b| b == 0.0)
            });
        if affine {
            Curvature::Affine
        } else {
            Curvature::Exact(self)
        }
    }
    fn capabilities(&self) -> Capabilities<'_> {
        Capabilities::all(self)
    }
    fn calibration_mut(&mut self) -> Option<&mut dyn super::Calibration> {
        Some(self)
    }
    fn eval_into(&self, c: &[f64], theta: &[f64], out: &mut [f64]) {
        let st = self.state(c, theta);
        self.skin_into(&st.u, &st.r, out);
    }
    fn jvp_c(&self, c: &[f64], theta: &[f64], y: &[f64]) -> Vec<f64> {
        // (∂v/∂φ)(B y): the expression part through Q, the jaw part through its 3 columns.
        let st = self.state(c, theta);
        let (k3, nv3) = (self.k + 3, self.base.len());
        let b = self.map(theta);
        let mut eta = vec![0.0; k3];
        for (j, &yj) in y.iter().enumerate() {
            if yj != 0.0 {
                crate::linalg::axpy(yj, &b[j * k3..(j + 1) * k3], &mut eta);
            }
        }
        let sb = self.expr_basis(theta);
        let mut t = vec![0.0; nv3];
        for k in 0..self.k {
            if eta[k] != 0.0 {
                crate::linalg::axpy(eta[k], &sb[k * nv3..(k + 1) * nv3], &mut t);
            }
        }
        let mut out = self.q_apply(&st.r, &t, false);
        for a in 0..3 {
            if eta[self.k + a] != 0.0 {
                crate::linalg::axpy(eta[self.k + a], &self.jaw_apply(&st.u, &st.d1[a]), &mut out);
            }
        }
        out
    }
    fn vjp_c(&self, c: &[f64], theta: &[f64], r: &[f64]) -> Vec<f64> {
        let st = self.state(c, theta);
        let (_, g) = self.grad_phi(&st, theta, r);
        let b = self.map(theta);
        let k3 = self.k + 3;
        (0..self.inputs.names.len())
            .map(|j| crate::linalg::dot(&b[j * k3..(j + 1) * k3], &g))
            .collect()
    }
    fn vjp_theta(
        &self,
        c: &[f64],
        theta: &[f64],
        lambda: &[f64],
        subset: Option<&ParamSubset>,
    ) -> Vec<f64> {
        let st = self.state(c, theta);
        // The map's entries need (∂v/∂φ)ᵀλ (a pass over S_expr); S_expr's need z = Qᵀλ only.
        let (z, g) = if self.wants_map(subset) {
            self.grad_phi(&st, theta, lambda)
        } else {
            (self.q_apply(&st.r, lambda, true), Vec::new())
        };
        self.per_entry(subset, |k, i| z[i] * st.phi[k], |k, j| g[k] * c[j])
    }
    fn jvp_theta(&self, c: &[f64], theta: &[f64], dtheta: &[f64]) -> Vec<f64> {
        let st = self.state(c, theta);
        let nv3 = self.base.len();
        let k3 = self.k + 3;
        let sb = self.expr_basis(theta);
        let mut du = vec![0.0; nv3];
        if self.has_expr() {
            for k in 0..self.k {
                if st.phi[k] != 0.0 {
                    crate::linalg::axpy(st.phi[k], &dtheta[k * nv3..(k + 1) * nv3], &mut du);
                }
            }
        }
        let mut dphi = vec![0.0; k3];
        if self.has_map() {
            let db = &dtheta[self.map_offset()..];
            for (j, &cj) in c.iter().enumerate() {
                if cj != 0.0 {
                    crate::linalg::axpy(cj, &db[j * k3..(j + 1) * k3], &mut dphi);
                }
            }
            for k in 0..self.k {
                if dphi[k] != 0.0 {
                    crate::linalg::axpy(dphi[k], &sb[k * nv3..(k + 1) * nv3], &mut du);
                }
            }
        }
        let mut dv = self.q_apply(&st.r, &du, false);
        for a in 0..3 {
            if dphi[self.k + a] != 0.0 {
                crate::linalg::axpy(dphi[self.k + a], &self.jaw_apply(&st.u, &st.d1[a]), &mut dv);
            }
        }
        dv
    }
    fn vjp_theta_mixed(
        &self,
        c: &[f64],
        theta: &[f64],
        y: &[f64],
        r: &[f64],
        subset: Option<&ParamSubset>,
    ) -> Vec<f64> {
        // f(θ) = rᵀ (∂v/∂φ) B y: the pair with λ = 0 (exactly: every λ term is a zero added).
        let zero = vec![0.0; r.len()];
        self.vjp_theta_pair(c, theta, &zero, y, r, subset)
    }
    /// S_expr (a basis of vertex displacements) is lengths; the semantic map B is not.
    fn length_params(&self) -> ParamSubset {
        let n = if self.has_expr() { self.expr.len() } else { 0 };
        ParamSubset::from_blocks(std::iter::once(0..n).collect())
    }
    fn control_param_blocks(&self, j: usize) -> ParamSubset {
        let b = self.map(&self.inputs.theta);
        let k3 = self.k + 3;
        let mut blocks = Vec::new();
        if self.has_expr() {
            for k in 0..self.k {
                if b[j * k3 + k] != 0.0 {
                    blocks.push(self.expr_block(k));
                }
            }
        }
        if self.has_map() {
            blocks.push(self.map_block(j));
        }
        ParamSubset::from_blocks(blocks)
    }
}

impl super::FastProducts for PcaRig {
    fn jacobian_c(&self, c: &[f64], theta: &[f64]) -> Mat<f64> {
        let st = self.state(c, theta);
        let b = self.map(theta);
        let sb = self.expr_basis(theta);
        let nv3 = self.base.len();
        let k3 = self.k + 3;
        let n = self.inputs.names.len();
        let jaw_cols: Vec<Vec<f64>> = (0..3).map(|a| self.jaw_apply(&st.u, &st.d1[a])).collect();
        let mut buf = vec![0.0; nv3 * n];
        buf.par_chunks_mut(nv3.max(1))
            .enumerate()
            .for_each(|(j, col)| {
                let bj = &b[j * k3..(j + 1) * k3];
                let mut t = vec![0.0; nv3];
                for k in 0..self.k {
                    if bj[k] != 0.0 {
                        crate::linalg::axpy(bj[k], &sb[k * nv3..(k + 1) * nv3], &mut t);
                    }
                }
                col.copy_from_slice(&self.q_apply(&st.r, &t, false));
                for a in 0..3 {
                    if bj[self.k + a] != 0.0 {
                        crate::linalg::axpy(bj[self.k + a], &jaw_cols[a], col);
                    }
                }
            });
        Mat::from_fn(nv3, n, |i, j| buf[j * nv3 + i])
    }
    fn fix_theta<'a>(&'a self, theta: &'a [f64]) -> Option<Box<dyn super::FixedRig + 'a>> {
        Some(Box::new(FixedPca::new(self, theta)))
    }
    fn vjp_theta_pair(
        &self,
        c: &[f64],
        theta: &[f64],
        lambda: &[f64],
        y: &[f64],
        r: &[f64],
        subset: Option<&ParamSubset>,
    ) -> Vec<f64> {
        // vjp_theta(λ) + vjp_theta_mixed(y, r) with one state and one pass over S_expr for
        // all five of its products (Qᵀλ, Qᵀr, ρ_0..2); f(θ) = rᵀ(∂v/∂φ)By, η = By.
        let st = self.state(c, theta);
        let k3 = self.k + 3;
        let b = self.map(theta);
        let mut eta = vec![0.0; k3];
        for (j, &yj) in y.iter().enumerate() {
            if yj != 0.0 {
                crate::linalg::axpy(yj, &b[j * k3..(j + 1) * k3], &mut eta);
            }
        }
        let zl = self.q_apply(&st.r, lambda, true);
        let zr = self.q_apply(&st.r, r, true);
        let rho = self.jaw_adjoints(&st, r);
        let mut z2 = vec![0.0; r.len()];
        for a in 0..3 {
            crate::linalg::axpy(eta[self.k + a], &rho[a], &mut z2);
        }
        // The map's entries need S_exprᵀ of Qᵀλ, Qᵀr and ρ (a pass over S_expr, the largest
        // array) and the φ-curvature; S_expr's entries need neither.
        let (gl, gr, heta) = if self.wants_map(subset) {
            let mut d = self.basis_dots(theta, &[&zl, &zr, &rho[0], &rho[1], &rho[2]]);
            let h = self.hess_phi_from(&st, r, &d[2..]);
            let mut gr = d.remove(1);
            let mut gl = d.remove(0);
            self.push_jaw_grad(&st, lambda, &mut gl);
            self.push_jaw_grad(&st, r, &mut gr);
            let heta: Vec<f64> = (0..k3)
                .map(|p| (0..k3).map(|q| h[p * k3 + q] * eta[q]).sum())
                .collect();
            (gl, gr, heta)
        } else {
            Default::default()
        };
        self.per_entry(
            subset,
            |k, i| zl[i] * st.phi[k] + (zr[i] * eta[k] + z2[i] * st.phi[k]),
            |k, j| gl[k] * c[j] + (gr[k] * y[j] + heta[k] * c[j]),
        )
    }
    fn active_param_blocks(&self, c: &[f64]) -> ParamSubset {
        let b = self.map(&self.inputs.theta);
        let k3 = self.k + 3;
        let active: Vec<usize> = (0..self.inputs.names.len())
            .filter(|&j| c[j] != 0.0)
            .collect();
        let mut blocks = Vec::new();
        if self.has_expr() {
            for k in 0..self.k {
                if self.offset[k] != 0.0 || active.iter().any(|&j| b[j * k3 + k] != 0.0) {
                    blocks.push(self.expr_block(k));
                }
            }
        }
        if self.has_map() {
            blocks.extend(active.iter().map(|&j| self.map_block(j)));
        }
        ParamSubset::from_blocks(blocks)
    }
}

impl super::ResidualCurvature for PcaRig {
    fn residual_hessian_c(&self, c: &[f64], theta: &[f64], r: &[f64]) -> Mat<f64> {
        let st = self.state(c, theta);
        let (h, _) = self.hess_phi(&st, theta, r);
        let k3 = self.k + 3;
        let n = self.inputs.names.len();
        let b = self.map(theta);
        // H B (k3 × n), then Bᵀ (H B).
        let mut hb = vec![0.0; k3 * n];
        for j in 0..n {
            let bj = &b[j * k3..(j + 1) * k3];
            for p in 0..k3 {
                hb[j * k3 + p] = (0..k3).map(|q| h[p * k3 + q] * bj[q]).sum();
            }
        }
        Mat::from_fn(n, n, |i, j| {
            crate::linalg::dot(&b[i * k3..(i + 1) * k3], &hb[j * k3..(j + 1) * k3])
        })
    }
}

impl super::Calibration for PcaRig {
    /// Replaces the identity base so that R(0; θ) = `rest`: per vertex, u solves
    /// ((1 − w) I + w R(g_jaw)) u = rest + w (R − I) j, then base = u − S_expr g_expr
    /// (exact; the jaw joint stays where it was regressed).
    fn set_rest(&mut self, rest: &[f64]) -> Result<()> {
        if rest.len() != self.base.len() {
            return Err(Error::shape(
                "PCA rig rest output",
                self.base.len(),
                rest.len(),
            ));
        }
        if let Some(k) = rest.iter().position(|x| !x.is_finite()) {
            return Err(Error::invalid(format!(
                "PCA rig rest output: entry {k} is not finite"
            )));
        }
        let theta = self.inputs.theta.clone();
        let st = self.state(&vec![0.0; self.inputs.names.len()], &theta);
        let mut u = vec![0.0; rest.len()];
        for (i, (ui, vi)) in u.chunks_exact_mut(3).zip(rest.chunks_exact(3)).enumerate() {
            let w = self.wj[i];
            let mut q = [[0.0; 3]; 3];
            let mut b = [0.0; 3];
            for r in 0..3 {
                for c in 0..3 {
                    let id = if r == c { 1.0 } else { 0.0 };
                    q[r][c] = (1.0 - w) * id + w * st.r[r][c];
                    b[r] += w * (st.r[r][c] - id) * self.jaw[c];
                }
                b[r] += vi[r];
            }
            let x = crate::linalg::solve3(&q, b).ok_or_else(|| {
                Error::invalid(format!(
                    "PCA rig: vertex {i}'s jaw transform at rest is singular; cannot set its rest position"
                ))
            })?;
            ui.copy_from_slice(&x);
        }
        let nv3 = self.base.len();
        let sb = self.expr_basis(&theta).to_vec();
        for k in 0..self.k {
            if st.phi[k] != 0.0 {
                crate::linalg::axpy(-st.phi[k], &sb[k * nv3..(k + 1) * nv3], &mut u);
            }
        }
        self.base = u;
        Ok(())
    }
}

/// A FLAME-structured model, arrays in NumPy C order (Section 6.3).
#[derive(Clone, Debug, PartialEq)]
pub struct FlameModel {
    /// `v_template`, (V, 3).
    pub v_template: Vec<f64>,
    /// `shapedirs`, (V, 3, D): the first `n_shape` identity directions, then expression.
    pub shapedirs: Vec<f64>,
    /// D, the last dimension of `shapedirs`.
    pub n_dirs: usize,
    /// Number of identity (shape) directions S.
    pub n_shape: usize,
    /// `posedirs`, (V, 3, P) — validated, not used by [`PcaRig`].
    pub posedirs: Vec<f64>,
    /// P, the last dimension of `posedirs`.
    pub n_pose: usize,
    /// `J_regressor`, (J, V).
    pub j_regressor: Vec<f64>,
    /// `weights`, (V, J).
    pub weights: Vec<f64>,
    /// Parent of each joint (from `kintree_table`), None for the root.
    pub parents: Vec<Option<usize>>,
    /// `f`, (F, 3).
    pub faces: Vec<[u32; 3]>,
}

impl FlameModel {
    /// Number of vertices V.
    pub fn n_vertices(&self) -> usize {
        self.v_template.len() / 3
    }
    /// Number of joints J.
    pub fn n_joints(&self) -> usize {
        self.parents.len()
    }
    /// Number of expression directions D − S.
    pub fn n_expr(&self) -> usize {
        self.n_dirs - self.n_shape
    }
    /// Joint `j` and all its descendants.
    pub fn descendants(&self, j: usize) -> Vec<usize> {
        (0..self.n_joints())
            .filter(|&k| {
                let mut a = Some(k);
                for _ in 0..=self.n_joints() {
                    match a {
                        Some(x) if x == j => return true,
                        Some(x) => a = self.parents[x],
                        None => return false,
                    }
                }
                false
            })
            .collect()
    }
}
