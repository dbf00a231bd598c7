//! `LinearRig`: v = b + A c with θ = the entries of A, row-major (the rig of Section 3).

use super::{Capabilities, Curvature, Inputs, OutputKind, Outputs, ParamSubset, Rig};
use crate::linalg;
use faer::Mat;

/// v = b + A(θ) c, A of any shape M×n, θ = A row-major (so ∂v/∂θ = blockdiag(cᵀ), Eq. 12).
#[derive(Clone, Debug)]
pub struct LinearRig {
    inputs: Inputs,
    n_outputs: usize,
    offset: Vec<f64>,
}

impl LinearRig {
    /// A linear rig from a row-major M×n matrix, unbounded controls `c0, c1, …`, zero offset.
    pub fn new(n_outputs: usize, n_controls: usize, a_row_major: &[f64]) -> Self {
        assert_eq!(
            a_row_major.len(),
            n_outputs * n_controls,
            "A has the wrong size"
        );
        LinearRig {
            inputs: Inputs::new(
                (0..n_controls).map(|i| format!("c{i}")).collect(),
                vec![(f64::NEG_INFINITY, f64::INFINITY); n_controls],
                a_row_major.to_vec(),
            ),
            n_outputs,
            offset: vec![0.0; n_outputs],
        }
    }
    /// The same rig with an offset b.
    pub fn with_offset(mut self, b: Vec<f64>) -> Self {
        assert_eq!(b.len(), self.n_outputs);
        self.offset = b;
        self
    }
    /// The same rig with bounds on the controls.
    pub fn with_bounds(mut self, bounds: Vec<(f64, f64)>) -> Self {
        assert_eq!(bounds.len(), self.inputs.names.len());
        self.inputs.bounds = bounds;
        self
    }
    /// The same rig with control names (one per control; used by the rig file loader).
    pub fn with_names(mut self, names: Vec<String>) -> Self {
        assert_eq!(names.len(), self.inputs.names.len(), "one name per control");
        self.inputs.names = names;
        self
    }
    /// A(θ) as a dense matrix.
    pub fn matrix(&self, theta: &[f64]) -> Mat<f64> {
        linalg::from_row_major(self.n_outputs, self.inputs.names.len(), theta)
    }
    fn n(&self) -> usize {
        self.inputs.names.len()
    }
    fn row_block(&self, j: usize) -> ParamSubset {
        // Column j of A: entries i·n + j. One block per row.
        let n = self.n();
        ParamSubset::from_blocks(
            (0..self.n_outputs)
                .map(|i| i * n + j..i * n + j + 1)
                .collect(),
        )
    }
}

impl Rig for LinearRig {
    fn inputs(&self) -> &Inputs {
        &self.inputs
    }
    fn inputs_mut(&mut self) -> &mut Inputs {
        &mut self.inputs
    }
    fn outputs(&self) -> Outputs<'_> {
        Outputs {
            len: self.n_outputs,
            kind: OutputKind::Generic,
            points: 1,
            topology: None,
        }
    }
    fn framework(&self) -> super::Framework {
        super::Framework::Linear
    }
    fn curvature(&self) -> Curvature<'_> {
        Curvature::Affine
    }
    fn capabilities(&self) -> Capabilities<'_> {
        Capabilities {
            fast: Some(self),
            calibration: None,
            any: Some(self),
        }
    }
    fn eval_into(&self, c: &[f64], theta: &[f64], out: &mut [f64]) {
        let n = self.n();
        for i in 0..self.n_outputs {
            out[i] = self.offset[i] + linalg::dot(&theta[i * n..(i + 1) * n], c);
        }
    }
    fn vjp_c(&self, c: &[f64], theta: &[f64], r: &[f64]) -> Vec<f64> {
        super::vjp_c_by_jacobian(self, c, theta, r)
    }
    fn jvp_c(&self, c: &[f64], theta: &[f64], dc: &[f64]) -> Vec<f64> {
        super::jvp_c_by_columns(self, c, theta, dc)
    }
    fn vjp_theta(
        &self,
        c: &[f64],
        _theta: &[f64],
        lambda: &[f64],
        subset: Option<&ParamSubset>,
    ) -> Vec<f64> {
        // ∂v_i/∂A_ij = c_j  ⇒  (∂R/∂θ)ᵀλ = λ cᵀ (row-major).
        let n = self.n();
        let mut full = vec![0.0; self.inputs.theta.len()];
        for i in 0..self.n_outputs {
            for j in 0..n {
                full[i * n + j] = lambda[i] * c[j];
            }
        }
        match subset {
            Some(s) => s.gather(&full),
            None => full,
        }
    }
    fn jvp_theta(&self, c: &[f64], _theta: &[f64], dtheta: &[f64]) -> Vec<f64> {
        let n = self.n();
        (0..self.n_outputs)
            .map(|i| linalg::dot(&dtheta[i * n..(i + 1) * n], c))
            .collect()
    }
    fn vjp_theta_mixed(
        &self,
        _c: &[f64],
        theta: &[f64],
        y: &[f64],
        r: &[f64],
        subset: Option<&ParamSubset>,
    ) -> Vec<f64> {
        // (∂R/∂c) y = A y, so ∂/∂θ [rᵀ A y] = r yᵀ — the same product as vjp_theta at c = y.
        self.vjp_theta(y, theta, r, subset)
    }
    fn control_param_blocks(&self, j: usize) -> ParamSubset {
        self.row_block(j)
    }
}

impl super::FastProducts for LinearRig {
    fn jacobian_c(&self, _c: &[f64], theta: &[f64]) -> Mat<f64> {
        self.matrix(theta)
    }
    fn active_param_blocks(&self, c: &[f64]) -> ParamSubset {
        let mut s = ParamSubset::default();
        for (j, &cj) in c.iter().enumerate() {
            if cj != 0.0 {
                s = s.union(&self.row_block(j));
            }
        }
        s
    }
}
